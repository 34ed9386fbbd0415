"""A self-contained bundle for a GPU machine that has PyTorch, nvcc, ninja, numpy and OpenCV but
none of our other packages and no internet (bench/gpu_check.sh).

    python -m bench.gpu_bundle pack          # on the CPU machine: writes bench/gpu_bundle/ (git-ignored)

`pack` makes the demo scene (Open3D, pycolmap: CPU machine only), plans it as configs/demo.yaml
does, and stores the scene model as plain arrays (scene.npz) next to its images, so that the GPU
machine loads it without pycolmap (`load_bundle`). It also downloads the wheels the GPU check
needs for Python 3.12 on x86_64 Linux, with exactly this command:

    pip download --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 \
        --platform manylinux_2_28_x86_64 --no-deps -d bench/gpu_bundle/wheels \
        gsplat==1.5.3 jaxtyping wadler-lindig rich markdown-it-py mdurl pygments pydantic \
        pydantic-core typing-extensions annotated-types typing-inspection pyyaml \
        pytest pluggy iniconfig packaging
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BUNDLE = ROOT / "bench" / "gpu_bundle"
WHEELS = [
    "gsplat==1.5.3",
    "jaxtyping",
    "wadler-lindig",
    "rich",
    "markdown-it-py",
    "mdurl",
    "pygments",
    "pydantic",
    "pydantic-core",
    "typing-extensions",
    "annotated-types",
    "typing-inspection",
    "pyyaml",
    "pytest",
    "pluggy",
    "iniconfig",
    "packaging",
]


def pack(out: Path = BUNDLE, wheels: bool = True) -> Path:
    from core.config import load_config
    from core.demo_scene import DemoSpec, write_demo_scene
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan

    scene_dir = ROOT / ".demo" / "scene"
    if not (scene_dir / "demo.json").exists():
        write_demo_scene(scene_dir, DemoSpec(seed=0))
    cfg = load_config(ROOT / "configs" / "demo.yaml")
    scene = scene_from_config(cfg)
    if any(c.undistort is not None or c.downscale != 1 for c in scene.cameras):
        raise SystemExit("the bundle stores pinhole images at training size; the demo scene is one")
    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "images", ignore_errors=True)
    shutil.copytree(cfg.scene.images, out / "images")
    cams = scene.cameras
    np.savez(
        out / "scene.npz",
        names=np.array([c.name for c in cams]),
        K=np.stack([c.K for c in cams]),
        R=np.stack([c.R for c in cams]),
        t=np.stack([c.t for c in cams]),
        wh=np.array([[c.width, c.height] for c in cams]),
        points=scene.points,
        colors=scene.colors,
        track_offsets=scene.track_offsets,
        track_cams=scene.track_cams,
        track_xy=scene.track_xy,
    )
    cfg.output = out / "run"
    stage_plan(cfg, scene, cfg.output, quiet=True)
    (out / "config.json").write_text(cfg.model_dump_json(indent=1))
    if wheels:
        w = out / "wheels"
        w.mkdir(exist_ok=True)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "pip",
                "download",
                "-q",
                "--only-binary=:all:",
                "--python-version",
                "3.12",
                "--platform",
                "manylinux2014_x86_64",
                "--platform",
                "manylinux_2_28_x86_64",
                "--no-deps",
                "-d",
                str(w),
                *WHEELS,
            ],
            check=True,
        )
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out} ({size / 2**20:.1f} MiB)")
    return out


def load_bundle(folder: Path = BUNDLE):
    """(config, scene) of a packed bundle, without pycolmap or Open3D."""
    from core.config import Config
    from core.scene import Camera, ImageCache, Scene

    folder = Path(folder)
    cfg = Config.model_validate_json((folder / "config.json").read_text())
    cfg.output = folder / "run"
    z = np.load(folder / "scene.npz")
    cams = [
        Camera(str(n), K, R, t, int(w), int(h), folder / "images" / str(n))
        for n, K, R, t, (w, h) in zip(z["names"], z["K"], z["R"], z["t"], z["wh"])
    ]
    scene = Scene(
        cams,
        z["points"],
        z["colors"],
        z["track_offsets"],
        z["track_cams"],
        z["track_xy"],
        ["PINHOLE"] * len(cams),
        ImageCache(cfg.scene.image_cache_mb),
    )
    scene._num_images = len(cams)
    return cfg, scene


if __name__ == "__main__":
    if sys.argv[1:2] != ["pack"]:
        raise SystemExit(__doc__)
    pack(wheels="--no-wheels" not in sys.argv)
