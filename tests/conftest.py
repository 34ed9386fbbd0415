import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("RAY_AUTH_MODE", "token")
BRIGHTON = ROOT / "tests" / "data" / "brighton_beach"  # 800x450 copy of the real flight (README there)


TINY = dict(width=64, height=48, focal=50.0, grid=3, n_oblique=4, n_points=8000, supersample=1)


def write_config(path: Path, scene_dir: Path, out: Path, **over) -> Path:
    import yaml

    cfg = {
        "scene": {
            "colmap": str(scene_dir / "sparse" / "0"),
            "images": str(scene_dir / "images"),
            "gt_mesh": str(scene_dir / "gt_mesh.ply"),
            "test_every": 5,
        },
        "partition": {"cells": [2, 1]},
        "train": {"iterations": 40, "checkpoint_every": 10, "log_every": 10, "n_offsets": 4},
        "cluster": {"workers": 2},
        "output": str(out),
        # room for one TSDF grid: in a test process (Ray, torch, open3d loaded) the default 1.5 GB
        # leaves tens of MB and the tiny scene's fusion splits into 50-150 tiles (3-4x the time);
        # tiling has its own tests (test_merger, test_scale)
        "merge": {"memory_budget_mb": 4000},
    }
    for k, v in over.items():
        cfg.setdefault(k, {}).update(v) if isinstance(v, dict) else cfg.__setitem__(k, v)
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A small demo scene (13 images of 64x48) for tests that train."""
    from core.demo_scene import DemoSpec, write_demo_scene

    d = tmp_path_factory.mktemp("tiny") / "scene"
    write_demo_scene(d, DemoSpec(**TINY))
    return d


@pytest.fixture(scope="session")
def demo_scene_dir(tmp_path_factory) -> Path:
    """The default demo scene, as `giga-orchestrate demo` makes it."""
    from core.demo_scene import DemoSpec, write_demo_scene

    d = tmp_path_factory.mktemp("demo") / "scene"
    write_demo_scene(d, DemoSpec())
    return d


@pytest.fixture(scope="session")
def ray_session():
    """One real local Ray cluster for the whole session (2 CPUs)."""
    import ray

    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"RAY_AUTH_MODE": "token"}},
    )
    yield ray
    ray.shutdown()


@pytest.fixture()
def tiny_run(tiny_scene, tmp_path):
    """A planned 2-block run of the tiny scene, 30 iterations: (config, scene, run folder)."""
    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan

    cfgp = write_config(
        tmp_path / "s.yaml",
        tiny_scene,
        tmp_path / "run",
        train={
            "iterations": 30,
            "checkpoint_every": 15,
            "densify_every": 10,
            "densify_from": 0.1,
            "local_from": 0.3,
            "multiview_from": 0.5,
            "n_offsets": 4,
        },
    )
    cfg = load_config(cfgp)
    scene = scene_from_config(cfg)
    stage_plan(cfg, scene, cfg.output, quiet=True)
    return cfg, scene, cfg.output
