"""The plan: alignment, anchor levels, cells, camera assignment and per-block anchor sets.
`make_plan` is a pure function of the scene and the partition config; `write_plan` puts it on
disk atomically as RUN_DIR/plan/plan.json + blocks/<id>.npz + partition.png."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict

from core.atomic import atomic_dir

from . import align as al
from .anchors import Levels, anchor_normals, build_anchors, derive_levels, point_camera_distances, resolution_v0
from .cells import cell_of, split_cells
from .georef import Georef
from .visibility import AnchorGrid, CameraSet, buffer_scale, visible_anchors

log = logging.getLogger(__name__)
PLAN_VERSION = 1


class Bounds(BaseModel):
    min: tuple[Optional[float], Optional[float]]
    max: tuple[Optional[float], Optional[float]]


class LevelsModel(BaseModel):
    K: int
    v0: float
    fork: int
    d_min: float
    d_max: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the lattice origin (0 in older plans)


class Block(BaseModel):
    id: int
    bounds: Bounds
    core_cameras: list[str]
    cameras: list[str]
    core_anchors: int
    train_anchors: int
    anchor_file: str


class Plan(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: int = PLAN_VERSION
    config_hash: str
    alignment: list[list[float]]
    levels: LevelsModel
    cells: tuple[int, int]
    blocks: list[Block]
    n_anchors: int
    timings: dict[str, float]
    # the camera's tone response (`core.exposure.Response`: slope [3][K] and the pairs it came
    # from), fitted here once from the SfM tracks, which block workers do not load; None: photos
    # scale by one factor (no EXIF exposures, scene.exposure linear / ignore, too few pairs)
    response: Optional[dict] = None
    # SfM -> east-north-up metres (`planner.georef`; also written as plan/georef.json); None: the
    # outputs stay in the SfM model's frame
    georef: Optional[Georef] = None

    @property
    def T(self) -> np.ndarray:
        """4x4 SfM -> aligned (rigid): the frame blocks train in."""
        return np.asarray(self.alignment)

    @property
    def world(self) -> np.ndarray:
        """4x4 SfM -> the outputs' frame: east-north-up metres with a georeference, else identity."""
        return self.georef.M if self.georef is not None else np.eye(4)

    def out_from_aligned(self) -> np.ndarray:
        """4x4 similarity from the training frame to the outputs' (PLY, meshes)."""
        return self.world @ np.linalg.inv(self.T)

    def aligned_from_out(self) -> np.ndarray:
        return self.T @ np.linalg.inv(self.world)

    @property
    def metre(self) -> float:
        """SfM units per metre with a georeference (lengths in the config are metres), else 1."""
        return 1.0 / self.georef.scale if self.georef is not None else 1.0

    def lv(self) -> Levels:
        return Levels(**self.levels.model_dump())

    def tone(self):
        """The camera's response (`core.exposure.Response`), or None: one factor per photo."""
        from core.exposure import Response

        r = self.response
        return None if r is None else Response(np.asarray(r["slope"], dtype=np.float64), int(r["pairs"]))


def camera_set(scene, T: np.ndarray) -> CameraSet:
    """Scene cameras expressed in the aligned frame: x_al = T x_w, so R_al = R T^-1."""
    Ti = np.linalg.inv(T)
    R = np.stack([c.R @ Ti[:3, :3] for c in scene.cameras])
    t = np.stack([c.R @ Ti[:3, 3] + c.t for c in scene.cameras])
    return CameraSet(
        np.stack([c.K for c in scene.cameras]),
        R,
        t,
        np.array([c.width for c in scene.cameras]),
        np.array([c.height for c in scene.cameras]),
    )


def assign(cams: CameraSet, xyz, level, levels: Levels, anchor_cell, n_cells, progress=None):
    """-> assigned [C, n_cells] bool, train [n_cells, A] bool: a cell trains the anchors its cameras
    render, by the level rule training uses (Euclidean distance, rounded)."""
    grid = AnchorGrid(xyz, levels.voxel(level))
    scale = buffer_scale(cams, xyz, levels.v0)
    assigned = np.zeros((len(cams), n_cells), bool)
    train = np.zeros((n_cells, len(xyz)), bool)
    centers = cams.centers
    for c, idx, _ in visible_anchors(cams, grid, scale):
        if len(idx):
            cells_seen = np.unique(anchor_cell[idx])
            assigned[c, cells_seen] = True
            lod = idx[level[idx] <= levels.level_for(np.linalg.norm(xyz[idx] - centers[c], axis=1))]
            for k in cells_seen:
                train[k, lod] = True
        if progress:
            progress(c + 1, len(cams))
    return assigned, train


def make_plan(
    scene,
    pcfg,
    config_hash: str = "",
    progress: Callable | None = None,
    seed: int = 0,
    held_out=None,
    georef: Optional[Georef] = None,
):
    """`held_out`: with photo exposures, the held-out photos left out of the camera's response
    (`core.exposure.response_from_tracks`); None fits no response. `georef`: its up axis is the
    plan's (unless `partition.up` is set), and `partition.v0` and `min_voxel` are metres."""
    t0 = time.perf_counter()
    centers = np.stack([c.center for c in scene.cameras])
    forwards = np.stack([c.forward for c in scene.cameras])
    up = pcfg.up if pcfg.up is not None or georef is None else georef.up_sfm()
    unit = 1.0 / georef.scale if georef is not None else 1.0
    T = al.alignment(scene.points, centers, forwards, up, seed)
    pts = al.apply(T, scene.points)
    cams = camera_set(scene, T)
    cc = cams.centers
    t1 = time.perf_counter()
    d = point_camera_distances(pts, scene.track_offsets, scene.track_cams, cc)
    metres = lambda x: None if x is None else x * unit
    levels = derive_levels(pts, d, pcfg.levels, metres(pcfg.v0), pcfg.fork, pcfg.base_layer, metres(pcfg.min_voxel))
    m, n = pcfg.cells
    cells, cam_label = split_cells(cc[:, :2], m, n)
    if pcfg.v0 is None and pcfg.anchor_px is not None:
        focal = float(np.median([c.K[0, 0] for c in scene.cameras]))  # of the training images
        v0 = resolution_v0(pts, levels, focal, pcfg.anchor_px, pcfg.cell_anchors, cell_of(pts[:, :2], cells))
        levels = derive_levels(pts, d, pcfg.levels, v0, pcfg.fork, pcfg.base_layer, metres(pcfg.min_voxel))
    xyz, level = build_anchors(pts, levels)
    normal = anchor_normals(xyz, pts)
    t2 = time.perf_counter()
    anchor_cell = cell_of(xyz[:, :2], cells)
    assigned, train = assign(cams, xyz, level, levels, anchor_cell, len(cells), progress)
    t3 = time.perf_counter()
    response = None
    if held_out is not None and scene.use_exposure:
        from core.exposure import response_from_tracks

        r = response_from_tracks(scene, held_out)
        response = None if r is None else {"slope": r.slope.round(4).tolist(), "pairs": r.pairs}
    names = [c.name for c in scene.cameras]
    blocks, arrays = [], []
    for k, cell in enumerate(cells):
        core = anchor_cell == k
        tr = train[k] | core
        core_cams = [names[i] for i in np.where(cam_label == k)[0]]
        # core cameras always train their own cell, even where they see none of its anchors
        cam_idx = sorted(set(np.where(assigned[:, k])[0]) | set(np.where(cam_label == k)[0]))
        sel = np.where(tr)[0]
        arrays.append(
            {"xyz": xyz[sel].astype(np.float32), "level": level[sel], "core": core[sel], "normal": normal[sel]}
        )
        blocks.append(
            Block(
                id=k,
                bounds=Bounds(min=cell[0], max=cell[1]),
                core_cameras=core_cams,
                cameras=[names[i] for i in cam_idx],
                core_anchors=int(core.sum()),
                train_anchors=int(len(sel)),
                anchor_file=f"blocks/{k}.npz",
            )
        )
    plan = Plan(
        config_hash=config_hash,
        alignment=T.tolist(),
        levels=LevelsModel(**levels.__dict__),
        cells=(m, n),
        blocks=blocks,
        n_anchors=int(len(xyz)),
        response=response,
        georef=georef,
        timings={"align_s": t1 - t0, "anchors_s": t2 - t1, "assign_s": t3 - t2, "response_s": time.perf_counter() - t3},
    )
    extras = {
        "xyz": xyz,
        "level": level,
        "anchor_cell": anchor_cell,
        "cam_label": cam_label,
        "assigned": assigned,
        "centers": cc,
        "cells": cells,
    }
    return plan, arrays, extras


def write_plan(run_dir: Path, plan: Plan, arrays, extras) -> Path:
    from .picture import partition_picture

    out = Path(run_dir) / "plan"
    with atomic_dir(out) as tmp:
        (tmp / "blocks").mkdir()
        for b, a in zip(plan.blocks, arrays):
            np.savez(tmp / b.anchor_file, **a)
        partition_picture(tmp / "partition.png", plan, extras)
        (tmp / "plan.json").write_text(plan.model_dump_json(indent=2))
        if plan.georef is not None:  # the same, on its own, for other tools
            (tmp / "georef.json").write_text(plan.georef.model_dump_json(indent=2))
    return out


def load_plan(run_dir: Path) -> Plan:
    p = Path(run_dir) / "plan" / "plan.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no plan; run `giga-orchestrate plan` first")
    return Plan.model_validate_json(p.read_text())


def load_block_anchors(run_dir: Path, plan: Plan, block_id: int) -> dict:
    b = plan.blocks[block_id]
    p = Path(run_dir) / "plan" / b.anchor_file
    with np.load(p) as z:
        return {k: z[k] for k in z.files}
