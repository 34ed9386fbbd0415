"""Container images and cluster manifests: they parse, carry what a cluster needs, install
exactly the project's declared packages, and pass the linters."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib
import yaml
from conftest import ROOT

D = ROOT / "docker"
BIN = Path(sys.executable).parent


def dockerfile(name):
    return (D / name).read_text()


@pytest.mark.parametrize("name", ["Dockerfile.cpu", "Dockerfile.cuda"])
def test_dockerfile_installs_the_project(name):
    text = dockerfile(name)
    base = re.search(r"^FROM\s+(\S+)", text, re.M).group(1)
    assert ":" in base and not base.endswith(":latest") and re.search(r"\d", base.split(":")[1])
    assert re.search(r"^USER\s+(?!root|0\b)\S+", text, re.M), "image must run as a non-root user"
    for lib in ("libusb-1.0-0", "libgl1", "libegl1", "libgomp1"):
        assert lib in text
    pip_lines = [l for l in text.splitlines() if "pip install" in l]
    assert pip_lines and all(re.search(r"pip install[^\n]*\s\"?\.(\[[a-z,]+\])?\"?(\s|$)", l) for l in pip_lines)
    # one source of truth: no package of pyproject.toml is listed again by hand
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = [re.split(r"[<>=\[ ]", d)[0] for d in deps]
    for l in pip_lines:
        for n in names:
            assert not re.search(rf"\b{re.escape(n)}\b", l.replace("giga-orchestrate", "")), (n, l)
    for pkg in ("core", "planner", "worker", "merger", "orchestrator"):
        assert f"COPY --chown=giga:giga {pkg} {pkg}" in text


def test_cuda_image_keeps_base_torch_and_adds_gsplat():
    text = dockerfile("Dockerfile.cuda")
    assert '".[cuda]"' in text and "pytorch/pytorch" in text
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["cuda"]
    assert any(e.startswith("gsplat") for e in extra)


def test_kuberay_manifest():
    docs = [d for d in yaml.safe_load_all((D / "kuberay-cluster.yaml").read_text()) if d]
    pvc = next(d for d in docs if d["kind"] == "PersistentVolumeClaim")
    assert "ReadWriteMany" in pvc["spec"]["accessModes"]
    rc = next(d for d in docs if d["kind"] == "RayCluster")
    assert rc["apiVersion"].startswith("ray.io/")
    head = rc["spec"]["headGroupSpec"]
    assert head["rayStartParams"]["dashboard-host"] == "127.0.0.1"
    assert rc["spec"]["authOptions"]["mode"] == "token"
    secret = rc["spec"]["authOptions"]["secretName"]
    groups = rc["spec"]["workerGroupSpecs"]
    assert groups
    for spec in [head["template"]["spec"]] + [g["template"]["spec"] for g in groups]:
        c = spec["containers"][0]
        assert "giga-orchestrate" in c["image"]
        assert c["resources"]["requests"] and c["resources"]["limits"]
        mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
        assert mounts.get("data") == "/data"
        vols = {v["name"]: v for v in spec["volumes"]}
        assert vols["data"]["persistentVolumeClaim"]["claimName"] == pvc["metadata"]["name"]
        assert {"name": "RAY_AUTH_MODE", "value": "token"} in c["env"]
        tok = next(e for e in c["env"] if e["name"] == "RAY_AUTH_TOKEN")
        assert tok["valueFrom"]["secretKeyRef"] == {"name": secret, "key": "auth_token"}
    for g in groups:
        c = g["template"]["spec"]["containers"][0]
        assert c["resources"]["limits"]["nvidia.com/gpu"] == 1 and g["rayStartParams"]["num-gpus"] == "1"


def test_ray_up_config():
    c = yaml.safe_load((D / "ray-cluster.yaml").read_text())
    assert c["provider"]["type"] and c["docker"]["image"].endswith(":cuda")
    opts = " ".join(c["docker"]["run_options"])
    assert "--gpus all" in opts and "/shared:/shared" in opts and "RAY_AUTH_MODE=token" in opts
    mount = next(o for o in c["docker"]["run_options"] if "/run/secrets/ray_token" in o and o.startswith("-v"))
    assert mount.endswith(":ro") and "RAY_AUTH_TOKEN_PATH=/run/secrets/ray_token" in opts
    starts = " ".join(c["head_start_ray_commands"] + c["worker_start_ray_commands"])
    assert "0.0.0.0" not in starts and "--dashboard-host=127.0.0.1" in starts
    assert any("ray start --head" in x for x in c["head_start_ray_commands"])
    assert any("ray start --address" in x for x in c["worker_start_ray_commands"])


def test_linters():
    hl = BIN / "hadolint"
    yl = BIN / "yamllint"
    if not hl.exists() or not yl.exists():
        pytest.skip("hadolint/yamllint not installed (pip install -e '.[dev]')")
    r = subprocess.run(
        [str(hl), "--config", str(D / "hadolint.yaml"), str(D / "Dockerfile.cpu"), str(D / "Dockerfile.cuda")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run(
        [
            str(yl),
            "-s",
            "-c",
            str(D / "yamllint.yaml"),
            str(D / "kuberay-cluster.yaml"),
            str(D / "ray-cluster.yaml"),
            *map(str, (ROOT / "configs").glob("*.yaml")),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
