"""`giga-orchestrate`: the command line. Each command is a thin shell over a stage function."""

from __future__ import annotations

import json
import os
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="GigaGS for large aerial scenes: plan blocks, train them in parallel on Ray, "
    "merge one Gaussian model and fuse a mesh. Start with `giga-orchestrate demo`. "
    "Exit codes: 0 done, 1 a failed run, 2 bad input (the message names the file, key "
    "or block), 130 / 143 interrupted (Ctrl-C / SIGTERM; the same command resumes).",
)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="tracebacks for unexpected errors")):
    VERBOSE["on"] = VERBOSE["on"] or verbose


REPO = Path(__file__).resolve().parent.parent


def _fail(msg: str, code: int = 2):
    typer.echo(msg, err=True)
    raise typer.Exit(code)


VERBOSE = {"on": bool(os.environ.get("GIGA_DEBUG"))}


def _one_line(e: BaseException) -> str:
    return str(e).strip() or type(e).__name__


def failure(e: BaseException) -> tuple[str, int]:
    """The message and exit code for an exception escaping a command: 2 bad input, 1 a failed
    run or stage, 128 + signal for an interrupt. Unexpected errors are one line too (-v or
    GIGA_DEBUG=1 for the traceback)."""
    import errno

    from core.errors import InputError, StageError
    from orchestrator.signals import Interrupted

    if isinstance(e, Interrupted):
        return f"interrupted by {e}", e.exit_code
    if isinstance(e, KeyboardInterrupt):
        return "interrupted by SIGINT", 130
    if isinstance(e, InputError):
        return _one_line(e), 2
    if isinstance(e, StageError):
        return _one_line(e), 1
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        where = f" writing {e.filename}" if e.filename else ""
        return f"no space left on the device{where} ({e.strerror}); free some space and rerun the same command", 1
    if isinstance(e, OSError):
        return f"{e.filename + ': ' if e.filename else ''}{e.strerror or _one_line(e)}", 1
    return f"internal error: {type(e).__name__}: {_one_line(e).splitlines()[0]} (rerun with -v for the traceback)", 1


def _guard(fn):
    """Every command: expected failures become one line and an exit code, never a traceback."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        try:
            return fn(*a, **kw)
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except BaseException as e:
            if VERBOSE["on"]:
                import traceback

                traceback.print_exc()
            msg, code = failure(e)
            hint = RESUME.get("line")
            if code >= 128 and hint:
                msg += f"; resume with: {hint}"
            typer.echo(msg, err=True)
            raise typer.Exit(code) from None

    return wrapper


RESUME: dict = {}


SET_HELP = (
    "override one config key, validated like the YAML: --set train.iterations=500 "
    "--set partition.cells=[4,2] (repeatable)"
)


def _load(config: Path, check_images: bool = True, overrides=(), tracks: bool = True):
    """(config, scene); `tracks=False` for the commands that never use the points' observations
    (eval, export: their memory then does not grow with the survey's observations)."""
    from core.config import ConfigError, load_config
    from core.scene import SceneError, scene_from_config

    try:
        cfg = load_config(config, overrides)
        scene = scene_from_config(cfg, check_images=check_images, tracks=tracks)
    except (ConfigError, SceneError) as e:
        _fail(str(e))
    return cfg, scene


def _decode_all(cameras, threads: int | None = None) -> list[str]:
    """Decode every image and check its size (`core.scene.check_image`), on all cores (OpenCV
    releases the GIL), with a progress bar; nothing is kept. Returns the errors."""
    from concurrent.futures import ThreadPoolExecutor

    from rich.progress import Progress

    from core.scene import SceneError, check_image

    def one(cam):
        try:
            check_image(cam)
            return None
        except SceneError as e:
            return str(e)

    n = threads or len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    errors = []
    with ThreadPoolExecutor(n) as pool, Progress(transient=True, disable=not sys.stderr.isatty()) as prog:
        task = prog.add_task(f"decoding {len(cameras)} images", total=len(cameras))
        for err in pool.map(one, cameras):
            prog.advance(task)
            if err:
                errors.append(err)
    return errors


@app.command()
def validate(
    config: Path = typer.Argument(..., help="scene YAML"),
    decode: bool = typer.Option(True, help="also decode every image and check its size"),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
):
    """Check a scene YAML and the scene it points at; every error names its key/file. Exit 2 on error."""
    cfg, scene = _load(config, overrides=set_)
    errors = []
    if decode:
        errors += _decode_all(scene.cameras)
    if cfg.scene.gt_mesh is not None and not cfg.scene.gt_mesh.is_file():
        errors.append(f"{config}: scene.gt_mesh: file not found (got '{cfg.scene.gt_mesh}')")
    cells = cfg.partition.cells[0] * cfg.partition.cells[1]
    if cells > len(scene.cameras):
        errors.append(f"{config}: partition.cells: {cells} cells but only {len(scene.cameras)} cameras")
    if errors:
        _fail("\n".join(errors))
    g = _georef(config, cfg, scene)
    masks = sum(c.mask_path is not None for c in scene.cameras)
    typer.echo(
        f"{config}: OK ({len(scene.cameras)} cameras, {len(scene.points)} points"
        + (f", masks for {masks} of them" if cfg.scene.masks is not None else "")
        + ")"
    )
    typer.echo(f"{config}: photo exposure: {scene.exposure_summary()}")
    held = scene.held_out(cfg.scene)  # its names were checked when the scene loaded
    names = [scene.cameras[i].name for i in held]
    typer.echo(
        f"{config}: held out for evaluation: {len(held)} image{'' if len(held) == 1 else 's'}"
        + (f" ({', '.join(names[:6])}{', ...' if len(names) > 6 else ''})" if names else "")
    )
    if cfg.scene.exposure == "exif" and decode:
        from core.exposure import response_from_tracks  # what the plan will hold

        r = response_from_tracks(scene, held)
        if r is not None:
            typer.echo(f"{config}: {r.describe()}")
    if g is None:
        typer.echo(f"{config}: georeference: none (scene.georef {cfg.scene.georef}): outputs in the SfM model's frame")
    else:
        for line in g.line().splitlines():
            typer.echo(f"{config}: {line}")
        if g.checkpoints:  # the surveyor's checkpoint errors: each GCP against a fit without it
            typer.echo(f"{config}: leave-one-out error of each GCP (fitted without it):")
            for c in g.checkpoints:
                typer.echo(f"  {c.name:>12}  {c.horizontal_m:8.3f} m horizontal  {c.vertical_m:8.3f} m vertical")


def _georef(config: Path, cfg, scene):
    """The georeference the plan will use (None: none); one that cannot be made is the one-line
    error of its key or file."""
    from core.errors import InputError
    from planner.georef import georeference

    try:
        return georeference(scene, cfg)
    except InputError as e:
        _fail(f"{config}: {e}")


@app.command()
def inspect(
    config: Path = typer.Argument(..., help="scene YAML"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
):
    """Summarise the scene: images, registered images, points, bounding box, camera models."""
    cfg, scene = _load(config, check_images=False)
    info = scene.summary()
    g = _georef(config, cfg, scene)
    info["georeference"] = "none" if g is None else g.line().removeprefix("georeference: ")
    if as_json:
        typer.echo(json.dumps({**info, "georef": None if g is None else g.model_dump()}))
    else:
        for k, v in info.items():
            typer.echo(f"{k:>18}: {v}")


@app.command("demo-scene")
def demo_scene(
    out_dir: Path = typer.Argument(..., help="folder to write (replaced atomically)"),
    seed: int = typer.Option(0, help="random seed; same seed, same scene"),
    cameras: int = typer.Option(
        0,
        "--cameras",
        min=0,
        help="0: the small demo (37 photos); N: a survey of N full-size "
        "distorted JPEG photos over a district, for the scale benchmark",
    ),
    size: str = typer.Option("4000x3000", help="with --cameras: stored photo size WxH"),
):
    """Write the synthetic demo district: images, COLMAP model, ground-truth mesh."""
    from rich.progress import Progress

    from core.demo_scene import DemoSpec, write_demo_scene

    if cameras:
        from core.survey_scene import SurveySpec, write_survey_scene

        try:
            w, h = (int(x) for x in size.lower().split("x"))
        except ValueError:
            _fail(f"--size {size}: expected WxH, e.g. 4000x3000")
        with Progress(transient=True) as p:
            task = p.add_task(f"rendering {cameras} survey photos", total=cameras)
            info = write_survey_scene(
                out_dir,
                SurveySpec(cameras=cameras, seed=seed, width=w, height=h),
                progress=lambda i, n: p.update(task, completed=i),
            )
        typer.echo(
            f"wrote {out_dir}: {info['n_images']} photos {w}x{h} (OPENCV lens), {info['n_points']} points, "
            f"{info['n_observations']} observations, {info['image_bytes'] / 2**30:.2f} GiB of JPEG"
        )
        return
    with Progress(transient=True) as p:
        task = p.add_task("rendering demo images", total=None)
        info = write_demo_scene(
            out_dir, DemoSpec(seed=seed), progress=lambda i, n: p.update(task, completed=i, total=n)
        )
    typer.echo(
        f"wrote {out_dir}: {info['n_images']} images, {info['n_points']} points, {info['n_buildings']} buildings"
    )


@app.command()
def plan(
    config: Path = typer.Argument(..., help="scene YAML"),
    out: Optional[Path] = typer.Option(None, "--out", help="run folder (default: the config's output)"),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    replan: bool = typer.Option(
        False,
        "--replan",
        help="accept a plan that differs from the one the folder's blocks were trained on; the old "
        "plan and blocks move to RUN_DIR/superseded/",
    ),
):
    """Plan the partition: align, build LOD anchors, split cells, assign cameras, write RUN_DIR/plan.

    In a run folder whose blocks were trained on another plan, the change is refused with what it
    would redo, as `run` does (--replan accepts it; nothing is deleted)."""
    from core.lock import RunLock
    from orchestrator.changes import ChangeRefused, assess, supersede
    from orchestrator.run import check_run_folder
    from orchestrator.stages import plan_identity, stage_plan

    cfg, scene = _load(config, overrides=set_)
    run_dir = out or cfg.output
    check_run_folder(run_dir)
    with RunLock(run_dir, "plan"):
        a = assess(cfg, plan_identity(cfg, scene), run_dir)
        if a.plan_stale:
            if not replan:
                raise ChangeRefused(a.message(run_dir))
            moved = supersede(run_dir, a)
            if moved:
                typer.echo(f"the old plan and what was made from it moved to {moved}", err=True)
        p = stage_plan(cfg, scene, run_dir)  # an unchanged plan is kept
    if p.georef is not None:
        for line in p.georef.line().splitlines():
            typer.echo(line, err=line.startswith("warning"))
    for b in p.blocks:
        typer.echo(
            f"block {b.id}: {len(b.core_cameras)} core cameras, {len(b.cameras)} cameras, "
            f"{b.core_anchors} core / {b.train_anchors} train anchors"
        )
    typer.echo(f"wrote {run_dir / 'plan' / 'plan.json'} and {run_dir / 'plan' / 'partition.png'}")


def run_config(run_dir: Path) -> Path:
    """The config a run ran with: its RUN_DIR/config.yaml, else the one its journal names."""
    from orchestrator.journal import read_events

    if (run_dir / "config.yaml").is_file():
        return run_dir / "config.yaml"
    started = [e for e in read_events(run_dir) if e.get("event") == "run_started"]
    if not started:
        _fail(f"{run_dir}: no config.yaml and no journal says which config made this run; pass --config")
    return Path(started[-1]["config"])


def _setup_logging(verbose: bool):
    import logging

    VERBOSE["on"] = VERBOSE["on"] or verbose
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


def _run_georef(run_dir: Path):
    """The run's georeference, or None (none, or no plan to read it from)."""
    from planner.plan import load_plan

    try:
        return load_plan(run_dir).georef
    except Exception:  # the summary never fails a finished run
        return None


def _scores(m: dict, rd: Path) -> None:
    """The held-out views' and the mesh's scores from metrics.json, a line each."""
    if m.get("psnr") is not None:
        matched = lambda k: f", {m[k]:.2f} dB at the photo's exposure" if m.get(k) is not None else ""  # noqa: E731
        typer.echo(
            f"test views      PSNR {m['psnr']:.2f} dB{matched('psnr_matched')}, SSIM {m['ssim']:.3f} "
            f"({len(m['views'])} views, renders in {rd / 'eval' / 'renders'})"
        )
        if m.get("ply_psnr") is not None:
            typer.echo(
                f"exported PLY    PSNR {m['ply_psnr']:.2f} dB{matched('ply_psnr_matched')}, SSIM {m['ply_ssim']:.3f} "
                "(the same views through a plain 3DGS render of gaussians.ply, as a splat viewer shows it)"
            )
        if m.get("psnr_matched") is not None:
            typer.echo(
                "                (at the photo's exposure: the right half of each view scored after the gain "
                "that best matches the left half; a held-out photo's exposure is its own)"
            )
    if "mesh" in m:
        mm = m["mesh"]
        ch = f"{mm['chamfer']:.3f}" if mm.get("chamfer") is not None else "n/a"
        typer.echo(
            f"mesh vs GT      F-score {mm['fscore@tau']:.3f} at tau={mm['tau']:.3f} "
            f"(P {mm['precision@tau']:.3f}, R {mm['recall@tau']:.3f}), Chamfer {ch}"
        )
        f3 = lambda x: "n/a" if x is None else f"{x:.3f}"
        typer.echo(
            f"  walls         F {f3(mm.get('fscore@tau_walls'))} (P {f3(mm.get('precision@tau_walls'))}, "
            f"R {f3(mm.get('recall@tau_walls'))});  roofs + ground F {f3(mm.get('fscore@tau_flat'))} "
            f"(P {f3(mm.get('precision@tau_flat'))}, R {f3(mm.get('recall@tau_flat'))})"
        )
        if mm.get("gsd") is not None:
            ks = ("0.25", "0.5", "1")
            typer.echo(
                f"  in GSDs       F {' / '.join(f3(mm.get(f'fscore@{k}gsd')) for k in ks)} at {' / '.join(ks)} GSD "
                f"(GSD {mm['gsd'] / mm.get('metre', 1.0):.3g} m; median accuracy {f3(mm.get('accuracy_median'))}, "
                f"completeness {f3(mm.get('completeness_median'))}; walls F at 1 GSD {f3(mm.get('fscore@1gsd_walls'))})"
            )


def _summary(out: dict):
    m = out["metrics"]
    rd = Path(out["run_dir"])
    typer.echo(f"\nrun folder      {rd}")
    typer.echo(f"merged model    {rd / 'merged' / 'model.pt'}")
    typer.echo(f"Gaussians (PLY) {rd / 'merged' / 'gaussians.ply'}  ({m.get('gaussians')} Gaussians)")
    typer.echo(f"mesh            {rd / 'merged' / 'mesh_clean.ply'}")
    g = _run_georef(rd)
    if g is not None:
        typer.echo(
            f"frame           east-north-up metres at {g.origin.lat:.6f}, {g.origin.lon:.6f} ({g.source}, "
            f"{g.rms_m:.2f} m RMS; {rd / 'merged' / 'georef.json'})"
        )
        typer.echo(f"orthophoto, DSM giga-orchestrate export {rd} --format ortho  (GeoTIFFs; --crs for a CRS)")
    else:
        typer.echo("frame           the SfM model's (no georeference: scene.georef, scene.gcps)")
    typer.echo(f"dashboard       {rd / 'run.rrd'}  (giga-orchestrate view {rd})")
    _scores(m, rd)
    typer.echo(f"metrics         {rd / 'metrics.json'}")


@app.command()
def run(
    config: Path = typer.Argument(..., help="scene YAML"),
    out: Optional[Path] = typer.Option(None, "--out", help="run folder (default: the config's `output`)"),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    log_every_s: float = typer.Option(
        30.0,
        "--log-every-s",
        min=1,
        help="without a terminal (a Ray job, CI, nohup): one progress line per block every this many seconds",
    ),
    fresh: bool = typer.Option(False, "--fresh", help="start over in a new run folder (the old one is kept)"),
    replan: bool = typer.Option(
        False,
        "--replan",
        help="accept a config change that redoes finished work in "
        "this folder (the plan, blocks trained with other settings); the old outputs "
        "move to RUN_DIR/superseded/",
    ),
    rerun_serve: bool = typer.Option(False, "--rerun-serve", help="also serve a live rerun web viewer on 127.0.0.1"),
    accept_diverged: bool = typer.Option(
        False,
        "--accept-diverged",
        help="merge blocks whose final training PSNR is far below the others' or under merge.min_block_psnr "
        "(by default the run stops before the merge, naming them)",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no live table or progress bars"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
):
    """Run everything: plan, train all blocks in parallel on Ray, merge, mesh, evaluate. Rerunning resumes.

    The resolved config (after --set) is saved as RUN_DIR/config.yaml; blocks train with it.
    Settings that change no result (device, threads, logging, gt_mesh, paths to the same data) keep
    finished work; raising train.iterations continues every block from its checkpoint; a change that
    would redo trained blocks is refused with the list of what it would redo (--replan / --fresh).
    Ctrl-C or SIGTERM checkpoints the running blocks and exits 130 / 143; rerun to resume."""
    from core.config import load_config
    from orchestrator.run import run as run_all

    _setup_logging(verbose)
    cfg = load_config(config, set_)  # the scene is loaded once, by the run itself
    RESUME["line"] = " ".join(
        ["giga-orchestrate", "run", shlex.quote(str(config))]
        + [f"--set {shlex.quote(x)}" for x in set_]
        + ["--out", shlex.quote(str(out or cfg.output))]
    )
    server = None
    url = None
    if rerun_serve:
        from orchestrator.viewer import serve

        server, url = serve(None)
    try:
        res = run_all(
            config,
            fresh=fresh,
            rerun_url=url,
            quiet=quiet,
            overrides=set_,
            out=out,
            log_every_s=log_every_s,
            replan=replan,
            accept_diverged=accept_diverged,
        )
    except BaseException:
        if server is not None:  # the viewer never outlives a failed run
            from orchestrator.viewer import stop

            stop(server)
        raise
    if server is not None:
        typer.echo("rerun viewer still serving; press Ctrl-C to stop", err=True)
    _summary(res)
    if server is not None:
        from orchestrator.viewer import wait_then_stop

        wait_then_stop(server)


@app.command()
def demo(
    fresh: bool = typer.Option(False, "--fresh", help="start the demo run over in a new folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
):
    """Create the built-in demo scene on first use, then run the whole pipeline on configs/demo.yaml.
    The demo's run folder holds only the demo: after an upgrade that changes its settings, its
    old outputs move to runs/demo/superseded/ and it runs again (no --replan needed)."""
    cfgp = REPO / "configs" / "demo.yaml"
    scene_dir = REPO / ".demo" / "scene"
    if not (scene_dir / "demo.json").exists():
        demo_scene(scene_dir, seed=0, cameras=0, size="4000x3000")  # called as a function: every option given
    run(
        cfgp,
        out=None,
        set_=[],
        log_every_s=30.0,
        fresh=fresh,
        replan=True,
        rerun_serve=False,
        quiet=quiet,
        verbose=False,
        accept_diverged=False,
    )


@app.command("train-block")
def train_block_cmd(
    run_dir: Path = typer.Argument(..., help="run folder with a plan"),
    block_id: int = typer.Argument(..., help="block id from the plan"),
    config: Optional[Path] = typer.Option(None, help="scene YAML (default: the one the run used)"),
):
    """Train (or resume) one block by hand, with a progress bar (config: RUN_DIR/config.yaml)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from core.atomic import sweep_temp
    from core.config import load_config
    from core.lock import RunLock
    from core.scene import scene_from_config
    from orchestrator.signals import signal_flag
    from planner.plan import load_plan
    from worker.device import describe, resolve_device
    from worker.train import train_block

    if config is None:
        config = run_config(run_dir)
    cfg = load_config(config)
    cfg.output = run_dir
    scene = scene_from_config(cfg)
    if not (run_dir / "plan" / "plan.json").is_file():
        _fail(f"{run_dir / 'plan' / 'plan.json'}: no plan; run `giga-orchestrate plan {config} --out {run_dir}`")
    n_blocks = len(load_plan(run_dir).blocks)
    if not 0 <= block_id < n_blocks:
        _fail(
            f"block {block_id}: no such block in {run_dir / 'plan' / 'plan.json'} (it has blocks 0 to {n_blocks - 1})"
        )
    device = resolve_device(cfg.train.device)
    RESUME["line"] = f"giga-orchestrate train-block {shlex.quote(str(run_dir))} {block_id}"
    typer.echo(f"block {block_id}: training on {describe(device)}", err=True)
    with Progress(
        TextColumn("block {task.fields[b]}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
    ) as prog:
        task = prog.add_task("train", total=cfg.train.iterations, b=block_id, info="")

        def cb(ev):
            if ev["event"] == "progress":
                prog.update(
                    task,
                    completed=ev["iteration"],
                    info=f"loss {ev['loss']:.4f} PSNR {ev['psnr']:.2f} {ev['gaussians']} G {ev['it_per_s']:.1f} it/s",
                )

        # a signal sets a flag; the block checkpoints at the next iteration, then this exits 130 / 143
        with RunLock(run_dir, f"train-block {block_id}"), signal_flag() as stop:
            sweep_temp(run_dir / "blocks" / str(block_id), folders=("",))
            r = train_block(
                run_dir / "plan",
                block_id,
                scene,
                cfg,
                run_dir / "blocks" / str(block_id),
                progress=cb,
                device=device,
                should_stop=lambda: stop["sig"] is not None,
            )
    if r.get("interrupted"):
        from orchestrator.signals import Interrupted

        typer.echo(f"block {block_id}: checkpointed at iteration {r.get('stopped_at')}", err=True)
        raise Interrupted(stop["sig"])
    typer.echo(json.dumps(r, indent=2))


@app.command()
def status(
    run_dir: Path = typer.Argument(..., help="run folder"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
):
    """Blocks and stages of a run, from all its journal files (truncated ones too)."""
    from orchestrator.status import render_table, summarize

    if not run_dir.is_dir():
        _fail(f"{run_dir}: no such run folder")
    s = summarize(run_dir)
    if as_json:
        typer.echo(json.dumps(s, indent=2))
    else:
        render_table(s)


@app.command("eval")
def eval_cmd(
    run_dir: Path = typer.Argument(..., help="run folder with a merged model"),
    config: Optional[Path] = typer.Option(None, help="scene YAML (default: the one the run used)"),
    as_json: bool = typer.Option(False, "--json", help="print metrics.json"),
):
    """Render the test views of the merged model and score them (and the mesh, given scene.gt_mesh)."""
    from orchestrator.stages import stage_eval
    from planner.plan import load_plan

    if config is None:
        config = run_config(run_dir)
    cfg, scene = _load(config, tracks=False)
    if not (run_dir / "merged" / "model.pt").is_file():
        _fail(f"{run_dir / 'merged' / 'model.pt'}: no merged model; run `giga-orchestrate run` first")
    from core.lock import RunLock

    with RunLock(run_dir, "eval"):
        m = stage_eval(cfg, scene, load_plan(run_dir), run_dir)
    if as_json:
        typer.echo(json.dumps(m))
    else:
        _scores(m, run_dir)
        typer.echo(f"metrics         {run_dir / 'metrics.json'}")


@app.command()
def export(
    run_dir: Path = typer.Argument(..., help="run folder with a merged model"),
    fmt: str = typer.Option(
        "ply",
        "--format",
        help="ply: the Gaussians as a 3DGS PLY (with --crs also the meshes); ortho: the orthophoto "
        "ortho.tif and the elevation model dsm.tif (Cloud-Optimised GeoTIFFs) rendered straight down; "
        "3dtiles: a 3D Tiles 1.1 tileset of the Gaussians with level of detail (and of the mesh) for CesiumJS "
        "and other 3D Tiles viewers (see `view --tiles`)",
    ),
    sh_degree: int = typer.Option(
        3, "--sh-degree", min=0, max=3, help="SH degree of the view-dependent colour (0 = one colour per splat)"
    ),
    lod: str = typer.Option(
        "auto",
        "--lod",
        help="auto: per place the levels of detail the training "
        "cameras render there; finest: every level (bigger, as seen up close)",
    ),
    crop: Optional[tuple[float, float, float, float]] = typer.Option(
        None,
        "--crop",
        help="XMIN YMIN XMAX YMAX on the plan's ground plane (the frame of "
        "plan/partition.png and the cell bounds in plan.json); default: everything",
    ),
    crs: Optional[str] = typer.Option(
        None,
        "--crs",
        help="a projected CRS (EPSG:32615, a proj string) for a georeferenced run: --format ply writes the "
        "PLY and the meshes there, minus the offset it prints (and writes to crs.json); --format ortho "
        "renders there (default: the UTM zone of the georeference's origin)",
    ),
    gsd: Optional[float] = typer.Option(
        None, "--gsd", help="--format ortho: pixel size in metres (default: the photos' nadir GSD)"
    ),
    tile_size: int = typer.Option(
        100_000, "--tile-size", min=1000, help="--format 3dtiles: Gaussians per tile before a level splits in four"
    ),
    out: Optional[Path] = typer.Option(
        None,
        "--out",
        help="PLY to write (default RUN_DIR/export/gaussians.ply); with --format ortho a folder (default "
        "RUN_DIR/export), with --format 3dtiles the tileset's folder (default RUN_DIR/export/3dtiles)",
    ),
    config: Optional[Path] = typer.Option(None, help="scene YAML (default: the one the run used)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Write the merged model for other tools.

    --format ply (default): a standard 3D Gaussian Splatting PLY for splat viewers (SuperSplat,
    gsplat, the 3DGS viewer), in the outputs' frame: east-north-up metres at the georeference's
    origin when the run has one (plan/georef.json), else the COLMAP model's. Colour is fitted as
    spherical harmonics over the directions the training cameras see each splat from; `run`
    writes merged/gaussians.ply the same way (merge.sh_degree, merge.lod).

    --format ortho: merged/gaussians.ply rendered straight down, tile by tile, into ortho.tif
    (RGB + alpha) and dsm.tif (heights in metres, nodata where nothing covers), georeferenced in
    --crs, and a preview picture of both.

    --format 3dtiles: tileset.json and one glb per tile (KHR_gaussian_splatting, SPZ-compressed):
    one subtree per plan cell, coarse anchor levels in the parent tiles, finer levels in their
    children, on the globe at the georeference's origin; mesh/tileset.json holds the TSDF mesh.
    `giga-orchestrate view RUN --tiles` opens it in CesiumJS; docs/tiles.md for other viewers."""
    from merger.merge import MergeError
    from planner.plan import load_plan

    if fmt not in ("ply", "ortho", "3dtiles"):
        _fail(f"--format: expected ply, ortho or 3dtiles, got {fmt!r}")
    if lod not in ("auto", "finest"):
        _fail(f"--lod: expected auto or finest, got {lod!r}")
    if crop is not None and not (crop[0] < crop[2] and crop[1] < crop[3]):
        _fail(f"--crop: expected XMIN YMIN XMAX YMAX with XMIN < XMAX and YMIN < YMAX, got {' '.join(map(str, crop))}")
    if gsd is not None and (gsd <= 0 or gsd != gsd or gsd == float("inf")):
        _fail(f"--gsd: expected a positive pixel size in metres, got {gsd}")
    if config is None:
        config = run_config(run_dir)
    cfg, scene = _load(config, check_images=False, tracks=False)
    plan = load_plan(run_dir)
    try:
        if fmt == "ortho":
            _export_ortho(run_dir, cfg, scene, plan, gsd, crs, out, quiet)
        elif fmt == "3dtiles":
            _export_tiles(run_dir, cfg, scene, plan, sh_degree, tile_size, out, quiet)
        else:
            _export_ply(run_dir, cfg, scene, plan, sh_degree, lod, crop, crs, out)
    except MergeError as e:
        _fail(str(e))


def _export_ply(run_dir, cfg, scene, plan, sh_degree, lod, crop, crs, out) -> None:
    from merger.export import write_splats
    from merger.merge import MergedModelError, load_merged
    from orchestrator.stages import driver_device

    if crs is not None:
        from merger.crs import target_crs

        crs = target_crs(plan, crs)
    model = run_dir / "merged" / "model.pt"
    if not model.is_file():
        _fail(f"{model}: no merged model; run `giga-orchestrate run` first")
    try:
        merged = load_merged(model, cfg).to(driver_device(cfg))
    except MergedModelError as e:
        _fail(str(e))
    out = out or run_dir / "export" / "gaussians.ply"
    out.parent.mkdir(parents=True, exist_ok=True)
    if crs is None:
        n = write_splats(out, merged, scene, cfg, plan, sh_degree, lod, crop, durable=True)
    else:
        n = _write_in_crs(run_dir, out, merged, scene, cfg, plan, sh_degree, lod, crop, crs)
    if n == 0:
        typer.echo(f"warning: no splats in {out} (is --crop outside the scene? see plan/partition.png)", err=True)
    typer.echo(f"wrote {n} splats (SH degree {sh_degree}, LoD {lod}) to {out}")


def _write_in_crs(run_dir, out, merged, scene, cfg, plan, sh_degree, lod, crop, crs) -> int:
    """The PLY and the merged meshes in `crs`, minus an offset written beside them (crs.json)."""
    import open3d as o3d

    from core.atomic import write_json
    from merger.crs import mesh_to_crs, offset_of, splats_to_crs
    from merger.export import export_merged, training_cameras
    from merger.mesh import write_mesh
    from merger.ply import to_world, write_ply

    cams = training_cameras(scene, plan, cfg, merged.device)
    M = plan.out_from_aligned()
    g = splats_to_crs(to_world(export_merged(merged, cams, M, sh_degree, lod, crop), M), plan, crs)
    offset = offset_of(g["means"])
    g["means"] = g["means"] - offset
    n = write_ply(out, {**g, "background": merged.background}, durable=True)
    meshes = []
    for name in ("mesh.ply", "mesh_clean.ply"):
        src = run_dir / "merged" / name
        if src.is_file():
            write_mesh(out.parent / name, mesh_to_crs(o3d.io.read_triangle_mesh(str(src)), plan, crs, offset))
            meshes.append(name)
    write_json(
        out.parent / "crs.json",
        {"crs": crs, "offset": offset.tolist(), "files": [out.name, *meshes], "georef": plan.georef.model_dump()},
    )
    typer.echo(
        f"in {crs}, minus the offset ({offset[0]:.0f}, {offset[1]:.0f}, {offset[2]:.0f}) m: "
        f"{out.name}{''.join(', ' + m for m in meshes)} ({out.parent / 'crs.json'})"
    )
    return n


def _export_ortho(run_dir, cfg, scene, plan, gsd, crs, out, quiet) -> None:
    from rich.progress import Progress

    from merger.ortho import nadir_gsd, write_ortho
    from orchestrator.stages import driver_device
    from planner.align import apply

    ply = run_dir / "merged" / "gaussians.ply"
    if not ply.is_file():
        _fail(f"{ply}: no merged model; run `giga-orchestrate run` first")
    if crs is not None:
        from merger.crs import target_crs

        crs = target_crs(plan, crs)  # a bad one fails here, before the model is read
    if plan.georef is None:
        typer.echo(
            "warning: the run has no georeference (scene.georef): the orthophoto is in the plan's aligned frame, "
            "in SfM units, without a CRS",
            err=True,
        )
    if gsd is None:
        gsd = nadir_gsd(scene, plan)
        typer.echo(f"pixel size: the photos' nadir GSD, {gsd:.4g} {'m' if plan.georef else 'SfM units'}")
    out = out or run_dir / "export"
    with Progress(transient=True, disable=quiet) as prog:
        task = prog.add_task("orthophoto: tiles", total=None)
        info = write_ortho(
            ply,
            plan,
            apply(plan.world, scene.points),
            out,
            gsd,
            crs,
            device=driver_device(cfg),
            progress=lambda i, n: prog.update(task, completed=i, total=n),
        )
    w, h = info["size"]
    hr = info["height_range"]
    typer.echo(
        f"wrote {info['ortho']} ({w} x {h} px at {gsd:.4g} {info['units']}, {info['crs'] or 'no CRS'}; "
        f"{100 * info['covered']:.0f} % covered)"
    )
    typer.echo(
        f"wrote {info['dsm']} (heights {hr[0]:.2f} to {hr[1]:.2f} {info['units']})" if hr else f"wrote {info['dsm']}"
    )
    chk = info["dsm_vs_points"]
    if chk["n"]:
        typer.echo(
            f"DSM against the {chk['n']} SfM points it covers: median |dz| {chk['median_abs']:.3f} {info['units']} "
            f"(median dz {chk['median']:+.3f})"
        )
    typer.echo(f"preview: {info['preview']}")


def _export_tiles(run_dir, cfg, scene, plan, sh_degree, tile_size, out, quiet) -> None:
    from rich.progress import Progress

    from merger.tiles import export_run
    from orchestrator.stages import driver_device

    if not (run_dir / "merged" / "model.pt").is_file() and not (run_dir / "merged" / "gaussians.ply").is_file():
        _fail(f"{run_dir / 'merged' / 'model.pt'}: no merged model; run `giga-orchestrate run` first")
    if plan.georef is None:
        typer.echo(
            "warning: the run has no georeference (scene.georef): the tileset stands at latitude 0, longitude 0, "
            "in SfM units",
            err=True,
        )
    out = out or run_dir / "export" / "3dtiles"
    with Progress(transient=True, disable=quiet) as prog:
        task = prog.add_task("3D Tiles: tiles written", total=None)
        info = export_run(
            run_dir,
            cfg,
            scene,
            plan,
            out,
            sh_degree,
            tile_size,
            lambda n: prog.update(task, completed=n),
            device=driver_device(cfg),
        )
    lat, lon, h = info["origin"]
    typer.echo(
        f"wrote {out / 'tileset.json'}: {info['splats']:,} Gaussians in {info['tiles']} tiles over "
        f"{info['levels']} levels (SH degree {sh_degree}), at lat {lat:.6f}, lon {lon:.6f}, height {h:.1f} m"
    )
    if info.get("mesh"):
        typer.echo(f"wrote {out / 'mesh' / 'tileset.json'}: the mesh, {info['mesh']:,} triangles")
    typer.echo(f"open it: giga-orchestrate view {run_dir} --tiles")


@app.command()
def view(
    run_dir: Path = typer.Argument(..., help="run folder"),
    web: bool = typer.Option(True, help="web viewer on 127.0.0.1 (else the native viewer)"),
    tiles: bool = typer.Option(
        False, "--tiles", help="the 3D Tiles (`export --format 3dtiles`) in CesiumJS instead of the recording"
    ),
    tiles_dir: Optional[Path] = typer.Option(
        None, "--tiles-dir", help="with --tiles: the tileset's folder (default RUN_DIR/export/3dtiles)"
    ),
    port: int = typer.Option(8088, "--port", help="with --tiles: the port on 127.0.0.1 (taken: a free one)"),
):
    """Open the run's rerun recording (RUN_DIR/run.rrd), served on 127.0.0.1 only; with --tiles its
    3D Tiles in CesiumJS (offline: no Cesium ion, no imagery), with a link to fly to each block."""
    if tiles:
        import time

        from orchestrator.tiles_view import read_meta, serve
        from orchestrator.viewer import free_port

        d = tiles_dir or run_dir / "export" / "3dtiles"
        srv, url = serve(d, read_meta(d), free_port(port))
        typer.echo(f"3D Tiles of {d} in CesiumJS: {url}  (Ctrl-C stops)")
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            srv.shutdown()
        return
    from orchestrator.viewer import view_recording

    rrd = run_dir / "run.rrd"
    if not rrd.is_file():
        _fail(f"{rrd}: no recording yet (it is written when a run stops)")
    view_recording(rrd, web)


@app.command()
def submit(
    config: Path = typer.Argument(..., help="scene YAML (its paths must be visible to every node)"),
    address: str = typer.Option(..., "--address", help="Ray dashboard address, e.g. http://HEAD:8265"),
    wait: bool = typer.Option(True, "--wait/--no-wait", help="follow the job's logs until it ends"),
    python: Optional[str] = typer.Option(None, help="interpreter on the cluster (default: this one)"),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    log_every_s: float = typer.Option(30.0, "--log-every-s", min=1, help="progress line interval in the job log"),
):
    """Submit `run` as a Ray job to an existing cluster; prints the job id, then follows its log."""
    from orchestrator.submit import submit_job

    _load(config, check_images=False, overrides=set_)
    code = submit_job(config, address, wait=wait, python=python, log_every_s=log_every_s, overrides=set_)
    raise typer.Exit(code)


for _c in app.registered_commands:  # one-line failures and exit codes for every command
    _c.callback = _guard(_c.callback)


def main():  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
