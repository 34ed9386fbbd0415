"""The merge's TSDF tiles as Ray tasks: the stitched model goes into the object store once, each
tile is a task on one of the cluster's CPU slots that renders the frames that see the tile and
fuses them (`merger.tsdf.fuse_tile`), and the driver only schedules, keeps each finished tile
(`merger.tsdf.TileStore`) and welds. Workers read the scene from the config's paths (which every
node must see, as for training) once per process."""

from __future__ import annotations

import logging
import os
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
    task = ray.remote(num_cpus=per, max_retries=cfg.cluster.max_retries)(_fuse)
    ref = ray.put(merged.to("cpu"))

    def pool(jobs: list[dict]) -> Iterator[tuple[int, object, str]]:
        pending = [task.remote(ref, cfg, plan, {**j, "scale": scale}, per) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            k, part, node, _ = ray.get(done[0])
            yield k, part, node

    return pool
