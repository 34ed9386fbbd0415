"""The merged Gaussians as a 3D Tiles 1.1 tileset that CesiumJS (and the tools built on it)
streams with level of detail: the model is already a level-of-detail hierarchy split into
cells, and that is the tree.

- The root places the model on the globe: its `transform` takes the tileset's frame (x east,
  y north, z up; metres with a georeference) to WGS84 Earth-centred coordinates at the
  georeference's origin (a stated default place without one).
- One child per plan cell; under it a tile holds the Gaussians of one anchor level, its
  children the next finer level (refine "ADD": a closer view adds detail on top, as our renderer
  adds the levels up to L(d)); a level with more than `cap` Gaussians in a tile splits into a
  quadtree on the ground plane first.
- `geometricError` of a tile holding level l is that level's voxel size scaled so that CesiumJS's
  default maximumScreenSpaceError (16 px) switches levels at the distances our renderer does
  for the photos' focal length (`Levels.level_for`); the finest level's tiles have 0.
- Each tile's content is a glb whose one mesh primitive is a point primitive with
  KHR_gaussian_splatting attributes, its data in a KHR_gaussian_splatting_compression_spz_2
  payload (`merger.spz`): the form CesiumJS renders. glTF is y-up; 3D Tiles turn it to z-up, so
  positions, rotations and SH are written in glTF's axes.

Tiles are written one at a time as the tree is built (memory: the splats once, plus one tile),
inside a temporary folder swapped in when complete (`core.atomic.atomic_dir`)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

import numpy as np

from . import spz

CAP = 100_000  # Gaussians per tile before a level splits into quadrants (about 2 MB of SPZ)
MAX_DEPTH = 16  # quadtree depth at one level (coincident splats cannot split further)
DEFAULT_ORIGIN = (0.0, 0.0, 0.0)  # lat, lon, height where an un-georeferenced model is placed
GLTF_FROM_TILE = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # (x, y, z) z-up -> (x, z, -y) y-up
EXTENSIONS = ["KHR_gaussian_splatting", "KHR_gaussian_splatting_compression_spz_2"]
# Attribute names: the extension's "KHR_gaussian_splatting:SCALE" form is an error to the Khronos
# glTF-Validator (which does not know the extension: core glTF wants "_" before an application's
# own semantics); CesiumJS reads both forms, so the tiles use the one that validates.
PREFIX = "_"


def rotate_sh(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """SH coefficients [N, B, 3] of a colour over directions d, re-expressed for directions R d
    (exact: each band is closed under rotation; solved on 64 spread directions)."""
    import torch

    from .sh import sh_basis

    B = sh.shape[1]
    if B == 1:
        return sh.copy()
    deg = int(round(math.sqrt(B))) - 1
    k = np.arange(64) + 0.5
    z = 1 - 2 * k / 64
    phi = math.pi * (1 + 5**0.5) * k
    D = np.c_[np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z]  # new-frame directions
    Y_new = sh_basis(torch.as_tensor(D), deg).numpy()
    Y_old = sh_basis(torch.as_tensor(D @ R), deg).numpy()  # the same directions in the old frame: R^T d
    W = np.linalg.lstsq(Y_new, Y_old, rcond=None)[0]  # [B, B]: c_new = W c_old
    return np.einsum("ij,njc->nic", W, sh)


def splat_glb(g: dict, idx: np.ndarray, center: np.ndarray) -> bytes:
    """The glb of the splats `idx` of `g` (tileset frame, `quats` w x y z, linear scales and
    opacities), positions relative to `center`."""
    import pygltflib as gl
    import torch

    from worker.render import quat_to_rotmat

    from .ply import _rotmat_to_quat

    C = GLTF_FROM_TILE
    p = (g["means"][idx] - center) @ C.T
    R = quat_to_rotmat(torch.as_tensor(g["quats"][idx], dtype=torch.float64)).numpy()
    q = _rotmat_to_quat(C @ R)  # w x y z
    sh = rotate_sh(g["sh"][idx], C)
    blob = spz.pack(p, q[:, [1, 2, 3, 0]], g["scales"][idx], g["opacities"][idx], sh)
    blob += b"\0" * (-len(blob) % 4)
    n = len(idx)
    lo, hi = p.min(0), p.max(0)
    acc = [
        gl.Accessor(componentType=gl.FLOAT, count=n, type=gl.VEC3, min=lo.tolist(), max=hi.tolist()),
        gl.Accessor(componentType=gl.UNSIGNED_BYTE, normalized=True, count=n, type=gl.VEC4),
        gl.Accessor(componentType=gl.FLOAT, count=n, type=gl.VEC3),
        gl.Accessor(componentType=gl.FLOAT, count=n, type=gl.VEC4),
    ]
    attrs = {"POSITION": 0, "COLOR_0": 1, f"{PREFIX}SCALE": 2, f"{PREFIX}ROTATION": 3}
    deg = int(round(math.sqrt(sh.shape[1]))) - 1
    for l in range(1, deg + 1):
        for m in range(2 * l + 1):
            attrs[f"{PREFIX}SH_DEGREE_{l}_COEF_{m}"] = len(acc)
            acc.append(gl.Accessor(componentType=gl.FLOAT, count=n, type=gl.VEC3))
    prim = gl.Primitive(
        attributes=gl.Attributes(),
        mode=gl.POINTS,
        extensions={
            "KHR_gaussian_splatting": {
                "kernel": "ellipse",
                "colorSpace": "srgb_rec709_display",
                "extensions": {"KHR_gaussian_splatting_compression_spz_2": {"bufferView": 0}},
            }
        },
    )
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="giga-orchestrate"),
        extensionsUsed=EXTENSIONS,
        extensionsRequired=EXTENSIONS,
        scene=0,
        scenes=[gl.Scene(nodes=[0])],
        nodes=[gl.Node(mesh=0)],
        meshes=[gl.Mesh(primitives=[prim])],
        accessors=acc,
        bufferViews=[gl.BufferView(buffer=0, byteOffset=0, byteLength=len(blob))],
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(blob)
    d = gltf.to_dict()
    d["meshes"][0]["primitives"][0]["attributes"] = attrs  # pygltflib's Attributes knows the core names only
    out = gl.GLTF2.from_dict(d)
    for a in out.accessors:
        a.byteOffset = None  # no bufferView: the SPZ payload provides the values
    out.set_binary_blob(blob)
    return b"".join(out.save_to_bytes())


@dataclass
class Tile:
    """A node of the tree: absolute axis-aligned bounds in the tileset frame, its own origin
    (`center`), the content it wrote (or None) and its children."""

    lo: np.ndarray
    hi: np.ndarray
    center: np.ndarray
    error: float
    content: Optional[str] = None
    count: int = 0
    level: int = -1
    children: list = field(default_factory=list)

    def to_json(self, parent_center: np.ndarray) -> dict:
        half = 0.5 * (self.hi - self.lo)
        mid = 0.5 * (self.hi + self.lo) - self.center
        t = np.eye(4)
        t[:3, 3] = self.center - parent_center
        d = {
            "boundingVolume": {"box": [*mid, half[0], 0, 0, 0, half[1], 0, 0, 0, half[2]]},
            "geometricError": self.error,
            "refine": "ADD",
            "transform": t.T.ravel().tolist(),
        }
        if self.content is not None:
            d["content"] = {"uri": self.content}
        if self.children:
            d["children"] = [c.to_json(self.center) for c in self.children]
        return d


def splat_bounds(g: dict, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of the splats' 3-sigma extents."""
    r = 3.0 * g["scales"][idx].max(1, keepdims=True)
    return (g["means"][idx] - r).min(0), (g["means"][idx] + r).max(0)


def tile_error(errors: list[float], l: int) -> float:
    """geometricError of a tile holding level l (the finest: 0; before level 0: twice level 0's)."""
    if l >= len(errors) - 1:
        return 0.0
    return errors[max(l, 0)] * (2.0 if l < 0 else 1.0)


class Tiler:
    """Builds the tree over `g` (tileset frame; `xy`: the plan's ground-plane coordinates the
    cells and quadrants are cut in; `level` per splat), writing each tile's glb under `root`."""

    def __init__(self, g: dict, xy: np.ndarray, level: np.ndarray, errors: list[float], root: Path, cap: int = CAP):
        self.g, self.xy, self.level, self.errors, self.root, self.cap = g, xy, level, errors, root, cap
        self.K = len(errors)
        self.written = 0
        self.on_tile: Callable[[int], None] = lambda n: None

    def error(self, l: int) -> float:
        return tile_error(self.errors, l)

    def build(self, sel: np.ndarray, rect, l: int, name: str, depth: int = 0) -> Optional[Tile]:
        if len(sel) == 0:
            return None
        lv = self.level[sel]
        while l < self.K and not (lv == l).any():  # a level with nothing here: the next one
            l += 1
        here, deeper = sel[lv == l], sel[lv > l]
        x0, y0, x1, y1 = rect
        if len(here) > self.cap and depth < MAX_DEPTH and (x1 - x0) > 0:
            xm, ym = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            kids, xy = [], self.xy[sel]
            for k, (qx0, qy0, qx1, qy1) in enumerate(
                [(x0, y0, xm, ym), (xm, y0, x1, ym), (x0, ym, xm, y1), (xm, ym, x1, y1)]
            ):
                m = (xy[:, 0] >= qx0) & (xy[:, 1] >= qy0)
                m &= (xy[:, 0] < qx1) if k % 2 == 0 else (xy[:, 0] <= qx1)
                m &= (xy[:, 1] < qy1) if k < 2 else (xy[:, 1] <= qy1)
                t = self.build(sel[m], (qx0, qy0, qx1, qy1), l, f"{name}{k}", depth + 1)
                if t is not None:
                    kids.append(t)
            return self._join(None, kids, self.error(l - 1), l)
        lo, hi = splat_bounds(self.g, here)
        center = np.round(0.5 * (lo + hi), 3)
        uri = f"tiles/{name}_L{l}.glb"
        (self.root / uri).parent.mkdir(parents=True, exist_ok=True)
        (self.root / uri).write_bytes(splat_glb(self.g, here, center))
        self.written += 1
        self.on_tile(self.written)
        kids = [] if len(deeper) == 0 else [self.build(deeper, rect, l + 1, name, depth)]
        t = Tile(lo, hi, center, self.error(l) if len(deeper) else 0.0, uri, len(here), l)
        return self._join(t, [k for k in kids if k is not None], t.error, l)

    @staticmethod
    def _join(t: Optional[Tile], kids: list, error: float, l: int) -> Optional[Tile]:
        if t is None:
            if not kids:
                return None
            lo = np.min([k.lo for k in kids], 0)
            hi = np.max([k.hi for k in kids], 0)
            t = Tile(lo, hi, np.round(0.5 * (lo + hi), 3), error, level=l)
        for k in kids:
            t.lo, t.hi = np.minimum(t.lo, k.lo), np.maximum(t.hi, k.hi)
        t.children = kids
        return t


def level_errors(levels, focal_px: float, unit: float) -> list[float]:
    """Per level, the geometricError (tileset units: `unit` per training-frame unit) that makes a
    viewer at 16 px screen-space error refine from level l to l+1 where L(d) does: at
    d = d_max / fork^(l + 1/2), where the error projects to 16 px at `focal_px`."""
    return [16.0 * levels.d_max / (focal_px * levels.fork ** (l + 0.5)) * unit for l in range(levels.K)]


def write_tileset(
    out: Path,
    parts: Iterable[tuple[int, dict, np.ndarray, np.ndarray]],
    errors: list[float],
    ecef: np.ndarray,
    cap: int = CAP,
    progress: Optional[Callable[[int], None]] = None,
    then: Optional[Callable[[Path], dict]] = None,
) -> dict:
    """Writes `out/tileset.json` and `out/tiles/*.glb`, one plan cell at a time: `parts` yields
    (cell index, its splats in the tileset frame (x east, y north, z up), their ground-plane xy
    in the plan's frame, their levels), so memory holds one cell. `errors` per level
    (`level_errors`), `ecef` the root transform; `then(folder)`: more to write into the folder
    before it is swapped in (its dict joins the summary). Returns a summary."""
    from core.atomic import atomic_dir

    with atomic_dir(out) as tmp:
        kids, written, n = [], [0], 0
        for c, g, xy, level in parts:
            if len(level) == 0:
                continue
            tiler = Tiler(g, xy, level, errors, tmp, cap)
            tiler.written = written[0]
            if progress is not None:
                tiler.on_tile = progress
            # the quadtree over what the cell holds: a Gaussian of an anchor near the cell's edge
            # may lie past it
            (x0, y0), (x1, y1) = xy.min(0), xy.max(0)
            t = tiler.build(np.arange(len(level)), (x0, y0, x1, y1), 0, f"c{c}_")
            written[0], n = tiler.written, n + len(level)
            if t is not None:
                kids.append(t)
        if not kids:
            raise ValueError("no Gaussians to tile")
        root = Tiler._join(None, kids, tile_error(errors, -1), -1)
        ext = float(np.linalg.norm(root.hi - root.lo))
        tree = root.to_json(np.zeros(3))
        tree["transform"] = (ecef @ np.asarray(json_matrix(tree["transform"]))).T.ravel().tolist()
        tree["geometricError"] = max(root.error, ext / 10)
        tileset = {
            "asset": {"version": "1.1", "generator": "giga-orchestrate"},
            "extensionsUsed": ["3DTILES_content_gltf"],
            "extensionsRequired": ["3DTILES_content_gltf"],
            "extensions": {"3DTILES_content_gltf": {"extensionsUsed": EXTENSIONS, "extensionsRequired": EXTENSIONS}},
            "geometricError": max(root.error, ext),
            "root": tree,
        }
        (tmp / "tileset.json").write_text(json.dumps(tileset, indent=1))
        more = then(tmp) if then is not None else {}
    return {"tiles": written[0], "splats": int(n), "levels": len(errors), **more}


def json_matrix(m: list) -> np.ndarray:
    """A 3D Tiles column-major 16-vector as a 4x4 matrix."""
    return np.asarray(m, float).reshape(4, 4).T


def walk(tileset: dict):
    """(tile, its computed 4x4 transform) for every tile, root first."""
    stack = [(tileset["root"], np.eye(4))]
    while stack:
        t, parent = stack.pop()
        M = parent @ json_matrix(t["transform"]) if "transform" in t else parent
        yield t, M
        stack.extend((c, M) for c in t.get("children", []))


# --- a run's model, in the tileset's frame -------------------------------------------------------


def tile_frame(plan) -> np.ndarray:
    """4x4 from the training (aligned) frame to the tileset's: east-north-up metres with a
    georeference (the outputs' frame), else the aligned frame itself (z up, SfM units)."""
    return plan.out_from_aligned() if plan.georef is not None else np.eye(4)


def place(plan) -> tuple[np.ndarray, tuple[float, float, float], bool]:
    """(root transform to ECEF, (lat, lon, height) it stands at, georeferenced?)."""
    from core.geodesy import Origin, ecef_from_enu

    if plan.georef is not None:
        o = plan.georef.origin_
        return ecef_from_enu(o), (o.lat, o.lon, o.height), True
    return ecef_from_enu(Origin(*DEFAULT_ORIGIN)), DEFAULT_ORIGIN, False


def model_cells(merged, cams, plan, sh_degree: int) -> Iterator[tuple[int, dict, np.ndarray, np.ndarray]]:
    """Every level of the merged model, one block (= plan cell) at a time, as `write_tileset`
    takes them: (cell index, splats in the tileset frame, ground-plane xy in the plan's frame,
    level), SH fitted over the training cameras (`merger.export`)."""
    import torch

    from core.similarity import decompose
    from worker.views import level_fn

    from .export import export_block
    from .ply import to_world

    M = tile_frame(plan)
    R = torch.as_tensor(decompose(M)[1], dtype=torch.float32, device=merged.device)
    ids = {b.id: i for i, b in enumerate(plan.blocks)}
    for bid, m in merged.blocks:
        e = export_block(m, cams, level_fn(merged.levels), merged.levels.K, R, sh_degree, "finest")
        xy = e["means"][:, :2].detach().cpu().double().numpy()
        yield ids[bid], to_world(e, M), xy, e["level"].cpu().numpy()


def model_splats(merged, cams, plan, sh_degree: int) -> dict:
    """All of `model_cells` in one dict of splats (for checks: what the tiles should hold)."""
    parts = [g for _, g, _, _ in model_cells(merged, cams, plan, sh_degree)]
    return {k: np.concatenate([p[k] for p in parts]) for k in ("means", "quats", "scales", "opacities", "sh")}


def ply_cells(ply: Path, plan) -> Iterator[tuple[int, dict, np.ndarray, np.ndarray]]:
    """A PLY in the outputs' frame (merged/gaussians.ply, when no merged model is at hand) as
    `model_cells` gives it: each splat's level is the one whose voxel its largest axis matches,
    its cell the plan cell its centre lies in (the PLY is read whole)."""
    from core.similarity import decompose
    from planner.cells import in_cell

    from .ply import read_ply, to_world

    g = read_ply(ply)
    A = plan.aligned_from_out()
    aligned = to_world(g, A)  # positions and sizes in the plan's frame (SH as they were)
    xy = aligned["means"][:, :2]
    if plan.georef is None:  # the tileset frame is the aligned one: SH turned there too
        g = {**aligned, "sh": rotate_sh(g["sh"], decompose(A)[1])}
    lv = plan.lv()
    ratio = lv.v0 / np.maximum(aligned["scales"].max(1), 1e-12)
    level = np.clip(np.round(np.log(ratio) / np.log(lv.fork)), 0, lv.K - 1).astype(np.int64)
    cell = np.full(len(xy), -1, dtype=np.int64)
    for i, b in enumerate(plan.blocks):
        m = (cell < 0) & in_cell(xy, (tuple(b.bounds.min), tuple(b.bounds.max)))
        cell[m] = i
    cell[cell < 0] = 0
    for c in range(len(plan.blocks)):
        m = cell == c
        yield c, {k: v[m] for k, v in g.items() if k != "background"}, xy[m], level[m]


def camera_poses(scene, plan, indices) -> list[dict]:
    """Cameras in the tileset frame for a viewer: centre, forward and up (x right, y down,
    z forward cameras), vertical field of view, size, name."""
    from core.similarity import decompose

    M = tile_frame(plan) @ plan.T  # SfM -> tileset frame
    s, R, t = decompose(M)
    out = []
    for i in indices:
        c = scene.cameras[i]
        Rt = c.R @ R.T  # tileset frame -> camera
        out.append(
            {
                "index": int(i),
                "name": c.name,
                "center": (s * R @ c.center + t).tolist(),
                "forward": Rt[2].tolist(),
                "up": (-Rt[1]).tolist(),
                "width": int(c.width),
                "height": int(c.height),
                "K": np.asarray(c.K).tolist(),
            }
        )
    return out


def overview(g: dict, sel: np.ndarray, width: int = 1280, height: int = 720) -> dict:
    """A pose that shows the splats `sel` whole: from the south, 40 degrees down, 60 degree field."""
    c = np.median(g["means"][sel], 0)
    r = float(np.percentile(np.linalg.norm(g["means"][sel, :2] - c[:2], axis=1), 95)) + 1e-6
    d = 1.6 * r / math.tan(math.radians(30))
    el = math.radians(40)
    pos = c + d * np.array([0.0, -math.cos(el), math.sin(el)])
    f = (c - pos) / np.linalg.norm(c - pos)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    fx = width / (2 * math.tan(math.radians(30)))
    K = [[fx, 0, width / 2], [0, fx, height / 2], [0, 0, 1]]
    return {
        "center": pos.tolist(),
        "forward": f.tolist(),
        "up": np.cross(right, f).tolist(),
        "width": width,
        "height": height,
        "K": K,
    }


def export_run(
    run_dir: Path, cfg, scene, plan, out: Path, sh_degree: int = 3, cap: int = CAP, progress=None, device="cpu"
) -> dict:
    """`export --format 3dtiles`: the run's merged model (merged/model.pt, every level of detail,
    one block at a time; else merged/gaussians.ply) as a tileset in `out`, with `viewer.json`
    (poses for `view --tiles`) and the TSDF mesh's tileset in `out/mesh`."""
    from core.similarity import decompose

    model = run_dir / "merged" / "model.pt"
    ply = run_dir / "merged" / "gaussians.ply"
    if model.is_file():
        from .export import training_cameras
        from .merge import load_merged

        merged = load_merged(model, cfg).to(device)
        cams = training_cameras(scene, plan, cfg, merged.device)
        parts, source = model_cells(merged, cams, plan, sh_degree), str(model)
    elif ply.is_file():
        parts, source = ply_cells(ply, plan), str(ply)
    else:
        raise FileNotFoundError(f"{model}: no merged model; run `giga-orchestrate run` first")
    train = scene.training_indices(cfg.scene)
    focal = float(np.median([scene.cameras[i].K[0, 0] for i in train]))
    errors = level_errors(plan.lv(), focal, decompose(tile_frame(plan))[0])
    ecef, lla, georef = place(plan)
    blocks, bounds, count = [], [], [0]

    def noted(parts):  # each cell's overview pose and extent, as it passes
        for c, g, xy, level in parts:
            count[0] += len(level)
            if len(level):
                b = plan.blocks[c]
                blocks.append({"id": b.id, "photos": len(b.cameras), "view": overview(g, np.arange(len(level)))})
                bounds.append((g["means"].min(0), g["means"].max(0)))
            yield c, g, xy, level

    mesh = run_dir / "merged" / "mesh_clean.ply"  # in the outputs' frame; the tileset's is the
    to_tile = np.eye(4) if georef else plan.aligned_from_out()  # aligned one without a georeference
    xy_from_tile = plan.aligned_from_out() if georef else np.eye(4)
    cells = [((b.bounds.min[0], b.bounds.min[1]), (b.bounds.max[0], b.bounds.max[1])) for b in plan.blocks]

    def then(tmp: Path) -> dict:
        more = (
            {"mesh": write_mesh_tileset(tmp / "mesh", mesh, to_tile, xy_from_tile, cells, ecef)}
            if mesh.is_file()
            else {}
        )
        lo, hi = np.min([b[0] for b in bounds], 0), np.max([b[1] for b in bounds], 0)
        meta = {
            "title": f"{run_dir.name}: {count[0]:,} Gaussians",
            "note": ("" if georef else "not georeferenced: placed at lat 0, lon 0 in SfM units; ") + f"from {source}",
            "transform": ecef.T.ravel().tolist(),
            "origin": list(lla),
            "georeferenced": georef,
            "near": float(max(1e-3 * np.linalg.norm(hi - lo), 1e-3)),
            "cameras": camera_poses(scene, plan, range(len(scene.cameras))),
            "blocks": sorted(blocks, key=lambda b: b["id"]),
            "mesh": bool(more.get("mesh")),
        }
        (tmp / "viewer.json").write_text(json.dumps(meta, indent=1))
        return more

    info = write_tileset(out, noted(parts), errors, ecef, cap, progress, then)
    return {**info, "source": source, "georeferenced": georef, "origin": lla, "errors": errors}


# --- the TSDF mesh, as plain glTF triangles --------------------------------------------------------


def mesh_glb(V: np.ndarray, F: np.ndarray, colors: Optional[np.ndarray], center: np.ndarray) -> bytes:
    """Triangles (tileset frame, positions relative to `center`) as an unlit glb with vertex
    colours (KHR_materials_unlit: the colours are the fused photos', lighting is in them)."""
    import pygltflib as gl

    p = ((V - center) @ GLTF_FROM_TILE.T).astype(np.float32)
    idx = np.ascontiguousarray(F, dtype=np.uint32)
    parts = [p.tobytes(), idx.tobytes()]
    attrs = {"POSITION": 0}
    acc = [
        gl.Accessor(
            bufferView=0,
            componentType=gl.FLOAT,
            count=len(p),
            type=gl.VEC3,
            min=p.min(0).tolist(),
            max=p.max(0).tolist(),
        ),
        gl.Accessor(bufferView=1, componentType=gl.UNSIGNED_INT, count=idx.size, type=gl.SCALAR),
    ]
    if colors is not None:
        c = np.clip(np.rint(np.asarray(colors) * 255), 0, 255).astype(np.uint8)
        parts.append(np.c_[c, np.full(len(c), 255, np.uint8)].tobytes())  # VEC4: 4-byte aligned
        attrs["COLOR_0"] = 2
        acc.append(
            gl.Accessor(bufferView=2, componentType=gl.UNSIGNED_BYTE, normalized=True, count=len(c), type=gl.VEC4)
        )
    views, blob = [], b""
    targets = [gl.ARRAY_BUFFER, gl.ELEMENT_ARRAY_BUFFER, gl.ARRAY_BUFFER]
    for k, b in enumerate(parts):
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(b), target=targets[k]))
        blob += b + b"\0" * (-len(b) % 4)
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="giga-orchestrate"),
        extensionsUsed=["KHR_materials_unlit"],
        scene=0,
        scenes=[gl.Scene(nodes=[0])],
        nodes=[gl.Node(mesh=0)],
        meshes=[gl.Mesh(primitives=[gl.Primitive(attributes=gl.Attributes(**attrs), indices=1, material=0)])],
        materials=[
            gl.Material(
                pbrMetallicRoughness=gl.PbrMetallicRoughness(metallicFactor=0.0),
                doubleSided=True,
                extensions={"KHR_materials_unlit": {}},
            )
        ],
        accessors=acc,
        bufferViews=views,
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(blob)
    return b"".join(gltf.save_to_bytes())


def write_mesh_tileset(
    out: Path, mesh_ply: Path, to_tile: np.ndarray, xy_from_tile: np.ndarray, cells: list, ecef: np.ndarray
) -> int:
    """`out/tileset.json` and one glb per plan cell of the mesh in `mesh_ply` (`to_tile`: its
    frame to the tileset's; `xy_from_tile`: the tileset frame to the plan's, where the cells
    are). Returns the number of triangles."""
    import open3d as o3d

    from core.atomic import atomic_dir
    from planner.cells import in_cell

    m = o3d.io.read_triangle_mesh(str(mesh_ply))
    V = np.asarray(m.vertices) @ to_tile[:3, :3].T + to_tile[:3, 3]
    F = np.asarray(m.triangles)
    col = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
    if len(F) == 0:
        return 0
    cen = V[F].mean(1)
    xy = (cen @ xy_from_tile[:3, :3].T + xy_from_tile[:3, 3])[:, :2]
    with atomic_dir(out) as tmp:
        kids = []
        left = np.ones(len(F), bool)
        for c, rect in enumerate(cells):
            sel = left & in_cell(xy, rect)
            if c == len(cells) - 1:
                sel = left.copy()
            left &= ~sel
            if not sel.any():
                continue
            f = F[sel]
            used, inv = np.unique(f.ravel(), return_inverse=True)
            v = V[used]
            lo, hi = v.min(0), v.max(0)
            center = np.round(0.5 * (lo + hi), 3)
            uri = f"mesh_c{c}.glb"
            (tmp / uri).write_bytes(mesh_glb(v, inv.reshape(-1, 3), None if col is None else col[used], center))
            kids.append(Tile(lo, hi, center, 0.0, uri, int(sel.sum())))
        root = Tiler._join(None, kids, 0.0, -1)
        tree = root.to_json(np.zeros(3))
        tree["transform"] = (ecef @ json_matrix(tree["transform"])).T.ravel().tolist()
        ext = float(np.linalg.norm(root.hi - root.lo))
        tree["geometricError"] = ext / 10
        tree["refine"] = "REPLACE"
        ts = {"asset": {"version": "1.1", "generator": "giga-orchestrate"}, "geometricError": ext, "root": tree}
        (tmp / "tileset.json").write_text(json.dumps(ts, indent=1))
    return int(len(F))


def read_tiles(folder: Path) -> dict:
    """Every Gaussian of a tileset written by `write_tileset`, back in the tileset frame (through
    each tile's transform below the root): means, quats (w x y z), scales, opacities, sh: what a
    viewer of the tiles draws with every tile loaded (for checks and tools)."""
    import pygltflib as gl
    import torch

    from worker.render import quat_to_rotmat

    from .ply import _rotmat_to_quat

    ts = json.loads((folder / "tileset.json").read_text())
    meta = folder / "viewer.json"  # the tileset frame's own place (the root's adds an offset)
    root = np.asarray(json.loads(meta.read_text())["transform"]).reshape(4, 4).T if meta.is_file() else None
    root = json_matrix(ts["root"]["transform"]) if root is None else root
    parts = []
    for t, T in walk(ts):
        if "content" not in t:
            continue
        glb = gl.GLTF2.load_binary(folder / t["content"]["uri"])
        ext = glb.meshes[0].primitives[0].extensions["KHR_gaussian_splatting"]["extensions"]
        view = glb.bufferViews[ext["KHR_gaussian_splatting_compression_spz_2"]["bufferView"]]
        blob = glb.binary_blob()[view.byteOffset or 0 : (view.byteOffset or 0) + view.byteLength]
        s = spz.unpack(blob)
        local = np.linalg.inv(root) @ T  # the tile's frame in the tileset's (a translation)
        C = GLTF_FROM_TILE
        q = s["quats_xyzw"][:, [3, 0, 1, 2]]
        R = quat_to_rotmat(torch.as_tensor(q)).numpy()
        parts.append(
            {
                "means": s["means"] @ C + local[:3, 3],  # C is orthogonal: C^T p, as rows
                "quats": _rotmat_to_quat(C.T @ R),
                "scales": s["scales"],
                "opacities": s["opacities"],
                "sh": rotate_sh(s["sh"], C.T),
            }
        )
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
