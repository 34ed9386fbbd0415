"""The fused mesh written to PLY one TSDF tile at a time, so the driver never holds the whole
mesh (a survey's is millions of triangles; welding, cleaning and writing 1.5 million of them
whole took a process to 1.3 GB, `bench.mesh_write`).

What `merger.tsdf.weld` + Open3D's `compute_vertex_normals` + `merger.tsdf.clean` do to the
whole mesh is done here tile by tile, with only what tiles share in memory: a vertex can be
shared by two tiles only within a few voxels of their common border (a tile keeps the triangles
whose centroid lies inside it, and a triangle is smaller than a voxel), so those *border*
vertices are welded across tiles and written first; every other vertex belongs to one tile and
is written with it. The clean mesh drops the connected components (triangles joined by an edge,
as Open3D's `cluster_connected_triangles`) holding fewer than `min_fraction` of the triangles: a
first pass finds each tile's components and joins them through the edges tiles share, a second
writes both files."""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.atomic import TMP_SUFFIX, atomic_path

from .tsdf import weld_key

VERTEX = np.dtype([("p", "<f8", 3), ("n", "<f8", 3), ("c", "u1", 3)])  # Open3D's PLY vertex
FACE = np.dtype([("k", "u1"), ("i", "<u4", 3)])
BORDER_VOXELS = 2.0  # a shared vertex lies within this many voxels of a tile's border


def components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of n nodes joined by the edges (a[i], b[i]): each node's smallest
    member (hooking roots to the smaller root, then shortcutting; numpy only)."""
    parent = np.arange(n)
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    while len(a):
        pa, pb = parent[a], parent[b]
        diff = pa != pb
        if not diff.any():
            break
        lo, hi = np.minimum(pa[diff], pb[diff]), np.maximum(pa[diff], pb[diff])
        np.minimum.at(parent, hi, lo)
        while True:
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    return parent


@dataclass
class _Tile:
    """One tile's share of the mesh: its distinct referenced vertices (in the outputs' frame) and
    faces in them, the vertex normals' sums, each face's tile-local component, the vertices' weld
    keys and which lie near the tile's border; `border`: the border vertices' global index, else
    -1 (set once every tile's border keys are known, `_Border.number`)."""

    P: np.ndarray
    C: np.ndarray
    F: np.ndarray
    nsum: np.ndarray
    comp: np.ndarray
    ncomp: int
    uk: np.ndarray
    near: np.ndarray
    border: np.ndarray | None = None

    def save(self, path: Path) -> None:
        np.savez(path, **{k: v for k, v in vars(self).items() if k not in ("ncomp", "border")}, ncomp=self.ncomp)

    @staticmethod
    def load(path: Path) -> "_Tile":
        with np.load(path) as z:
            return _Tile(**{k: z[k] for k in z.files if k != "ncomp"}, ncomp=int(z["ncomp"]))


class _Border:
    """The border vertices of all tiles, welded by their key (`merger.tsdf.weld`'s rounding)."""

    def __init__(self, keys: np.ndarray):
        self.keys = keys[unique_rows(keys)[0]] if len(keys) else np.zeros((0, 3), np.int64)

    def index(self, keys: np.ndarray) -> np.ndarray:
        if len(self.keys) == 0 or len(keys) == 0:
            return np.full(len(keys), -1)
        # rows as one sortable value each: lexicographic search on a structured view
        view = lambda k: np.ascontiguousarray(k).view([("", k.dtype)] * 3).reshape(-1)  # noqa: E731
        kk, q = view(self.keys), view(keys)
        i = np.searchsorted(kk, q).clip(0, len(kk) - 1)
        return np.where(kk[i] == q, i, -1)

    def number(self, t: _Tile) -> _Tile:
        """`t` with its border vertices' global indices."""
        t.border = np.full(len(t.uk), -1)
        t.border[t.near] = self.index(t.uk[t.near])
        return t


def unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`np.unique(keys, axis=0, return_index=True, return_inverse=True)[1:]` for integer rows
    [N,3], sorted the same way (lexicographic) but with `np.lexsort` (several times faster)."""
    if len(keys) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.lexsort(keys.T[::-1])
    s = keys[order]
    start = np.ones(len(s), bool)
    start[1:] = np.any(s[1:] != s[:-1], axis=1)
    group = np.cumsum(start) - 1
    inv = np.empty(len(keys), np.int64)
    inv[order] = group
    first = np.full(group[-1] + 1, len(keys))
    np.minimum.at(first, group, order)  # the first occurrence, as np.unique gives it
    return first, inv


def _present(idx: np.ndarray, n: int) -> np.ndarray:
    """The distinct values of `idx` (integers in [0, n)), sorted: `np.unique` by a mask."""
    mask = np.zeros(n, bool)
    mask[idx.reshape(-1)] = True
    return np.nonzero(mask)[0]


def _edges(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces' edges as sorted vertex pairs [3F,2] and the face of each."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.sort(e, axis=1), np.tile(np.arange(len(F)), 3)


def _distinct(part, box, voxel: float):
    """A tile's distinct vertices (`merger.tsdf.weld`'s rounding) that its faces use: -> (V, F,
    C, their keys, which lie near the tile's border)."""
    V, F, C = part
    key = weld_key(V, voxel)
    first, inv = unique_rows(key)
    F = inv[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    used = _present(F, len(first))
    remap = np.full(len(first), -1)
    remap[used] = np.arange(len(used))
    V, C = V[first[used]], C[first[used]]
    a, b = box
    reach = BORDER_VOXELS * voxel
    near = np.any((V[:, :2] < a + reach) | (V[:, :2] >= b - reach), axis=1)
    return V, remap[F], C, key[first[used]], near


def _tile(part, box, voxel: float, transform: np.ndarray) -> _Tile:
    """A tile's share of the mesh in the frame of `transform`."""
    V, F, C, uk, near = _distinct(part, box, voxel)
    P = V @ transform[:3, :3].T + transform[:3, 3]
    tn = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    # (Open3D's vertex normals: the faces' cross products summed, i.e. weighted by area; one
    # bincount over the corners in the order np.add.at would add them, corner 0 of every face first)
    corners = F.reshape(-1, order="F")
    tn3 = np.tile(tn, (3, 1))
    nsum = np.stack([np.bincount(corners, tn3[:, c], minlength=len(P)) for c in range(3)], 1)
    e, face = _edges(F)
    ue, einv = np.unique(e[:, 0] << 32 | e[:, 1], return_inverse=True)  # tile-local indices < 2^32
    lab = components(len(F) + len(ue), face, len(F) + einv.reshape(-1))[: len(F)]
    roots = _present(lab, len(F))  # (a face's label is a face index: its component's smallest)
    comp = np.searchsorted(roots, lab)
    return _Tile(P, np.clip(C, 0, 1), F, nsum, comp, int(comp.max()) + 1 if len(comp) else 0, uk, near)


def tile_share(part, box, voxel: float, transform: np.ndarray, dest: Path) -> np.ndarray | None:
    """Pass 1 of `write_tile_mesh` for one tile, on its own (a merge task may do it on any node
    that sees `dest`): the tile's share of the mesh saved to `dest`; -> the weld keys of its
    vertices near its border (None: a tile with no triangle, nothing saved)."""
    if part is None:
        return None
    t = _tile(part, box, voxel, transform)
    t.save(dest)
    return t.uk[t.near]


def _ply_header(n_vertices: int, n_faces: int) -> bytes:
    return (
        "ply\nformat binary_little_endian 1.0\ncomment Created by giga-orchestrate\n"
        f"element vertex {n_vertices}\nproperty double x\nproperty double y\nproperty double z\n"
        "property double nx\nproperty double ny\nproperty double nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {n_faces}\nproperty list uchar uint vertex_indices\nend_header\n"
    ).encode()


def _vertices(P, n, C) -> np.ndarray:
    out = np.empty(len(P), VERTEX)
    out["p"] = P
    out["n"] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    out["c"] = np.round(np.clip(C, 0, 1) * 255)
    return out


def _faces(F) -> np.ndarray:
    out = np.empty(len(F), FACE)
    out["k"] = 3
    out["i"] = F
    return out


def write_tile_mesh(parts, transform: np.ndarray, path: Path, clean_path: Path, min_fraction: float, pool=None) -> dict:
    """Write the welded mesh of the tile meshes `parts` (`merger.tsdf.TileParts`, in the aligned
    frame) to `path` and its clean version to `clean_path`, both in the frame `transform` (4x4)
    maps to; -> their vertex and triangle counts. Reads every tile once (pass 1 keeps what it
    made of each tile in a scratch folder beside `path` for passes 2 and 3) and holds one tile
    and the border vertices at a time. `pool(parts, transform, jobs)`, given, does pass 1
    (`tile_share` of each job (tile k, its scratch file)) elsewhere and yields (k, keys) in any
    order (`orchestrator.merge_tasks.RayShares`: Ray tasks); the files are the same either way."""
    boxes, voxel = parts.boxes, parts.voxel
    # pass 1: each tile's share and the border vertices; 2: what each tile's components join; 3: both files
    scratch = tempfile.TemporaryDirectory(prefix=".mesh.", suffix=TMP_SUFFIX, dir=Path(path).parent)
    tmp = scratch.name
    jobs = [(k, Path(tmp) / f"t{k}.npz") for k in range(len(boxes))]
    if pool is None:
        got = dict((k, tile_share(part, boxes[k], voxel, transform, dest)) for (k, dest), part in zip(jobs, parts()))
    else:
        got = dict(pool(parts, transform, jobs))
    kept = [dest for k, dest in jobs if got.get(k) is not None]  # in tile order: the same bytes
    keys = [got[k] for k, _ in jobs if got.get(k) is not None]
    border = _Border(np.concatenate(keys) if keys else np.zeros((0, 3), np.int64))
    nb = len(border.keys)
    bP, bC, bN, seen = np.zeros((nb, 3)), np.zeros((nb, 3)), np.zeros((nb, 3)), np.zeros(nb, bool)
    sizes, links_e, links_c, bv_comp_v, bv_comp_c, off = [], [], [], [], [], 0
    for name in kept:
        t = border.number(_Tile.load(name))
        on = t.border >= 0
        new = on.copy()
        new[on] = ~seen[t.border[on]]  # a vertex as its first tile has it (as `weld`)
        bP[t.border[new]], bC[t.border[new]] = t.P[new], t.C[new]
        seen[t.border[new]] = True
        np.add.at(bN, t.border[on], t.nsum[on])
        sizes.append(np.bincount(t.comp, minlength=t.ncomp))
        e, face = _edges(t.F)
        shared = on[e[:, 0]] & on[e[:, 1]]
        links_e.append(np.sort(t.border[e[shared]], axis=1))
        links_c.append(off + t.comp[face[shared]])
        fv = t.F.reshape(-1)
        hit = on[fv]
        bv_comp_v.append(t.border[fv[hit]])
        bv_comp_c.append(off + np.repeat(t.comp, 3)[hit])
        off += t.ncomp
    sizes = np.concatenate(sizes) if sizes else np.zeros(0, np.int64)
    total = int(sizes.sum())
    le = np.concatenate(links_e) if links_e else np.zeros((0, 2), np.int64)
    lc = np.concatenate(links_c) if links_c else np.zeros(0, np.int64)
    ue, einv = np.unique(le, axis=0, return_inverse=True)
    lab = components(off + len(ue), lc, off + einv.reshape(-1))[:off]
    big = np.bincount(lab, weights=sizes, minlength=off) >= min_fraction * total
    keep_comp = big[lab]  # per tile-local component (global numbering)
    bvv = np.concatenate(bv_comp_v) if bv_comp_v else np.zeros(0, np.int64)
    bvc = np.concatenate(bv_comp_c) if bv_comp_c else np.zeros(0, np.int64)
    border_used = np.zeros(nb, bool)
    border_used[bvv] = True  # referenced by some face (the rest lay in no tile's own triangles)
    border_kept = np.zeros(nb, bool)
    border_kept[bvv[keep_comp[bvc]]] = True
    # border vertices first, each tile's own vertices after them
    gb = np.cumsum(border_used) - 1
    gk = np.cumsum(border_kept) - 1
    counts = {"vertices": int(border_used.sum()), "triangles": 0, "clean_vertices": int(border_kept.sum())}
    counts["clean_triangles"] = 0
    with scratch:
        files = {n: open(Path(tmp) / n, "wb") for n in ("v", "f", "cv", "cf")}
        nv, nk, off = counts["vertices"], counts["clean_vertices"], 0
        try:
            for name in kept:
                t = border.number(_Tile.load(name))
                name.unlink()
                on = t.border >= 0
                own = np.nonzero(~on)[0]
                idx = np.full(len(t.P), -1, np.int64)
                idx[on] = gb[t.border[on]]
                idx[own] = nv + np.arange(len(own))
                nv += len(own)
                files["v"].write(_vertices(t.P[own], t.nsum[own], t.C[own]).tobytes())
                files["f"].write(_faces(idx[t.F]).tobytes())
                counts["triangles"] += len(t.F)
                kf = keep_comp[off + t.comp]
                off += t.ncomp
                Fk = t.F[kf]
                mine = np.zeros(len(t.P), bool)
                mine[Fk.reshape(-1)] = True
                mine &= ~on
                kidx = np.full(len(t.P), -1, np.int64)
                kidx[on] = gk[t.border[on]]
                ko = np.nonzero(mine)[0]
                kidx[ko] = nk + np.arange(len(ko))
                nk += len(ko)
                files["cv"].write(_vertices(t.P[ko], t.nsum[ko], t.C[ko]).tobytes())
                files["cf"].write(_faces(kidx[Fk]).tobytes())
                counts["clean_triangles"] += len(Fk)
        finally:
            for f in files.values():
                f.close()
        counts["vertices"], counts["clean_vertices"] = nv, nk
        for out, sel, v, f, n, m in (
            (path, border_used, "v", "f", nv, counts["triangles"]),
            (clean_path, border_kept, "cv", "cf", nk, counts["clean_triangles"]),
        ):
            with atomic_path(out, durable=False) as dest, open(dest, "wb") as dst:
                dst.write(_ply_header(n, m))
                dst.write(_vertices(bP[sel], bN[sel], bC[sel]).tobytes())
                for name in (v, f):
                    with open(Path(tmp) / name, "rb") as src:
                        shutil.copyfileobj(src, dst, 16 << 20)
    return counts
