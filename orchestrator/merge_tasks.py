"""The merge's TSDF tiles and the evaluation's held-out views as Ray tasks: the stitched model goes into the object store once, each
tile is a task on one of the cluster's CPU slots that renders the frames that see the tile and
fuses them (`merger.tsdf.fuse_tile`), and the driver only schedules, keeps each finished tile
(`merger.tsdf.TileStore`) and welds; the held-out views go out in chunks the same way
(`eval_views`). Workers read the scene from the config's paths (which every
node must see, as for training) once per process."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)
_SCENES: dict = {}


def _scene(cfg):
    """The scene of `cfg` in this worker process, loaded once (cameras, points, masks)."""
    from core.scene import scene_from_config

    key = (str(cfg.scene.colmap), str(cfg.scene.images), cfg.scene.downscale)
    if key not in _SCENES:
        _SCENES.clear()
        _SCENES[key] = scene_from_config(cfg, check_images=False)
    return _SCENES[key]


def _fuse(merged, cfg, plan, job: dict, threads: int):
    import ray
    import torch

    from merger.mesh import render_frames
    from merger.tsdf import fuse_tile

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    frames = (render_frames(merged, scene, plan, [i], cfg.merge.frame_max_side, job["scale"])[0] for i in job["near"])
    part, _ = fuse_tile(
        frames, job["a"], job["b"], job["voxel"], job["trunc"], job["blocks"], job["depth_max"], job["min_weight"]
    )
    return job["k"], part, ray.get_runtime_context().get_node_id(), os.getpid()


def ray_pool(merged, cfg, plan, scale: float):
    """A `pool` for `merger.tsdf.fuse_stream`: jobs in, (k, part, node) out as tasks finish;
    frames rendered at `scale` (`merger.tsdf.frame_scale`)."""
    import ray

    per = max(1, int(cfg.cluster.cpus_per_worker))
    task = ray.remote(**_resources(cfg))(_fuse)
    ref = ray.put(merged.to("cpu"))

    def pool(jobs: list[dict]) -> Iterator[tuple[int, object, str]]:
        place = _placer(per)
        pending = [
            task.options(scheduling_strategy=place(k)).remote(ref, cfg, plan, {**j, "scale": scale}, per)
            for k, j in enumerate(jobs)
        ]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            k, part, node, _ = ray.get(done[0])
            yield k, part, node

    return pool


def _views(merged, cfg, plan, idx: list[int], renders: str, threads: int):
    import ray
    import torch

    from merger.evaluate import test_view_metrics
    from worker.views import plan_views

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    per = test_view_metrics(merged, scene, plan_views(scene, plan, idx, "cpu"), "cpu", Path(renders))
    return per, ray.get_runtime_context().get_node_id()


def _ply(path: str, cfg, plan, idx: list[int], threads: int):
    import ray
    import torch

    from merger.evaluate import ply_metrics

    torch.set_num_threads(threads)
    scene = _scene(cfg)
    return ply_metrics(Path(path), scene, idx, "cpu", plan.tone(), plan.world), ray.get_runtime_context().get_node_id()


def _resources(cfg) -> dict:
    """A task's claim: `cluster.cpus_per_worker` CPUs and `merge.memory_budget_mb` of memory (the
    budget a TSDF tile is sized to, the process included), so a node runs only as many as fit."""
    return {
        "num_cpus": max(1, int(cfg.cluster.cpus_per_worker)),
        "memory": int(cfg.merge.memory_budget_mb) * 2**20,
        "max_retries": cfg.cluster.max_retries,
    }


def _placer(per: int):
    """place(k): the scheduling strategy of the k-th task: round robin over the alive nodes with
    `per` CPUs (soft: Ray may still move it), so the work spreads over every node."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    nodes = sorted(n["NodeID"] for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) >= per)
    if not nodes:
        return lambda k: "DEFAULT"
    return lambda k: NodeAffinitySchedulingStrategy(nodes[k % len(nodes)], soft=True)


def _chunks(idx: list[int], per: int) -> list[list[int]]:
    import ray

    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // per))
    n = max(1, min(len(idx), 2 * slots))
    return [c for c in (idx[i::n] for i in range(n)) if c]


def eval_views(merged, cfg, plan, indices: list[int], renders: Path, ply: Path) -> tuple[dict, dict, dict]:
    """The held-out views of the model (renders written under `renders`) and of the PLY, spread
    over the cluster's CPU slots as tasks: ({name: metrics} model, {name: metrics} PLY, {node:
    views rendered there})."""
    import ray

    per = max(1, int(cfg.cluster.cpus_per_worker))
    views = ray.remote(**_resources(cfg))(_views)
    plys = ray.remote(**_resources(cfg))(_ply)
    ref = ray.put(merged.to("cpu"))
    chunks = _chunks(list(indices), per)
    place = _placer(per)
    a = [
        views.options(scheduling_strategy=place(k)).remote(ref, cfg, plan, c, str(renders), per)
        for k, c in enumerate(chunks)
    ]
    b = [
        plys.options(scheduling_strategy=place(k + 1)).remote(str(ply), cfg, plan, c, per) for k, c in enumerate(chunks)
    ]
    model, nodes = {}, {}
    for (m, node), c in zip(ray.get(a), chunks):
        model.update(m)
        nodes[node] = nodes.get(node, 0) + len(c)
    splats = {}
    for m, _ in ray.get(b):
        splats.update(m)
    return model, splats, nodes
