"""Stages as functions from files to files under the run folder. A stage whose outputs exist and
were made from the same config (hash of the sections it depends on) is skipped."""

from __future__ import annotations

import errno
import json
import logging
import time
from pathlib import Path

import numpy as np
from rich.progress import Progress

from core.atomic import atomic_dir, write_json
from core.config import input_identity, merge_hash, plan_hash, train_hash
from core.errors import InputError

log = logging.getLogger(__name__)


def plan_identity(cfg, scene) -> str:
    """The plan hash for this config and scene: its settings and the content of its inputs."""
    return plan_hash(cfg, input_identity(cfg, [c.name for c in scene.cameras]))


def stage_plan(cfg, scene, run_dir: Path, force: bool = False, quiet: bool = False):
    from planner.plan import load_plan, make_plan, write_plan

    run_dir = Path(run_dir)
    h = plan_identity(cfg, scene)
    if not force:
        try:
            p = load_plan(run_dir)
            if p.config_hash == h:
                log.info("plan: up to date, skipped")
                return p
        except FileNotFoundError:
            pass
    with Progress(transient=True, disable=quiet) as prog:
        task = prog.add_task("planning: camera visibility", total=len(scene.cameras))
        p, arrays, extras = make_plan(
            scene,
            cfg.partition,
            h,
            seed=cfg.seed,
            progress=lambda i, n: prog.update(task, completed=i),
            held_out=(scene.held_out(cfg.scene) if cfg.scene.exposure == "exif" else None),
        )
    if p.response is not None:
        log.info("plan: %s", p.tone().describe())
    write_plan(run_dir, p, arrays, extras)
    return p


def block_done(run_dir: Path, cfg, plan, block_id: int) -> bool:
    r = Path(run_dir) / "blocks" / str(block_id) / "result.json"
    if not r.is_file():
        return False
    try:
        res = json.loads(r.read_text())
    except ValueError:
        return False
    return (
        res.get("plan_hash") == plan.config_hash
        and res.get("config_hash") == train_hash(cfg)
        and res.get("iterations") == cfg.train.iterations
    )


def result_digest(run_dir: Path, block_id: int) -> str | None:
    """Identity of a block's finished result (a retrained block has another one)."""
    import hashlib

    r = Path(run_dir) / "blocks" / str(block_id) / "result.json"
    return hashlib.sha256(r.read_bytes()).hexdigest()[:16] if r.is_file() else None


def merge_sources(run_dir: Path, plan) -> dict:
    """What a merge is made from: the plan and every block's result."""
    return {"plan_hash": plan.config_hash, "blocks": {str(b.id): result_digest(run_dir, b.id) for b in plan.blocks}}


class StaleMerge(InputError):
    pass


def check_merged(run_dir: Path, plan) -> dict:
    """merge.json of RUN_DIR/merged, checked against the current plan and block results."""
    p = Path(run_dir) / "merged" / "merge.json"
    try:
        info = json.loads(p.read_text())
    except (OSError, ValueError):
        raise StaleMerge(f"{p}: missing or unreadable; run `giga-orchestrate run` to merge again") from None
    src = info.get("sources") or {}
    now = merge_sources(run_dir, plan)
    if src.get("plan_hash") != now["plan_hash"]:
        raise StaleMerge(
            f"{run_dir / 'merged'}: made from another plan ({src.get('plan_hash')}, the run's plan is "
            f"{now['plan_hash']}); run `giga-orchestrate run` to merge again"
        )
    changed = sorted(k for k, v in now["blocks"].items() if (src.get("blocks") or {}).get(k) != v)
    if changed:
        raise StaleMerge(
            f"{run_dir / 'merged'}: block(s) {', '.join(changed)} were retrained after the merge; "
            "run `giga-orchestrate run` to merge again"
        )
    return info


def default_voxel(plan, cfg) -> float:
    return cfg.merge.voxel or float(plan.levels.v0 / plan.levels.fork ** max(0, plan.levels.K - 1)) * 0.5


def driver_device(cfg):
    """The device of the driver's own renders (TSDF frames, evaluation): its GPU when it has
    one, unless `train.device: cpu`. A driver without a GPU (a KubeRay head) renders on the CPU
    even with `train.device: cuda`, which is about the block actors."""
    from worker.device import resolve_device

    return resolve_device("cpu" if cfg.train.device == "cpu" else "auto")


def render_frames(merged, scene, plan, indices, max_side: int | None = None, scale: float = 1.0):
    """Depth + colour frames of the merged model for TSDF fusion, resized by `scale` (at most
    `max_side` pixels wide), without the pixels the photos' masks leave out."""
    from dataclasses import replace

    from merger.tsdf import Frame
    from worker.train import plan_views

    frames = []
    for v in plan_views(scene, plan, indices, merged.device):
        s = min(scale, max_side / max(v.width, v.height)) if max_side else scale
        if s != 1.0:
            w, h = max(1, round(v.width * s)), max(1, round(v.height * s))
            K = v.K.clone()
            K[0] *= w / v.width
            K[1] *= h / v.height
            v = replace(v, K=K, width=w, height=h)
        out = merged.render(replace(v, gain=1.0))  # the mesh's colours: the survey's exposure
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


def training_indices(scene, cfg) -> list[int]:
    test = set(scene.held_out(cfg.scene))
    return [i for i in range(len(scene.cameras)) if i not in test]


def write_splats(
    path: Path, merged, scene, cfg, plan, sh_degree: int, lod: str, crop=None, durable: bool = False
) -> int:
    """The merged model as a standard 3DGS PLY (merger/export.py): SH fitted over the training
    cameras, the levels of detail they render; `crop` on the plan's ground plane."""
    from merger.export import cameras_of, export_merged
    from merger.ply import to_world, write_ply
    from worker.train import plan_views

    cams = cameras_of(plan_views(scene, plan, training_indices(scene, cfg), merged.device))
    splats = export_merged(merged, cams, plan.T, sh_degree, lod, crop)
    return write_ply(path, {**to_world(splats, plan.T), "background": merged.background}, durable=durable)


def stage_merge(cfg, scene, plan, run_dir: Path, force: bool = False, quiet: bool = False, journal=None) -> Path:
    """Prune + stitch -> merged/model.pt, gaussians.ply; TSDF -> mesh.ply, mesh_clean.ply. All or nothing."""
    from merger.merge import merge_blocks, save_merged
    from merger.tsdf import clean, frame_scale, fuse_stream, pixel_footprint
    from planner.align import apply
    from worker.train import plan_views

    run_dir = Path(run_dir)
    out = run_dir / "merged"
    h = merge_hash(cfg)
    sources = merge_sources(run_dir, plan)
    if not force and _merge_up_to_date(out, h, sources):
        log.info("merge: up to date, skipped")
        return out
    t0 = time.perf_counter()
    merged = merge_blocks(run_dir, cfg, plan)
    from core.scene import background_colour

    merged.background = background_colour(
        cfg.scene.background, scene, training_indices(scene, cfg), response=plan.tone()
    )
    if cfg.scene.background == "ground":
        import torch

        from merger.backdrop import build_backdrop

        merged.backdrop = build_backdrop(
            scene,
            plan.T,
            training_indices(scene, cfg),
            merged.background,
            cell=cfg.train.coverage_cell,
            anchors=torch.cat([m.xyz.detach().cpu() for _, m in merged.blocks]),
            response=plan.tone(),
        )
    # depth for the mesh is rendered from the model, so every camera pose may be used (no image is)
    train_idx = list(range(len(scene.cameras)))
    with atomic_dir(out) as tmp:
        save_merged(tmp / "model.pt", merged, plan)
        merged.to(driver_device(cfg))
        n_ply = write_splats(tmp / "gaussians.ply", merged, scene, cfg, plan, cfg.merge.sh_degree, cfg.merge.lod)
        t1 = time.perf_counter()
        with Progress(transient=True, disable=quiet) as prog:
            task = prog.add_task("meshing: surface extent", total=len(train_idx))
            voxel = default_voxel(plan, cfg)
            trunc = cfg.merge.trunc_voxels * voxel
            depth_max = cfg.merge.max_depth or plan.levels.d_max * 1.5
            cams = camera_tuples(plan_views(scene, plan, train_idx))
            scale = frame_scale(pixel_footprint(apply(plan.T, scene.points), cams), voxel)
            # frames are rendered when fusion asks for them, one at a time (bounded memory)
            mesh, st = fuse_stream(
                lambda i: render_frames(merged, scene, plan, [train_idx[i]], cfg.merge.frame_max_side, scale)[0],
                len(train_idx),
                voxel,
                trunc,
                cfg.merge.memory_budget_mb,
                depth_max,
                min_weight=cfg.merge.min_weight,
                progress=lambda i, n, what: prog.update(task, description=what, completed=i, total=n),
            )
        Ti = np.linalg.inv(plan.T)
        mesh.transform(Ti)
        mesh.compute_vertex_normals()
        _write_mesh(tmp / "mesh.ply", mesh)
        cm = clean(mesh, cfg.merge.min_component_fraction)
        _write_mesh(tmp / "mesh_clean.ply", cm)
        info = {
            "hash": h,
            "sources": sources,
            "anchors": merged.num_anchors,
            "gaussians": n_ply,
            "anchors_per_block": {str(i): m.num_anchors for i, m in merged.blocks},
            "mesh_triangles": len(mesh.triangles),
            "clean_triangles": len(cm.triangles),
            "sh_degree": cfg.merge.sh_degree,
            "lod": cfg.merge.lod,
            "tsdf": {**st, "frame_scale": scale},
            "merge_seconds": t1 - t0,
            "mesh_seconds": time.perf_counter() - t1,
            "frame": "input world frame (the COLMAP model's)",
        }
        write_json(tmp / "merge.json", info)
    return out


EMPTY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
)


def _write_mesh(path: Path, mesh) -> None:
    import open3d as o3d

    if len(mesh.vertices) == 0:  # Open3D will not write an empty mesh; an empty PLY reads back empty
        from core.atomic import write_text

        write_text(path, EMPTY_PLY, durable=False)
        return
    if not o3d.io.write_triangle_mesh(str(path), mesh):  # Open3D reports failure only as False
        raise OSError(errno.EIO, "Open3D could not write the mesh (disk full or not writable?)", str(path))


def _merge_up_to_date(out: Path, h: str, sources: dict) -> bool:
    """The merge is reused while its settings, plan and block results match and model.pt loads
    (a corrupt model is merged again rather than failing every eval)."""
    from merger.merge import MergedModelError, load_merged_state

    try:
        info = json.loads((out / "merge.json").read_text())
    except (OSError, ValueError):
        return False
    if info.get("hash") != h or info.get("sources") != sources:
        return False
    try:
        load_merged_state(out / "model.pt")
    except MergedModelError as e:
        log.warning("merge: %s; merging again", e)
        return False
    return True


def ply_metrics(path: Path, scene, indices, dev, response=None) -> dict:
    """Test views of the exported PLY through a plain 3DGS render (world frame, SH colour, no
    decoder): what a splat viewer shows with its background set to the one the file names,
    scored like the model (at each photo's exposure: the file holds the survey's)."""
    from merger.evaluate import image_metrics
    from merger.export import render_splats
    from merger.ply import read_ply
    from worker.device import image_to, mask_to
    from worker.tone import Tone, expose

    g = read_ply(path)
    tone = None if response is None else Tone(response, dev)
    out = {}
    for i in indices:
        c = scene.cameras[i]
        img = expose(
            render_splats(g, c.viewmat, c.K, c.width, c.height, dev, g["background"]).image, scene.gain(i), tone
        )
        out[c.name] = image_metrics(img, image_to(scene.image_u8(i), dev), mask_to(scene.mask_u8(i), dev))
    return out


def stage_eval(cfg, scene, plan, run_dir: Path, quiet: bool = False) -> dict:
    import cv2
    import open3d as o3d
    import torch

    from merger.evaluate import border_distance, image_metrics, mesh_metrics
    from merger.merge import load_merged
    from planner.align import apply
    from worker.train import level_fn, load_block_model, plan_views, render_view

    run_dir = Path(run_dir)
    from worker.device import image_to, mask_to

    dev = driver_device(cfg)
    check_merged(run_dir, plan)
    merged = load_merged(run_dir / "merged" / "model.pt", cfg).to(dev)
    test = scene.held_out(cfg.scene)
    views = plan_views(scene, plan, test, dev)
    per = {}
    with atomic_dir(run_dir / "eval") as tmp:
        (tmp / "renders").mkdir()
        for v in views:
            out = merged.render(v)
            gt = image_to(scene.image_u8(v.index), dev)
            name = scene.cameras[v.index].name
            per[name] = image_metrics(out.image, gt, mask_to(scene.mask_u8(v.index), dev))
            img = (out.image.clamp(0, 1).cpu().numpy()[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
            # the image's own relative path (sub/a.jpg -> renders/sub/a.png): two images with the
            # same file name in different folders keep one render each
            dst = tmp / "renders" / Path(name).with_suffix(".png")
            dst.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(dst), img):
                raise OSError(errno.EIO, "OpenCV could not write the render (disk full or not writable?)", str(dst))
    m = {"views": per}
    if per:
        m["psnr"] = float(np.mean([x["psnr"] for x in per.values()]))
        m["ssim"] = float(np.mean([x["ssim"] for x in per.values()]))
        ply = ply_metrics(run_dir / "merged" / "gaussians.ply", scene, test, dev, plan.tone())
        m["ply_psnr"] = float(np.mean([x["psnr"] for x in ply.values()]))
        m["ply_ssim"] = float(np.mean([x["ssim"] for x in ply.values()]))
        xy = np.stack([v.center[:2].cpu().numpy() for v in views])
        bd = border_distance(xy, plan)
        cell = np.median(
            [
                abs(b.bounds.max[0] - b.bounds.min[0])
                for b in plan.blocks
                if b.bounds.max[0] is not None and b.bounds.min[0] is not None
            ]
            or [np.inf]
        )
        near = bd < max(0.15 * cell, 1e-9) if np.isfinite(cell) else bd < np.percentile(bd, 30)
        ps = np.array([x["psnr"] for x in per.values()])
        m["seam"] = {
            "border_psnr": float(ps[near].mean()) if near.any() else None,
            "interior_psnr": float(ps[~near].mean()) if (~near).any() else None,
            "border_views": int(near.sum()),
        }
    merge_info = json.loads((run_dir / "merged" / "merge.json").read_text())
    m["gaussians"] = merge_info["gaussians"]
    m["anchors"] = merge_info["anchors"]
    blocks = {}
    for b in plan.blocks:
        r = run_dir / "blocks" / str(b.id) / "result.json"
        if r.is_file():
            blocks[str(b.id)] = json.loads(r.read_text())
    m["blocks"] = {
        k: {"test_psnr": v.get("test_psnr"), "train_seconds": v.get("train_seconds")} for k, v in blocks.items()
    }
    # the same test views rendered by the block that owns them (its core camera), before pruning
    own = []
    for b in plan.blocks:
        vs = [v for v in views if scene.cameras[v.index].name in set(b.core_cameras)]
        if not vs or not (run_dir / "blocks" / str(b.id) / "ckpt.pt").is_file():
            continue
        bm, _ = load_block_model(run_dir / "blocks" / str(b.id), cfg, dev)
        with torch.no_grad():
            for v in vs:
                _, o = render_view(bm, v, level_fn(plan.lv()), background=merged.background_for(v))
                own.append(
                    (
                        scene.cameras[v.index].name,
                        image_metrics(
                            o.image, image_to(scene.image_u8(v.index), dev), mask_to(scene.mask_u8(v.index), dev)
                        )["psnr"],
                    )
                )
    if own:
        m["block_own_psnr"] = float(np.mean([p for _, p in own]))
        m["merged_minus_block_psnr"] = float(np.mean([per[n]["psnr"] - p for n, p in own]))
    m["timings"] = {
        "plan_s": sum(plan.timings.values()),
        "merge_s": merge_info["merge_seconds"],
        "mesh_s": merge_info["mesh_seconds"],
        "train_s": {k: v.get("train_seconds") for k, v in blocks.items()},
    }
    if cfg.scene.gt_mesh is not None:
        gt = o3d.io.read_triangle_mesh(str(cfg.scene.gt_mesh))
        if len(gt.triangles) == 0:
            raise ValueError(f"{cfg.scene.gt_mesh}: ground-truth mesh has no triangles")
        mesh = o3d.io.read_triangle_mesh(str(run_dir / "merged" / "mesh_clean.ply"))
        # compare in the aligned frame, inside the survey area: the 1-99 % box of the SfM points
        # cut to the ground box of the camera centres (the edges are seen only at grazing angles)
        gt.transform(plan.T)
        mesh.transform(plan.T)
        pts = apply(plan.T, scene.points)
        cc = apply(plan.T, np.stack([c.center for c in scene.cameras]))
        lo = np.maximum(np.quantile(pts, 0.01, 0), cc.min(0))
        hi = np.minimum(np.quantile(pts, 0.99, 0), cc.max(0))
        lo[2], hi[2] = -np.inf, np.inf
        cams = camera_tuples(plan_views(scene, plan, range(len(scene.cameras))))
        m["mesh"] = mesh_metrics(mesh, gt, lo, hi, cams=cams)
    write_json(run_dir / "metrics.json", m)
    return m
