"""Stages as functions from files to files under the run folder. A stage whose outputs exist and
were made from the same config (hash of the sections it depends on) is skipped."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

from rich.progress import Progress

from core.atomic import atomic_dir, write_json
from core.config import input_identity, merge_hash, plan_hash, train_hash
from core.errors import InputError

log = logging.getLogger(__name__)


def plan_identity(cfg, scene) -> str:
    """The plan hash for this config and scene: its settings and the content of its inputs."""
    return plan_hash(cfg, input_identity(cfg, [c.name for c in scene.cameras]))


def stage_plan(cfg, scene, run_dir: Path, force: bool = False, quiet: bool = False):
    from planner.georef import georeference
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
    georef = georeference(scene, cfg)
    if georef is not None:
        for line in georef.line().splitlines():
            (log.warning if line.startswith("warning") else log.info)("plan: %s", line.removeprefix("warning: "))
    with Progress(transient=True, disable=quiet) as prog:
        task = prog.add_task("planning: camera visibility", total=len(scene.cameras))
        p, arrays, extras = make_plan(
            scene,
            cfg.partition,
            h,
            seed=cfg.seed,
            progress=lambda i, n: prog.update(task, completed=i),
            held_out=(scene.held_out(cfg.scene) if cfg.scene.exposure == "exif" else None),
            georef=georef,
        )
    if p.response is not None:
        log.info("plan: %s", p.tone().describe())
    write_plan(run_dir, p, arrays, extras)
    return p


def block_done(run_dir: Path, cfg, plan, block_id: int) -> bool:
    """Whether a block is finished for this plan and train config: its result.json matches, and
    its checkpoint holds the final iteration (a corrupt one falls back to ckpt.prev.pt, or the
    block trains again from its newest good checkpoint: `worker.checkpoint.check_final`)."""
    from worker.checkpoint import check_final

    folder = Path(run_dir) / "blocks" / str(block_id)
    r = folder / "result.json"
    if not r.is_file():
        return False
    try:
        res = json.loads(r.read_text())
    except ValueError:
        return False
    th = train_hash(cfg)
    if not (
        res.get("plan_hash") == plan.config_hash
        and res.get("config_hash") == th
        and res.get("iterations") == cfg.train.iterations
    ):
        return False
    ok, note = check_final(folder, cfg.train.iterations, plan.config_hash, th)
    if note:
        log.warning("block %d: %s", block_id, note)
    return ok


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


def driver_device(cfg):
    """The device of the driver's own renders (TSDF frames, evaluation): its GPU when it has
    one, unless `train.device: cpu`. A driver without a GPU (a KubeRay head) renders on the CPU
    even with `train.device: cuda`, which is about the block actors."""
    from worker.device import resolve_device

    return resolve_device("cpu" if cfg.train.device == "cpu" else "auto")


def stage_merge(
    cfg, scene, plan, run_dir: Path, force: bool = False, quiet: bool = False, journal=None, accept_diverged=False
) -> Path:
    """Prune + stitch -> merged/model.pt, gaussians.ply; TSDF -> mesh.ply, mesh_clean.ply. All or
    nothing. A block far below the others (`merger.merge.diverged_blocks`) stops it first, unless
    `accept_diverged`."""
    from merger.export import write_splats
    from merger.merge import MergeError, diverged_blocks, save_merged, stitch
    from merger.mesh import fuse_merged
    from merger.meshfile import write_tile_mesh
    from merger.tsdf import TileStore

    run_dir = Path(run_dir)
    out = run_dir / "merged"
    h = merge_hash(cfg)
    sources = merge_sources(run_dir, plan)
    if not force and _merge_up_to_date(out, h, sources):
        log.info("merge: up to date, skipped")
        return out
    bad = diverged_blocks({k: r.get("train_psnr") for k, r in block_results(run_dir, plan).items()}, cfg.merge)
    if bad and not accept_diverged:
        k, why = sorted(bad.items())[0]
        more = f" (and block(s) {', '.join(sorted(bad)[1:])})" if len(bad) > 1 else ""
        raise MergeError(
            f"block {k}: {why}{more}: not merged; see `giga-orchestrate status {run_dir}`, train it again with other "
            "settings, or rerun with --accept-diverged to merge it anyway"
        )
    for k, why in sorted(bad.items()):
        log.warning("block %s: %s; merged anyway (--accept-diverged)", k, why)
    t0 = time.perf_counter()
    merged = stitch(run_dir, cfg, plan, scene)
    # finished TSDF tiles outlive a killed merge: the rerun of the same merge fuses only the rest
    store = TileStore(run_dir / "merged.tiles", hashlib.sha256(json.dumps([h, sources]).encode()).hexdigest())
    with atomic_dir(out) as tmp:
        save_merged(tmp / "model.pt", merged, plan)
        splat_pool = _splat_pool(merged, cfg, plan)
        # on a cluster the driver renders nothing (the tasks get CPU copies): it stays on the CPU
        merged.to(driver_device(cfg) if splat_pool is None else "cpu")
        ply = (tmp / "gaussians.ply", merged, scene, cfg, plan, cfg.merge.sh_degree, cfg.merge.lod)
        if splat_pool is None:
            n_ply = write_splats(*ply)
            ply_written = lambda: n_ply  # noqa: E731
        else:  # the PLY's tasks and the TSDF's go out together: no node waits for the last block's fit
            ply_written = _alongside(write_splats, *ply, pool=splat_pool)
        t1 = time.perf_counter()
        with Progress(transient=True, disable=quiet) as prog:
            task = prog.add_task("meshing: surface extent", total=len(scene.cameras))
            parts, st, scale = fuse_merged(
                merged,
                scene,
                plan,
                cfg,
                progress=lambda i, n, what: prog.update(task, description=what, completed=i, total=n),
                store=store,
                pool_for=_tile_pool(merged, cfg, plan),
            )
        if st.get("tiles_kept"):
            log.info("meshing: kept %d of %d TSDF tiles from an interrupted merge", st["tiles_kept"], st["tiles"])
        # welded, cleaned and written tile by tile (the whole mesh is never in memory)
        share_pool = _share_pool(cfg)
        mesh = write_tile_mesh(
            parts,
            plan.out_from_aligned(),
            tmp / "mesh.ply",
            tmp / "mesh_clean.ply",
            cfg.merge.min_component_fraction,
            pool=share_pool,
        )
        n_ply = ply_written()
        info = {
            "hash": h,
            "sources": sources,
            "anchors": merged.num_anchors,
            "gaussians": n_ply,
            "anchors_per_block": {str(i): m.num_anchors for i, m in merged.blocks},
            "mesh_triangles": mesh["triangles"],
            "clean_triangles": mesh["clean_triangles"],
            "sh_degree": cfg.merge.sh_degree,
            "lod": cfg.merge.lod,
            "tsdf": {**st, "frame_scale": scale},
            "merge_seconds": t1 - t0,
            "mesh_seconds": time.perf_counter() - t1,
            "frame": (
                "east-north-up metres at the georeference's origin (georef.json)"
                if plan.georef is not None
                else "input world frame (the COLMAP model's)"
            ),
        }
        if splat_pool is not None:
            info["ply_nodes"] = splat_pool.nodes  # blocks fitted per node (Ray tasks)
        if share_pool is not None:
            info["mesh_nodes"] = share_pool.nodes  # tiles' shares of the mesh per node (Ray tasks)
        if plan.georef is not None:  # what the PLY and the meshes are in, beside them
            write_json(tmp / "georef.json", plan.georef.model_dump())
        write_json(tmp / "merge.json", info)
    store.remove()
    return out


def _on_cluster(cfg) -> bool:
    """Whether the merge's work goes out as Ray tasks: this process drives a Ray cluster of more
    than one node (`run`, `submit`) and `merge.ray_tasks` is on; else the driver does it (on one
    machine its Open3D and torch threads use it already, and tasks would only add their start)."""
    import ray

    if not (cfg.merge.ray_tasks and ray.is_initialized()):
        return False
    return sum(1 for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) > 0) >= 2


def _tile_pool(merged, cfg, plan):
    """Ray tasks for the TSDF tiles on a cluster (`_on_cluster`), else None."""
    if not _on_cluster(cfg):
        return None
    from .merge_tasks import RayTiles

    return lambda scale: RayTiles(merged, cfg, plan, scale)


def _splat_pool(merged, cfg, plan):
    """Ray tasks for the PLY's blocks on a cluster (`_on_cluster`), else None."""
    if not _on_cluster(cfg):
        return None
    from .merge_tasks import RaySplats

    return RaySplats(merged, cfg, plan)


def _alongside(fn, *args, **kwargs):
    """fn(*args, **kwargs) started in a thread of its own (it only waits on Ray tasks and streams
    their answers to a file); -> wait(): its result, or its exception raised here. A daemon
    thread: a merge killed meanwhile does not wait for it."""
    import threading

    out: dict = {}

    def run():
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - raised again in the caller's thread
            out["error"] = e

    t = threading.Thread(target=run, name=f"merge-{fn.__name__}", daemon=True)
    t.start()

    def wait():
        t.join()
        if "error" in out:
            raise out["error"]
        return out["value"]

    return wait


def _share_pool(cfg):
    """Ray tasks for the mesh writer's tiles on a cluster (`_on_cluster`), else None."""
    if not _on_cluster(cfg):
        return None
    from .merge_tasks import RayShares

    return RayShares(cfg)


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


def block_results(run_dir: Path, plan) -> dict:
    """{block id: result.json} of the finished blocks."""
    out = {}
    for b in plan.blocks:
        r = Path(run_dir) / "blocks" / str(b.id) / "result.json"
        if r.is_file():
            out[str(b.id)] = json.loads(r.read_text())
    return out


def stage_eval(cfg, scene, plan, run_dir: Path, quiet: bool = False, extra=None) -> dict:
    """Held-out views of the merged model and of its PLY, the seam and per-block metrics, the
    mesh against `scene.gt_mesh` -> RUN_DIR/eval/renders and RUN_DIR/metrics.json, written once,
    with `extra()` (the run's timings and memory) added when given."""
    from merger import evaluate as ev
    from merger.merge import load_merged
    from worker.views import plan_views

    run_dir = Path(run_dir)
    dev = driver_device(cfg)
    check_merged(run_dir, plan)
    merged = load_merged(run_dir / "merged" / "model.pt", cfg).to(dev)
    test = scene.held_out(cfg.scene)
    views = plan_views(scene, plan, test, dev)
    ply_path = run_dir / "merged" / "gaussians.ply"
    tasks = _on_cluster(cfg) and len(test) > 1
    mesh_path = run_dir / "merged" / "mesh_clean.ply"
    with atomic_dir(run_dir / "eval") as tmp:
        (tmp / "renders").mkdir()
        if tasks:  # spread over the cluster: renders written by the tasks (the run folder is shared)
            from .merge_tasks import eval_views

            names = {scene.cameras[i].name for i in test}
            own = [b.id for b in plan.blocks if names & set(b.core_cameras)]
            gt = mesh_path if cfg.scene.gt_mesh is not None else None
            done = eval_views(merged, cfg, plan, test, tmp / "renders", ply_path, run_dir, own, gt)
            per = {scene.cameras[i].name: done["model"][scene.cameras[i].name] for i in test}
            ply, nodes = done["ply"], done["nodes"]
            merged.to(dev)
        else:
            per = ev.test_view_metrics(merged, scene, views, dev, tmp / "renders")
    m: dict = {"views": per}
    if tasks:
        m["eval_nodes"] = nodes  # the evaluation's tasks run per node (Ray tasks)
    if per:
        if not tasks:
            ply = ev.ply_metrics(ply_path, scene, test, dev, plan.tone(), plan.world)
        m.update(psnr=ev.mean_of(per, "psnr"), ssim=ev.mean_of(per, "ssim"))
        m.update(ply_psnr=ev.mean_of(ply, "psnr"), ply_ssim=ev.mean_of(ply, "ssim"))
        # without each held-out photo's own exposure: what tells two trainings apart
        m.update(psnr_matched=ev.mean_of(per, "psnr_matched"), ply_psnr_matched=ev.mean_of(ply, "psnr_matched"))
        m["seam"] = ev.seam_metrics(per, views, plan)
    merge_info = json.loads((run_dir / "merged" / "merge.json").read_text())
    m["gaussians"] = merge_info["gaussians"]
    m["anchors"] = merge_info["anchors"]
    blocks = block_results(run_dir, plan)
    m["blocks"] = {k: {f: v.get(f) for f in ("test_psnr", "train_seconds")} for k, v in blocks.items()}
    if tasks:
        m.update(ev.block_own_summary(done["own"], per))
    else:
        m.update(ev.block_own_metrics(run_dir, cfg, plan, scene, views, merged, per, dev))
    m["timings"] = {
        "plan_s": sum(plan.timings.values()),
        "merge_s": merge_info["merge_seconds"],
        "mesh_s": merge_info["mesh_seconds"],
        "train_s": {k: v.get("train_seconds") for k, v in blocks.items()},
    }
    if tasks and done["mesh"] is not None:
        m["mesh"] = done["mesh"]
    elif cfg.scene.gt_mesh is not None:
        m["mesh"] = ev.gt_mesh_metrics(cfg.scene.gt_mesh, mesh_path, plan, scene)
    if extra is not None:
        m.update(extra())
    write_json(run_dir / "metrics.json", m)
    return m
