"""The merged model's surface: depth frames rendered from the model (one at a time, bounded
memory), fused by the tiled TSDF of `merger.tsdf`, in the outputs' frame (`Plan.world`), written as PLY."""

from __future__ import annotations

import errno
from dataclasses import replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from core.atomic import write_text
from planner.align import apply
from worker.views import plan_views

from .tsdf import Frame, frame_scale, fuse_stream, pixel_footprint


def default_voxel(plan, cfg, scene=None) -> float:
    """The TSDF voxel in the training frame's units: `merge.voxel` (metres with a georeference);
    else `merge.voxel_gsd` nadir ground sampling distances of the training images (surveys judge a
    mesh in GSDs, and a survey's scale then changes nothing of its mesh's accuracy), coarsened to
    keep the mesh under `merge.max_triangles` (`mesh_voxel_floor`); without a scene or a nadir
    photo, half the finest anchor level's voxel."""
    if cfg.merge.voxel:
        return cfg.merge.voxel * plan.metre
    finest = float(plan.levels.v0 / plan.levels.fork ** max(0, plan.levels.K - 1))
    if scene is None:
        return finest * 0.5
    from planner.gsd import nadir_gsd

    try:
        gsd = nadir_gsd(scene, plan, training=True)
    except ValueError:  # no photo looks down: no survey GSD
        return finest * 0.5
    pts = apply(plan.T, scene.points)
    return max(cfg.merge.voxel_gsd * gsd, mesh_voxel_floor(pts, finest, cfg.merge.max_triangles))


# triangles per voxel^2 of the area the SfM points occupy: a marching-cubes plane makes 2, and a
# fused survey adds walls, both faces of thin parts and the ground past the points (measured: the
# 400-photo survey's 0.36 m mesh had 2.3M triangles over 67,000 m^2 of occupied cells)
TRIANGLES_PER_VOXEL2 = 4.5


def mesh_voxel_floor(points: np.ndarray, cell: float, max_triangles: int) -> float:
    """The finest voxel whose mesh stays under `max_triangles`: the surface's area estimated as the
    3D cells of size `cell` the points occupy, `TRIANGLES_PER_VOXEL2` triangles per voxel^2 of it."""
    if len(points) == 0:
        return 0.0
    area = len(np.unique(np.floor(points / cell).astype(np.int64), axis=0)) * cell**2
    return float(np.sqrt(TRIANGLES_PER_VOXEL2 * area / max_triangles))


def render_frames(merged, scene, plan, indices, max_side: int | None = None, scale: float = 1.0, mode="median"):
    """Depth + colour frames of the merged model for TSDF fusion, resized by `scale` (at most
    `max_side` pixels wide), without the pixels the photos' masks leave out; `mode`: the depth
    `merge.depth` names."""
    frames = []
    for v in plan_views(scene, plan, indices, merged.device):
        s = min(scale, max_side / max(v.width, v.height)) if max_side else scale
        if s != 1.0:
            w, h = max(1, round(v.width * s)), max(1, round(v.height * s))
            K = v.K.clone()
            K[0] *= w / v.width
            K[1] *= h / v.height
            v = replace(v, K=K, width=w, height=h)
        out = merged.render(replace(v, gain=1.0), median=mode != "blended")  # colours at the survey's exposure
        depth = out.depth[..., 0].cpu().numpy().astype(np.float32)
        depth[out.alpha[..., 0].cpu().numpy() < 0.5] = 0
        mask = scene.mask_u8(v.index)
        if mask is not None:  # masked pixels (people, cars, sky) are not fused into the mesh
            import cv2

            depth[cv2.resize(mask, (v.width, v.height), interpolation=cv2.INTER_NEAREST) == 0] = 0
        frames.append(
            Frame(
                depth,
                out.image.clamp(0, 1).cpu().numpy(),
                v.K.cpu().numpy().astype(np.float64),
                v.viewmat.cpu().numpy().astype(np.float64),
            )
        )
    return frames


def camera_tuples(views) -> list[tuple]:
    """[(K, viewmat, width, height)] in float64 numpy: the camera form of the mesh code."""
    return [
        (v.K.cpu().numpy().astype(np.float64), v.viewmat.cpu().numpy().astype(np.float64), v.width, v.height)
        for v in views
    ]


def fuse_merged(merged, scene, plan, cfg, progress: Optional[Callable] = None, store=None, pool_for=None):
    """The TSDF mesh of `merged` (on its device) from every camera pose (depth is rendered from
    the model, so no image is needed): -> (its tiles, `merger.tsdf.TileParts` in the aligned
    frame, for `merger.meshfile.write_tile_mesh`; fusion stats; frame scale). `progress(i, n,
    what)` follows the fusion; `store` (`merger.tsdf.TileStore`) keeps finished tiles for a rerun
    (and the tiles for writing: the driver never holds them all); `pool_for(frame scale)` gives a
    pool that fuses tiles elsewhere (Ray tasks, `orchestrator.merge_tasks`)."""
    idx = list(range(len(scene.cameras)))
    voxel = default_voxel(plan, cfg, scene)
    trunc = cfg.merge.trunc_voxels * voxel
    depth_max = cfg.merge.max_depth * plan.metre if cfg.merge.max_depth else plan.levels.d_max * 1.5
    cams = camera_tuples(plan_views(scene, plan, idx))
    scale = frame_scale(pixel_footprint(apply(plan.T, scene.points), cams), voxel)
    # frames are rendered when fusion asks for them, one at a time (bounded memory)
    parts, st = fuse_stream(
        lambda i: render_frames(merged, scene, plan, [idx[i]], cfg.merge.frame_max_side, scale, cfg.merge.depth)[0],
        len(idx),
        voxel,
        trunc,
        cfg.merge.memory_budget_mb,
        depth_max,
        min_weight=cfg.merge.min_weight,
        progress=progress,
        store=store,
        pool=None if pool_for is None else pool_for(scale),
    )
    return parts, st, scale


EMPTY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
)


def write_mesh(path: Path, mesh) -> None:
    import open3d as o3d

    if len(mesh.vertices) == 0:  # Open3D will not write an empty mesh; an empty PLY reads back empty
        write_text(path, EMPTY_PLY, durable=False)
        return
    if not o3d.io.write_triangle_mesh(str(path), mesh):  # Open3D reports failure only as False
        raise OSError(errno.EIO, "Open3D could not write the mesh (disk full or not writable?)", str(path))
