"""Global TSDF fusion within a memory budget (Open3D VoxelBlockGrid).

The aligned ground plane is cut into tiles on the voxel-block lattice. A tile allocates only the
voxel blocks near depth samples inside the tile plus a margin (truncation + two blocks), then
integrates the full depth frames that see it into those blocks, so every voxel of the tile, and of
its margin, receives exactly the updates (surface and free space) it gets in one global grid. Every tile uses the same global voxel lattice,
keeps the triangles whose centroid lies in its own tile, and shared border vertices are welded:
the joined mesh has no gaps and no duplicated faces. Tiles are split until their estimated voxel
block count fits the budget."""

from __future__ import annotations

import io
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

log = logging.getLogger(__name__)
BLOCK_RES = 8
BYTES_PER_VOXEL = 4 * (1 + 1 + 3)  # tsdf, weight, colour (float32)
HASH_OVERHEAD = 2.0  # hash map + Open3D bookkeeping per block, measured roughly


@dataclass
class Frame:
    depth: np.ndarray  # [H,W] float32 metric z-depth (0 = none)
    color: np.ndarray  # [H,W,3] float32 in [0,1]
    K: np.ndarray  # 3x3
    viewmat: np.ndarray  # 4x4 aligned-world -> camera


def _points(f: Frame, step: int = 2) -> np.ndarray:
    H, W = f.depth.shape
    v, u = np.mgrid[0:H:step, 0:W:step]
    d = f.depth[::step, ::step]
    m = d > 0
    x = (u[m] + 0.5 - f.K[0, 2]) / f.K[0, 0] * d[m]
    y = (v[m] + 0.5 - f.K[1, 2]) / f.K[1, 1] * d[m]
    Xc = np.stack([x, y, d[m]], -1)
    Ri = f.viewmat[:3, :3].T
    return (Xc - f.viewmat[:3, 3]) @ Ri.T


def pixel_footprint(points: np.ndarray, cams, sample: int = 20000, seed: int = 0) -> float:
    """Median over cameras [(K, viewmat, w, h)] of the size one pixel covers at the median depth
    of the points in front of it: the spacing of a frame's depth samples on the surface."""
    if len(points) > sample:
        points = points[np.random.default_rng(seed).choice(len(points), sample, replace=False)]
    sizes = []
    for K, vm, _, _ in cams:
        z = points @ vm[2, :3] + vm[2, 3]
        z = z[z > 0]
        if len(z):
            sizes.append(float(np.median(z)) / float(np.sqrt(K[0, 0] * K[1, 1])))
    if not sizes:
        raise ValueError("no SfM point lies in front of any camera")
    return float(np.median(sizes))


def frame_scale(footprint: float, voxel: float) -> float:
    """How much to resize depth frames so that one pixel covers one voxel at the median depth.
    Pixels coarser than the voxels fragment the fused surface even with exact depth (Open3D
    allocates and fills the blocks the depth samples reach): on the demo's ground-truth frames a
    pixel of 1.9 voxels gives recall 0.89 at tau, one of 0.95 voxels 0.95, one of 3.8 voxels 0.26
    (Open3D's weight threshold 3)."""
    return footprint / voxel


def block_bytes(voxel: float) -> float:
    return BLOCK_RES**3 * BYTES_PER_VOXEL * HASH_OVERHEAD


def estimate_blocks(pts: np.ndarray, voxel: float, trunc: float) -> int:
    bs = voxel * BLOCK_RES
    q = np.floor(pts / bs).astype(np.int64)
    r = int(np.ceil(trunc / bs))
    u = np.unique(q, axis=0)
    return int(len(u) * (2 * r + 1) * 2)


def plan_tiles(all_pts: np.ndarray, voxel: float, trunc: float, budget_mb: float):
    """Split the xy extent recursively until each tile's block estimate fits the budget."""
    max_blocks = int(budget_mb * 2**20 / block_bytes(voxel))
    lo, hi = all_pts[:, :2].min(0) - voxel, all_pts[:, :2].max(0) + voxel
    bs = voxel * BLOCK_RES
    lo = np.floor(lo / bs) * bs  # tile borders on the block lattice
    tiles, todo = [], [(lo, np.ceil(hi / bs) * bs)]
    while todo:
        a, b = todo.pop()
        inside = np.all((all_pts[:, :2] >= a) & (all_pts[:, :2] < b), 1)
        need = estimate_blocks(all_pts[inside], voxel, trunc) if inside.any() else 0
        if need <= max_blocks or (b - a).max() <= 4 * bs:
            if inside.any():
                tiles.append((a, b, need))
            continue
        ax = int(np.argmax(b - a))
        mid = a.copy()
        mid[ax] = np.floor((a[ax] + b[ax]) / 2 / bs) * bs
        b1 = b.copy()
        b1[ax] = mid[ax]
        todo += [(a, b1), (mid, b)]
    return tiles, max_blocks


def fuse_tile(frames, a, b, voxel, trunc, block_count, depth_max, min_weight: float = 3.0):
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=BLOCK_RES,
        block_count=int(block_count),
        device=dev,
    )
    margin = trunc + 2 * voxel * BLOCK_RES
    lo, hi = a - margin, b + margin
    used = integrated = 0
    for f in frames:
        H, W = f.depth.shape
        v, u = np.mgrid[0:H, 0:W]
        d = f.depth
        x = (u + 0.5 - f.K[0, 2]) / f.K[0, 0] * d
        y = (v + 0.5 - f.K[1, 2]) / f.K[1, 1] * d
        Xc = np.stack([x, y, d], -1)
        Xw = (Xc - f.viewmat[:3, 3]) @ f.viewmat[:3, :3]
        inside = (d > 0) & np.all((Xw[..., :2] >= lo) & (Xw[..., :2] < hi), -1)
        if not inside.any():
            continue
        used += 1
        alloc = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.where(inside, d, 0).astype(np.float32))))
        dt = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d.astype(np.float32))))
        ct = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.color.astype(np.float32))))
        # K as it is: Open3D looks a voxel's depth up in pixel floor(u), whose centre is at +0.5 as
        # ours are (moving the principal point by half a pixel, as here before, left the demo's
        # exact ground-truth depth fused 2.3 cm below the ground at a 3 cm voxel)
        intr = o3c.Tensor(f.K, o3c.float64)
        extr = o3c.Tensor(f.viewmat, o3c.float64)
        mult = float(trunc / voxel)  # Open3D takes the truncation in voxels
        try:
            coords = vbg.compute_unique_block_coordinates(alloc, intr, extr, 1.0, float(depth_max), mult)
        except RuntimeError:  # no block of this frame falls in range
            continue
        if coords.shape[0] == 0:  # (Open3D refuses an empty key set)
            continue
        vbg.integrate(coords, dt, ct, intr, intr, extr, 1.0, float(depth_max), mult)
        integrated += 1
    if used == 0 or integrated == 0:
        return None, used
    mesh = vbg.extract_triangle_mesh(weight_threshold=float(min_weight)).to_legacy()
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    C = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.zeros_like(V)
    if len(F) == 0:
        return None, used
    cen = V[F].mean(1)
    keep = np.all((cen[:, :2] >= a) & (cen[:, :2] < b), 1)
    return (V, F[keep], C), used


def weld_key(V: np.ndarray, voxel: float) -> np.ndarray:
    """Integer keys [N,3] of vertices: equal for vertices closer than 1e-3 voxel (one vertex)."""
    return np.round(V / (voxel * 1e-3)).astype(np.int64)


def weld(parts, voxel):
    """Join tile meshes; vertices closer than 1e-3 voxel are one vertex."""
    import open3d as o3d

    if not parts:
        return o3d.geometry.TriangleMesh()
    Vs, Fs, Cs, off = [], [], [], 0
    for V, F, C in parts:
        Vs.append(V)
        Cs.append(C)
        Fs.append(F + off)
        off += len(V)
    V = np.concatenate(Vs)
    F = np.concatenate(Fs)
    C = np.concatenate(Cs)
    key = weld_key(V, voxel)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    F = inv[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    used = np.unique(F)
    remap = np.full(len(first), -1)
    remap[used] = np.arange(len(used))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V[first][used]), o3d.utility.Vector3iVector(remap[F]))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(C[first][used], 0, 1))
    return mesh


class TileParts:
    """The fused tiles' meshes (V, F, C in the aligned frame; None for a tile with no triangle),
    read one at a time in tile order, from a `TileStore` (a survey: the driver never holds them
    all) or held in memory (no store)."""

    def __init__(self, tiles, voxel: float, held: Optional[dict] = None, store: Optional["TileStore"] = None):
        self.boxes = [(np.asarray(a), np.asarray(b)) for a, b, _ in tiles]
        self.voxel, self.held, self.store = voxel, held, store

    def __call__(self):
        for k in range(len(self.boxes)):
            part = self.held.get(k) if self.held is not None else self.store.part(k)
            yield part if part is not None and len(part[1]) else None

    def weld(self):
        """The whole mesh in memory (`weld`): tests and small scenes."""
        return weld([p for p in self() if p is not None], self.voxel)


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def fuse(
    frames: list[Frame],
    voxel: float,
    trunc: float,
    budget_mb: float,
    depth_max: float,
    progress=None,
    min_weight: float = 3.0,
):
    """`fuse_stream` over frames already in memory, welded (tests, small scenes)."""
    parts, st = fuse_stream(lambda i: frames[i], len(frames), voxel, trunc, budget_mb, depth_max, progress, min_weight)
    return parts.weld(), st


class _FrameCache:
    """Frames kept from the first pass if all of them fit a quarter of the budget (a small scene
    is rendered once); otherwise none is, and each tile renders the frames it needs."""

    def __init__(self, make: Callable[[int], Frame], budget_mb: float):
        self.make, self.kept = make, {}
        self.room: float | None = budget_mb * 2**20 / 4

    def __call__(self, i: int) -> Frame:
        if i in self.kept:
            return self.kept[i]
        f = self.make(i)
        size = f.depth.nbytes + f.color.nbytes
        if self.room is not None and size <= self.room:
            self.kept[i] = f
            self.room -= size
        elif self.room is not None:
            self.kept.clear()
            self.room = None
        return f


def frames_extent(frame: Callable[[int], Frame], indices, bs: float, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """The first pass over frames `indices`: each one's ground box [len, 4] (NaN where it has no
    depth) and the voxel blocks (of side `bs`) the surface touches."""
    keys = np.zeros((0, 3), np.int64)
    boxes = np.full((len(indices), 4), np.nan)
    pending = []
    for j, i in enumerate(indices):
        p = _points(frame(int(i)), step=2)
        if len(p):
            boxes[j] = [*p[:, :2].min(0), *p[:, :2].max(0)]
            pending.append(np.unique(np.floor(p / bs).astype(np.int64), axis=0))
        if len(pending) >= 32 or (j == len(indices) - 1 and pending):
            keys = np.unique(np.concatenate([keys] + pending), axis=0)
            pending = []
        if progress:
            progress(j + 1, len(indices), "meshing: surface extent")
    return boxes, keys


def fuse_stream(
    frame: Callable[[int], Frame],
    n: int,
    voxel: float,
    trunc: float,
    budget_mb: float,
    depth_max: float,
    progress=None,
    min_weight: float = 3.0,
    store: Optional[TileStore] = None,
    pool: Optional[Callable] = None,
):
    """-> (Open3D mesh in the aligned frame, stats). Frames are made on demand (`frame(i)`, a
    render) and never all held: a first pass keeps only each frame's ground box and the set of
    voxel blocks the surface touches (which grows with the surface, not with the number of
    frames); each tile then re-makes just the frames whose box reaches it. `budget_mb` bounds the
    whole process: a tile's grid gets what the process does not already use. With a `store`,
    finished tiles are kept on disk and a rerun with the same store fuses only the rest. With a
    `pool` (`orchestrator.merge_tasks.RayTiles`), the tiles still to fuse go to it as jobs and
    come back as (k, part, node, frames rendered) when done, in any order; a pool with an
    `extent(n, bs, progress)` makes the first pass too."""
    bs = voxel * BLOCK_RES
    frames = _FrameCache(frame, budget_mb)
    layout = store.layout() if store is not None else None
    first = 0
    if layout is not None:  # a resumed fusion: the layout of the one that was cut short
        boxes, tiles, max_blocks, grid_mb = layout
    else:
        extent = getattr(pool, "extent", None)  # the first pass spread too, when the pool can
        boxes, keys = extent(n, bs, progress) if extent else frames_extent(frames, range(n), bs, progress)
        first = n
        if len(keys) == 0:
            raise ValueError("TSDF fusion: no depth samples in any frame")
        grid_mb = max(16.0, (budget_mb - _rss_mb()) * 0.6)
        tiles, max_blocks = plan_tiles((keys + 0.5) * bs, voxel, trunc, grid_mb)
        if store is not None:
            store.save_layout(boxes, tiles, max_blocks, grid_mb)
    margin = trunc + 2 * bs
    results, renders, todo, nodes, finished, triangles = {}, 0, [], {}, 0, 0

    def keep(k: int, part) -> int:
        """Hold a finished tile without a store (with one, it is read back from disk when the
        mesh is written: the driver never holds them all); -> its triangle count."""
        if store is None:
            results[k] = part
        return 0 if part is None else len(part[1])

    for k, (a, b, need) in enumerate(tiles):
        done, part = store.get(k) if store is not None else (False, None)
        if done:
            triangles += keep(k, part)
            finished += 1
            continue
        near = np.nonzero(
            (boxes[:, 0] <= b[0] + margin)
            & (boxes[:, 2] >= a[0] - margin)
            & (boxes[:, 1] <= b[1] + margin)
            & (boxes[:, 3] >= a[1] - margin)
        )[0]
        blocks = max(1024, min(max_blocks, int(need * 1.5) + 1024))
        if pool is not None:  # fused elsewhere (Ray tasks): the frames are rendered there
            job = {"k": k, "near": [int(i) for i in near], "a": a, "b": b, "blocks": blocks, "voxel": voxel}
            todo.append({**job, "trunc": trunc, "depth_max": depth_max, "min_weight": min_weight})
            continue
        renders += len([i for i in near if int(i) not in frames.kept])
        part, _ = fuse_tile((frames(int(i)) for i in near), a, b, voxel, trunc, blocks, depth_max, min_weight)
        if store is not None:
            store.put(k, part)
        triangles += keep(k, part)
        finished += 1
        if progress:
            progress(finished, len(tiles), "meshing: TSDF tiles")
    if todo:
        for k, part, node, rendered in pool(todo):
            if store is not None:
                store.put(k, part)
            triangles += keep(k, part)
            renders += rendered
            nodes[node] = nodes.get(node, 0) + 1
            finished += 1
            if progress:
                progress(finished, len(tiles), "meshing: TSDF tiles")
    if triangles == 0:
        log.warning("TSDF fusion produced no surface (too little opaque depth: train longer?)")
    stats = {"tiles": len(tiles), "max_blocks_per_tile": max_blocks, "voxel": voxel, "trunc": trunc}
    kept = store.kept if store is not None else 0
    stats |= {"grid_budget_mb": grid_mb, "frames": n, "frame_renders": first + renders, "tiles_kept": kept}
    if nodes:
        stats["tile_nodes"] = nodes  # tiles fused per node (Ray tasks)
    return TileParts(tiles, voxel, held=None if store is not None else results, store=store), stats


def stored_part(folder: Path, k: int):
    """Tile k's mesh in the `TileStore` folder `folder`, read by any process that sees it (a merge
    task on another node): (V, F, C), or None (no triangle, not fused, cut short)."""
    try:
        with np.load(Path(folder) / f"tile_{k:05d}.npz") as z:
            return None if z["F"].size == 0 else (z["V"], z["F"], z["C"])
    except (OSError, ValueError, EOFError):
        return None


class TileStore:
    """The finished tiles of one fusion on disk (each its own file, written atomically), so a
    merge that is killed keeps them and its rerun fuses only the missing ones. `identity` names
    what they belong to (the merge settings and the block results): a store of another identity
    is emptied first. The tile layout and the frames' ground boxes are kept too, so a resumed
    fusion does not render every frame again to find them."""

    def __init__(self, folder: Path, identity: str):
        from core.atomic import write_json

        self.folder = Path(folder)
        tag = self.folder / "identity.json"
        try:
            same = json.loads(tag.read_text()).get("identity") == identity
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder.mkdir(parents=True)
            write_json(tag, {"identity": identity})
        self.kept = 0

    def _save(self, name: str, **arrays) -> None:
        from core.atomic import write_bytes

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        write_bytes(self.folder / name, buf.getvalue())

    def _load(self, name: str) -> Optional[dict]:
        try:
            with np.load(self.folder / name) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError):  # missing, or cut short by a kill: not kept
            return None

    def layout(self):
        z = self._load("layout.npz")
        if z is None:
            return None
        tiles = [(a, b, int(n)) for a, b, n in zip(z["a"], z["b"], z["need"])]
        return z["boxes"], tiles, int(z["max_blocks"]), float(z["grid_mb"])

    def save_layout(self, boxes, tiles, max_blocks: int, grid_mb: float) -> None:
        a = np.array([t[0] for t in tiles]).reshape(-1, 2)
        b = np.array([t[1] for t in tiles]).reshape(-1, 2)
        need = np.array([t[2] for t in tiles], np.int64)
        self._save("layout.npz", boxes=boxes, a=a, b=b, need=need, max_blocks=max_blocks, grid_mb=grid_mb)

    def get(self, k: int):
        """(True, part or None) for a finished tile, (False, None) for one still to fuse."""
        z = self._load(f"tile_{k:05d}.npz")
        if z is None:
            return False, None
        self.kept += 1
        return True, (None if z["V"].size == 0 and z["F"].size == 0 else (z["V"], z["F"], z["C"]))

    def part(self, k: int):
        """Tile k's mesh as `fuse_tile` gave it (None: no triangle, or not fused)."""
        return stored_part(self.folder, k)

    def put(self, k: int, part) -> None:
        V, F, C = part if part is not None else (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)))
        self._save(f"tile_{k:05d}.npz", V=V, F=F, C=C)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def raycast_depth(rs, K: np.ndarray, viewmat: np.ndarray, width: int, height: int):
    """z-depth [H,W] (0 = no hit) and camera-space normals facing the camera [H,W,3] of the
    meshes in an Open3D RaycastingScene, pixel centres at +0.5."""
    import open3d as o3d

    R, t = viewmat[:3, :3], viewmat[:3, 3]
    c = -R.T @ t
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T  # z = 1 rays
    dw = d @ R
    n = np.linalg.norm(dw, axis=1)
    rays = np.concatenate([np.broadcast_to(c, dw.shape), dw / n[:, None]], 1).astype(np.float32)
    hit = rs.cast_rays(o3d.core.Tensor(rays))
    th = hit["t_hit"].numpy()
    z = np.where(np.isfinite(th), th / n, 0).reshape(height, width).astype(np.float32)
    nc = hit["primitive_normals"].numpy() @ R.T
    nc = np.where((nc * d).sum(-1, keepdims=True) > 0, -nc, nc).reshape(height, width, 3)
    return z, nc


def frames_from_mesh(mesh, cameras, images=None) -> list[Frame]:
    """Exact depth frames of a mesh by ray casting (cameras in the mesh's frame): fusing them is
    the reference for what the TSDF should reproduce."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    frames = []
    for i, c in enumerate(cameras):
        z, _ = raycast_depth(rs, c.K, c.viewmat, c.width, c.height)
        col = images[i] if images is not None else np.full((c.height, c.width, 3), 0.5, np.float32)
        frames.append(Frame(z, col, c.K, c.viewmat))
    return frames


def clean(mesh, min_fraction: float):
    """Drop connected components with fewer than `min_fraction` of the triangles (floaters)."""
    import copy

    m = copy.deepcopy(mesh)
    if len(m.triangles) == 0:
        return m
    cl, n, _ = m.cluster_connected_triangles()
    cl, n = np.asarray(cl), np.asarray(n)
    m.remove_triangles_by_mask(n[cl] < min_fraction * len(cl))
    m.remove_unreferenced_vertices()
    return m
