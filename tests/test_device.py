"""One device through the worker, checkpoints across devices, actor placement (Ray's logical
GPUs on a CPU machine) and the clear error for `train.device: cuda` without a GPU."""

import json
import subprocess
import sys

import pytest
import torch
from conftest import ROOT, write_config

from orchestrator.placement import PlacementError, plan_placement, wait_for_gpus

CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if CUDA else [])


def cfg_with(tmp_path, tiny_scene, **over):
    from core.config import load_config

    return load_config(write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run", **over))


def all_cpu(x) -> bool:
    if isinstance(x, torch.Tensor):
        return x.device.type == "cpu"
    if isinstance(x, dict):
        return all(all_cpu(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return all(all_cpu(v) for v in x)
    return True


@pytest.mark.parametrize("first,second", [(a, b) for a in DEVICES for b in DEVICES])
def test_checkpoint_round_trip_across_devices(tiny_scene, tmp_path, first, second):
    """Train 15 iterations on `first`, resume on `second` (the checkpoint goes through
    map_location); the result matches an uninterrupted run on `second`'s device."""
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from worker.checkpoint import load
    from worker.train import train_block

    cfg = cfg_with(
        tmp_path,
        tiny_scene,
        train={
            "iterations": 30,
            "checkpoint_every": 15,
            "n_offsets": 4,
            "densify_every": 10,
            "densify_from": 0.1,
            "multiview_from": 0.5,
            "device": first,
        },
    )
    scene = scene_from_config(cfg)
    stage_plan(cfg, scene, cfg.output, quiet=True)
    torch.set_num_threads(1)
    a, b = tmp_path / "a", tmp_path / "b"
    train_block(cfg.output / "plan", 0, scene, cfg, a, device=torch.device(first))
    train_block(cfg.output / "plan", 0, scene, cfg, b, stop_at=15, device=torch.device(first))
    ck = torch.load(b / "ckpt.pt", map_location=second, weights_only=True)
    assert all_cpu(load(b / "ckpt.pt")), "checkpoints hold CPU tensors"
    assert ck["model"]["xyz"].device.type == second
    cfg2 = cfg.model_copy(deep=True)
    cfg2.train.device = second  # the device is not part of the training's identity
    cfg2.train.threads = 1
    rb = train_block(cfg.output / "plan", 0, scene, cfg2, b, device=torch.device(second))
    assert rb["resumed_from"] == 15 and rb["device"].startswith(second)
    ca, cb = load(a / "ckpt.pt"), load(b / "ckpt.pt")
    for k, v in ca["model"].items():
        tol = 0 if first == second == "cpu" else 1e-3
        assert torch.allclose(v.float(), cb["model"][k].float(), atol=tol, rtol=tol), k


def test_worker_state_lives_on_the_device(tiny_scene, tmp_path):
    """Every tensor the trainer owns is on its device (on CPU machines: no stray CUDA/CPU mix
    shows up as an error; on GPU machines this catches a CPU helper)."""
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from worker.train import BlockTrainer

    dev = torch.device("cuda" if CUDA else "cpu")
    cfg = cfg_with(
        tmp_path,
        tiny_scene,
        train={
            "iterations": 20,
            "n_offsets": 4,
            "densify_every": 5,
            "densify_from": 0.1,
            "local_from": 0.2,
            "multiview_from": 0.2,
        },
    )
    scene = scene_from_config(cfg)
    stage_plan(cfg, scene, cfg.output, quiet=True)
    t = BlockTrainer(cfg.output / "plan", 0, scene, cfg, tmp_path / "blk", device=dev)
    seen = {}
    for it in range(20):
        seen.update(t.step(it))
    assert all(v.device.type == dev.type for v in seen.values())
    assert {"ncc", "geo", "local"} <= set(seen)  # the multi-view and local losses ran
    assert all(p.device.type == dev.type for p in t.model.parameters())
    assert t.model.xyz.device.type == dev.type and t.stats.grad.device.type == dev.type
    for st in t.opt.state.values():
        assert all(v.device.type == dev.type for v in st.values() if isinstance(v, torch.Tensor) and v.dim() > 0)


def test_actor_device_rule():
    from orchestrator.worker_actor import actor_device
    from worker.device import DeviceError

    assert actor_device("auto", ["3"], True) == torch.device("cuda", 0)  # Ray maps the actor's GPU to cuda:0
    assert actor_device("auto", ["3"], False).type == "cpu"  # logical GPU, no CUDA: the truth is cpu
    assert actor_device("cpu", ["0"], True).type == "cpu"
    with pytest.raises(DeviceError, match="train.device"):
        actor_device("cuda", ["0"], False)
    with pytest.raises(DeviceError, match="train.device"):
        actor_device("cuda", [], True)


def test_resolve_device_cuda_without_gpu_is_an_error():
    from worker.device import DeviceError, resolve_device

    if CUDA:
        assert resolve_device("cuda").type == "cuda"
    else:
        with pytest.raises(DeviceError, match="train.device"):
            resolve_device("cuda")
        assert resolve_device("auto").type == "cpu"


def test_placement_sizes(tiny_scene, tmp_path):
    cfg = cfg_with(tmp_path, tiny_scene, cluster={"workers": None, "gpus_per_worker": 0.5, "cpus_per_worker": 2})
    p = plan_placement(cfg, {"CPU": 16, "GPU": 2}, n_blocks=8)
    assert p.kind == "gpu" and p.actors == 4 and p.options == {"num_gpus": 0.5, "num_cpus": 2}
    assert plan_placement(cfg, {"CPU": 16, "GPU": 2}, n_blocks=3).actors == 3
    cfg.train.device = "cpu"
    p = plan_placement(cfg, {"CPU": 16, "GPU": 2}, n_blocks=8)
    assert p.kind == "cpu" and p.actors == 8 and p.options == {"num_cpus": 2}
    cfg.cluster.cpus_per_worker = 1
    one = plan_placement(cfg, {"CPU": 2}, n_blocks=1, node_cpus=[2])
    assert one.actors == 1 and one.threads == 2  # one block on 2 cores trains with 2 threads
    assert plan_placement(cfg, {"CPU": 4}, n_blocks=1, node_cpus=[2, 2]).threads == 1  # no node has 4
    cfg.train.device = "cuda"
    with pytest.raises(PlacementError, match="train.device"):
        plan_placement(cfg, {"CPU": 8}, n_blocks=2)


def test_wait_for_gpus_polls_until_they_join(tiny_scene, tmp_path):
    cfg = cfg_with(tmp_path, tiny_scene, cluster={"expect_gpus": 2, "wait_for_gpus_s": 60})
    clock = [0.0]
    seen = iter([{"CPU": 4}, {"CPU": 4}, {"CPU": 12, "GPU": 1}, {"CPU": 20, "GPU": 2}])
    said = []
    res = wait_for_gpus(
        cfg,
        lambda: next(seen),
        said.append,
        joined=True,
        sleep=lambda s: clock.__setitem__(0, clock[0] + s),
        clock=lambda: clock[0],
    )
    assert res["GPU"] == 2 and said and "0 of 2" in said[0] and "cluster.expect_gpus" in said[0]
    # a local cluster never waits; a joined one gives up at the deadline
    assert wait_for_gpus(cfg, lambda: {"CPU": 2}, said.append, joined=False) == {"CPU": 2}
    clock[0] = 0.0
    res = wait_for_gpus(
        cfg,
        lambda: {"CPU": 2},
        said.append,
        joined=True,
        sleep=lambda s: clock.__setitem__(0, clock[0] + s),
        clock=lambda: clock[0],
    )
    assert res == {"CPU": 2} and clock[0] >= 60


SCRIPT = """
import ray, sys
ray.init(address="local", num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False,
         runtime_env={"env_vars": {"RAY_AUTH_MODE": "token"}})
from orchestrator.run import run
run(sys.argv[1], quiet=True)
"""


@pytest.mark.slow
def test_logical_gpus_one_actor_each_and_the_journal_tells_the_truth(tiny_scene, tmp_path):
    """ray.init(num_gpus=2) on a CPU machine: two GPU actors, each with the CUDA_VISIBLE_DEVICES
    Ray gave it; without CUDA in torch they train on the CPU and the journal says so."""
    from orchestrator.journal import read_events

    cfgp = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run", train={"iterations": 20})
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(cfgp)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    ev = read_events(tmp_path / "run")
    actors = [e for e in ev if e["event"] == "actors"]
    assert actors[-1]["kind"] == "gpu" and actors[-1]["count"] == 2 and actors[-1]["resources"]["num_gpus"] == 1
    started = [e for e in ev if e["event"] == "started"]
    assert len(started) == 2
    assert sorted(e["cuda_visible_devices"] for e in started) == ["0", "1"]
    assert sorted(e["gpu_ids"][0] for e in started) == ["0", "1"]
    want = "cuda:0" if CUDA else "cpu"
    assert all(e["device"].startswith(want) for e in started)
    for b in (0, 1):
        res = json.loads((tmp_path / "run" / "blocks" / str(b) / "result.json").read_text())
        assert res["device"].startswith(want)


@pytest.mark.slow
@pytest.mark.skipif(CUDA, reason="needs a machine without CUDA")
def test_cuda_without_gpu_exits_2_naming_the_setting(tiny_scene, tmp_path):
    cfgp = write_config(tmp_path / "s.yaml", tiny_scene, tmp_path / "run", train={"device": "cuda"})
    r = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "run", str(cfgp), "-q"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "train.device" in lines[0], r.stderr
    assert not (tmp_path / "run" / "plan").exists()  # before any work
    assert not (tmp_path / "run" / "blocks").exists()
