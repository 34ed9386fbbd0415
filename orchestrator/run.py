"""The scheduler: plan -> train blocks on Ray actors -> merge + mesh -> evaluate.

It holds no state that is not on disk: a finished block is a result.json that matches the
plan and train config, a partial one is a checkpoint; killing and rerunning resumes."""

from __future__ import annotations

import json
import logging
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from core.errors import InputError, StageError

from .journal import Journal
from .stages import block_done, stage_eval, stage_merge, stage_plan

log = logging.getLogger(__name__)


class RunFailed(StageError):
    pass


def connect(cluster_cfg):
    """Start a local cluster sized to this machine ('') or join one ('auto' / address)."""
    import ray

    if ray.is_initialized():
        return False
    env = {"env_vars": {"RAY_AUTH_MODE": os.environ.get("RAY_AUTH_MODE", "token")}}
    if cluster_cfg.address:
        ray.init(address=cluster_cfg.address, runtime_env=env, log_to_driver=False, logging_level=logging.WARNING)
        return True
    if os.environ.get("RAY_ADDRESS"):  # inside a Ray job: its cluster and its runtime env
        ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False, logging_level=logging.WARNING)
        return True
    # Ray's own count honours cgroup limits (an 8-CPU container on a 128-core host is 8 CPUs)
    ray.init(
        address="local", include_dashboard=False, log_to_driver=False, runtime_env=env, logging_level=logging.WARNING
    )
    return True


def placement_for(cfg, n_blocks: int, journal: Journal | None = None):
    """Wait for expected GPUs (joined clusters only), then size the block actors."""
    import ray

    from .placement import plan_placement, wait_for_gpus

    def say(msg):
        log.warning(msg)
        if journal is not None:
            journal.log("waiting", stage="train", message=msg)

    joined = bool(cfg.cluster.address or os.environ.get("RAY_ADDRESS"))
    res = wait_for_gpus(cfg, ray.cluster_resources, say, joined)
    node_cpus = [n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")]
    return plan_placement(cfg, res, n_blocks, node_cpus), res


RUN_MARKS = ("config.yaml", "run.lock", "plan/plan.json", "blocks", "merged")


def is_run_folder(path: Path) -> bool:
    """Whether `path` is a folder a run made (it holds what a run writes first or last)."""
    path = Path(path)
    return any((path / m).exists() for m in RUN_MARKS) or any(path.glob("journal*.mcap"))


def check_run_folder(path: Path) -> None:
    """A run writes, replaces and sweeps files in its folder: refuse an existing folder that holds
    something else (a home folder, a project) before anything is written there."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: the run folder is a file; name a folder with --out (or `output:`)")
    if path.is_dir() and any(path.iterdir()) and not is_run_folder(path):
        raise InputError(
            f"{path}: not empty and not a giga-orchestrate run folder (no config.yaml, plan/ or journal); "
            "a run writes and removes files in its folder, so name a new or empty one with --out (or `output:`)"
        )


def fresh_dir(path: Path) -> Path:
    path = Path(path)
    if not path.exists():
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    k, cand = 0, path.with_name(f"{path.name}-{stamp}")
    while cand.exists():
        k += 1
        cand = path.with_name(f"{path.name}-{stamp}-{k}")
    return cand


def _block_size(b) -> int:
    return b.train_anchors * max(1, len(b.cameras))


def train_blocks(
    cfg, config_path: Path, plan, run_dir: Path, journal: Journal, on_update=None, stop_grace_s: float = 60.0
) -> dict:
    """Train every unfinished block on Ray actors; returns {block: result or error string}."""
    import ray

    from .signals import Interrupted, deferred
    from .worker_actor import BlockWorker

    todo = [b for b in plan.blocks if not block_done(run_dir, cfg, plan, b.id)]
    for b in plan.blocks:
        if b not in todo:
            journal.log("skipped", stage="train", block=b.id, reason="finished in an earlier run")
    if not todo:
        return {}
    cc = cfg.cluster
    pl, res = placement_for(cfg, len(todo), journal)
    n, opts = pl.actors, pl.options
    Actor = ray.remote(BlockWorker)

    def new_actor():
        return Actor.options(**opts, max_restarts=cc.max_retries, max_task_retries=cc.max_retries).remote(
            str(Path(config_path).resolve()), str(run_dir), pl.threads
        )

    queue = sorted(todo, key=_block_size, reverse=True)
    for b in queue:  # attempts count within this run: a block continued by a new run "started"
        (Path(run_dir) / "blocks" / str(b.id) / "attempts").unlink(missing_ok=True)
    for b in queue:
        journal.log("queued", stage="train", block=b.id, cameras=len(b.cameras), anchors=b.train_anchors)
    free = [new_actor() for _ in range(n)]
    journal.log("actors", stage="train", count=n, resources=opts, kind=pl.kind, threads=pl.threads, cluster=res)
    log.info("training on %s", pl.describe())
    inflight: dict = {}
    out: dict = {}
    with deferred():  # signals are acted on between Ray calls, not inside them
        try:
            _schedule(queue, free, inflight, out, new_actor, journal, cc, on_update)
        except Interrupted as e:
            _stop_blocks(run_dir, inflight, journal, str(e), stop_grace_s)
            raise
        finally:
            for a in free + [a for _, a in inflight.values()]:
                ray.kill(a)
    return out


def _schedule(queue, free, inflight, out, new_actor, journal, cc, on_update):
    import ray
    from ray.exceptions import RayActorError, RayTaskError

    from .signals import raise_pending

    while queue or inflight:
        raise_pending()
        while queue and free:
            b = queue.pop(0)
            a = free.pop()
            inflight[a.train.remote(b.id)] = (b.id, a)
            journal.log("submitted", stage="train", block=b.id)
        ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
        for ref in ready:
            bid, a = inflight.pop(ref)
            try:
                out[bid] = ray.get(ref)
                if out[bid].get("interrupted"):  # a stop request from another process
                    out[bid] = f"error: stopped at iteration {out[bid]['stopped_at']} by a stop request"
                idle = a
            except RayTaskError as e:
                msg = str(e.cause) if getattr(e, "cause", None) else str(e).splitlines()[-1]
                out[bid] = f"error: {msg}"
                journal.log("failed", stage="train", block=bid, error=msg)
                idle = a
            except RayActorError as e:
                out[bid] = f"error: worker died and its retries ({cc.max_retries}) are spent: {str(e).splitlines()[0]}"
                journal.log("failed", stage="train", block=bid, error=out[bid])
                ray.kill(a)
                idle = new_actor() if queue else None
            # an idle actor keeps its CPUs / GPU: release it once nothing is left to hand out, so
            # that a restarting actor elsewhere can be placed
            if idle is not None:
                if queue:
                    free.append(idle)
                else:
                    ray.kill(idle)
        if on_update:
            on_update()


def _stop_blocks(run_dir: Path, inflight: dict, journal: Journal, why: str, grace_s: float):
    """Ask the running blocks to checkpoint and return (the stop file), and wait up to
    `grace_s` for them; a second signal ends the wait."""
    import ray

    from .signals import pending, request_stop

    journal.log("interrupted", stage="train", signal=why, running=sorted(b for b, _ in inflight.values()))
    if not inflight:
        return
    request_stop(run_dir, why)
    log.warning("%s: asking %d running block(s) to checkpoint (up to %.0f s)", why, len(inflight), grace_s)
    t0 = time.time()
    while inflight and time.time() - t0 < grace_s:
        if len(pending()) > 1:
            log.warning("second signal: not waiting for the blocks")
            return
        ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
        for ref in ready:
            bid, actor = inflight.pop(ref)
            ray.kill(actor)
            try:
                r = ray.get(ref)
                journal.log(
                    "checkpointed", stage="train", block=bid, iteration=r.get("stopped_at", r.get("iterations"))
                )
            except Exception as e:  # a block that failed while stopping: its last checkpoint stands
                journal.log("failed", stage="train", block=bid, error=str(e).splitlines()[-1])


def read_progress(run_dir: Path, plan) -> dict:
    out = {}
    for b in plan.blocks:
        folder = Path(run_dir) / "blocks" / str(b.id)
        if (folder / "result.json").is_file():
            try:
                r = json.loads((folder / "result.json").read_text())
                out[b.id] = {
                    "state": "done",
                    "iteration": r["iterations"],
                    "total": r["iterations"],
                    "psnr": r.get("test_psnr"),
                    "gaussians": r.get("gaussians"),
                }
                continue
            except ValueError:
                pass
        p = folder / "progress.json"
        if p.is_file():
            try:
                d = json.loads(p.read_text())
                out[b.id] = {"state": "running", **d}
            except ValueError:
                out[b.id] = {"state": "running"}
        else:
            out[b.id] = {"state": "queued"}
    return out


def _stage_peak() -> float:
    """This process's peak RSS since the last call (MB), then a new peak starts."""
    from core.memory import peak_rss_mb, reset_peak

    p = peak_rss_mb()
    reset_peak()
    return p


def check_gt_mesh(cfg) -> None:
    """A ground-truth mesh that cannot serve (missing, no triangles) fails before training, not after."""
    from core.errors import InputError

    p = cfg.scene.gt_mesh
    if p is None:
        return
    if not Path(p).is_file():
        raise InputError(f"scene.gt_mesh: file not found ({p})")
    import open3d as o3d

    if len(o3d.io.read_triangle_mesh(str(p)).triangles) == 0:
        raise InputError(f"scene.gt_mesh: {p} has no triangles (not a mesh, or unreadable)")


def prepare_run_dir(cfg, scene, run_dir: Path, replan: bool, journal_fn=None):
    """Under the lock: remove what interrupted writes left, clear a stale stop request, and
    check the config change against the finished work (refuse, or supersede with --replan)."""
    from core.atomic import sweep_temp

    from .changes import ChangeRefused, assess, supersede
    from .signals import clear_stop
    from .stages import plan_identity

    removed = sweep_temp(run_dir)
    if removed:
        log.warning("removed %d temp file(s) of an interrupted write in %s", len(removed), run_dir)
    clear_stop(run_dir)
    a = assess(cfg, plan_identity(cfg, scene), run_dir)
    moved = None
    if a.refused:
        if not replan:
            raise ChangeRefused(a.message(run_dir))
        moved = supersede(run_dir, a)
    return a, removed, moved


def run(
    config_path: Path,
    fresh: bool = False,
    rerun_url: str | None = None,
    quiet: bool = False,
    overrides=(),
    out: Path | None = None,
    log_every_s: float = 30.0,
    replan: bool = False,
    accept_diverged: bool = False,
) -> dict:
    """The whole pipeline. `overrides` are `--set key.path=value` strings; `out` replaces the
    config's output folder. The resolved config is saved as RUN_DIR/config.yaml, and the block
    actors read that file, so what they train with is what the run folder says. Holds the run
    lock throughout; SIGTERM / SIGINT raise `Interrupted` after the blocks have checkpointed."""
    from core.config import load_config
    from core.lock import RunLock
    from core.scene import scene_from_config

    from .signals import stop_signals

    cfg = load_config(config_path, overrides)
    if out is not None:
        cfg.output = Path(out).resolve()
    scene = scene_from_config(cfg)
    check_gt_mesh(cfg)
    run_dir = fresh_dir(cfg.output) if fresh else Path(cfg.output)
    check_run_folder(run_dir)
    cfg.output = run_dir
    with RunLock(run_dir, "run"), stop_signals():
        return _run_locked(
            cfg, scene, config_path, run_dir, rerun_url, quiet, overrides, log_every_s, replan, accept_diverged
        )


class StageClock:
    """One place for what every stage of a run records: its wall time, the driver's peak RSS
    over it (read from the process, VmHWM), and the journal's stage_started / stage_done."""

    def __init__(self, journal: Journal):
        self.journal = journal
        self.seconds: dict = {}
        self.peak_mb: dict = {"setup": _stage_peak()}
        self._t0: dict = {}

    @contextmanager
    def stage(self, name: str):
        """Times the block inside; yields a dict whose items go into its stage_done event. A stage
        that raises is not done: no stage_done."""
        done: dict = {}
        self._t0[name] = time.time()
        self.journal.log("stage_started", stage=name)
        yield done
        self.close(name)
        self.journal.log("stage_done", stage=name, seconds=self.seconds[name], peak_rss_mb=self.peak_mb[name], **done)

    def close(self, name: str) -> None:
        """Stop the clock of a running stage now (a stage that reports its own time before it ends)."""
        if name not in self.seconds:
            self.seconds[name] = time.time() - self._t0[name]
            self.peak_mb[name] = _stage_peak()


class RunView:
    """What the operator sees while blocks train: the rerun dashboard (cells and cameras coloured
    by their block's state, the block table) and the terminal's live table, from progress files."""

    def __init__(self, dash, plan, scene, run_dir: Path, quiet: bool, log_every_s: float):
        from planner.align import apply
        from worker.views import plan_views

        from .progress import LiveTable

        self.dash, self.plan, self.run_dir = dash, plan, run_dir
        pts = apply(plan.T, scene.points)
        self.zr = (np.quantile(pts, 0.01, 0), np.quantile(pts, 0.99, 0))
        self.names = [c.name for c in scene.cameras]
        dash.scene(pts, scene.colors, plan_views(scene, plan, range(len(scene.cameras))), self.names)
        dash.blueprint(plan)
        self.centers = apply(plan.T, np.stack([c.center for c in scene.cameras]))
        self.table = LiveTable(plan, run_dir, disabled=quiet, log_every_s=log_every_s)
        self.last = 0.0
        self.states: dict = {}

    def update(self, force: bool = False) -> None:
        if not force and time.time() - self.last < 2:
            return
        self.last = time.time()
        prog = read_progress(self.run_dir, self.plan)
        states = {k: v["state"] for k, v in prog.items()}
        if states != self.states:
            self.dash.text("; ".join(f"block {k}: {v}" for k, v in sorted(states.items())))
            self.states = states
        self.show(states)
        self.dash.status(self.plan, prog)
        self.table.update(prog)

    def show(self, states: dict) -> None:
        self.dash.cells(self.plan, states, self.zr)
        self.dash.camera_states(self.plan, self.centers, self.names, states)


def _journal_start(journal: Journal, config_path, overrides, snapshot, run_dir: Path, changes, removed, moved):
    journal.log(
        "run_started",
        stage="run",
        config=str(Path(config_path).resolve()),
        overrides=list(overrides),
        snapshot=str(snapshot),
        run_dir=str(run_dir),
        pid=os.getpid(),
        changed=[k for k, *_ in changes.settings],
        continued=changes.continue_blocks,
        superseded=str(moved) if moved else None,
        temp_files_removed=len(removed),
    )


def _train_stage(cfg, snapshot, plan, run_dir: Path, journal: Journal, view: RunView) -> dict:
    """Train the blocks with the view following; a failed block fails the run, naming it."""
    with view.table:
        results = train_blocks(cfg, snapshot, plan, run_dir, journal, on_update=view.update)
        view.update(force=True)
    failed = {k: v for k, v in results.items() if isinstance(v, str)}
    view.show({b.id: ("failed" if b.id in failed else "done") for b in plan.blocks})
    if failed:
        journal.log("run_failed", stage="train", failed=failed)
        raise RunFailed(
            "; ".join(f"block {k}: {v}" for k, v in sorted(failed.items()))
            + f"\nrerun the same command to resume ({run_dir})"
        )
    return results


def _run_locked(
    cfg, scene, config_path, run_dir: Path, rerun_url, quiet, overrides, log_every_s, replan, accept_diverged=False
) -> dict:
    from core.config import save_config

    from .dashboard import Dashboard, finalize
    from .signals import Interrupted, retake_signals

    changes, removed, moved = prepare_run_dir(cfg, scene, run_dir, replan)
    snapshot = save_config(cfg, run_dir / "config.yaml")
    if rerun_url:
        os.environ["GIGA_RERUN_URL"] = rerun_url
    journal = Journal.open_new(run_dir)
    _journal_start(journal, config_path, overrides, snapshot, run_dir, changes, removed, moved)
    if changes.continue_blocks:
        blocks = ", ".join(map(str, sorted(changes.continue_blocks)))
        log.warning(
            "train.iterations is now %d: blocks %s continue from their checkpoints", cfg.train.iterations, blocks
        )
    dash = Dashboard(run_dir, "driver", rerun_url)
    clock = StageClock(journal)
    try:
        # the cluster first: a run that cannot be placed (train.device: cuda, no GPU) fails
        # before any planning or training
        connect(cfg.cluster)
        retake_signals()
        pl, _ = placement_for(cfg, cfg.partition.cells[0] * cfg.partition.cells[1], journal)
        journal.log("placement", stage="run", placement=pl.describe())
        with clock.stage("plan") as done:
            plan = stage_plan(cfg, scene, run_dir, quiet=quiet)
            done["blocks"] = len(plan.blocks)
        view = RunView(dash, plan, scene, run_dir, quiet, log_every_s)
        with clock.stage("train"):
            results = _train_stage(cfg, snapshot, plan, run_dir, journal, view)
        with clock.stage("merge"):
            stage_merge(cfg, scene, plan, run_dir, quiet=quiet, accept_diverged=accept_diverged)
        _log_outputs(dash, run_dir)

        def run_figures() -> dict:
            clock.close("eval")
            actors = {
                str(k): {f: v.get(f) for f in ("pid", "peak_rss_mb", "cache", "train_seconds")}
                for k, v in results.items()
                if isinstance(v, dict)
            }
            return {"stage_seconds": clock.seconds, "driver_peak_rss_mb": clock.peak_mb, "actors": actors}

        with clock.stage("eval") as done:
            metrics = stage_eval(cfg, scene, plan, run_dir, quiet=quiet, extra=run_figures)
            done["psnr"] = metrics.get("psnr")
        journal.log("run_done", stage="run", seconds=sum(clock.seconds.values()))
        return {"run_dir": str(run_dir), "metrics": metrics}
    except Interrupted as e:
        journal.log("interrupted", stage="run", signal=str(e), pid=os.getpid())
        raise
    finally:
        dash.close()
        journal.close()
        try:
            finalize(run_dir)
        except Exception as e:  # the per-process recordings stay in RUN_DIR/rerun
            log.warning("could not merge rerun recordings: %s", e)


def _log_outputs(dash, run_dir: Path):
    import open3d as o3d

    from merger.ply import read_ply
    from planner.plan import load_plan

    g = read_ply(run_dir / "merged" / "gaussians.ply", max_points=200_000)
    T = load_plan(run_dir).aligned_from_out()  # the outputs' frame -> the dashboard's (aligned)
    dash.gaussians(g["means"] @ T[:3, :3].T + T[:3, 3], g["colors"])
    m = o3d.io.read_triangle_mesh(str(run_dir / "merged" / "mesh_clean.ply"))
    if len(m.triangles) == 0:
        return
    m.transform(T)
    dash.mesh(np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_colors))
