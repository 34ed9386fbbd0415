"""`giga-orchestrate`: the command line. Each command is a thin shell over a stage function."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="GigaGS for large aerial scenes: plan blocks, train them in parallel on Ray, "
                       "merge one Gaussian model and fuse a mesh. Start with `giga-orchestrate demo`.")

REPO = Path(__file__).resolve().parent.parent


def _fail(msg: str, code: int = 2):
    typer.echo(msg, err=True)
    raise typer.Exit(code)


def _load(config: Path, check_images: bool = True):
    from core.config import ConfigError, load_config
    from core.scene import SceneError, scene_from_config
    try:
        cfg = load_config(config)
        scene = scene_from_config(cfg, check_images=check_images)
    except (ConfigError, SceneError) as e:
        _fail(str(e))
    return cfg, scene


@app.command()
def validate(config: Path = typer.Argument(..., help="scene YAML"),
             decode: bool = typer.Option(True, help="also decode every image and check its size")):
    """Check a scene YAML and the scene it points at; every error names its key/file. Exit 2 on error."""
    from core.scene import SceneError, load_image
    cfg, scene = _load(config)
    errors = []
    if decode:
        for cam in scene.cameras:
            try:
                load_image(cam)
            except SceneError as e:
                errors.append(str(e))
    if cfg.scene.gt_mesh is not None and not cfg.scene.gt_mesh.is_file():
        errors.append(f"{config}: scene.gt_mesh: file not found (got '{cfg.scene.gt_mesh}')")
    cells = cfg.partition.cells[0] * cfg.partition.cells[1]
    if cells > len(scene.cameras):
        errors.append(f"{config}: partition.cells: {cells} cells but only {len(scene.cameras)} cameras")
    if errors:
        _fail("\n".join(errors))
    typer.echo(f"{config}: OK ({len(scene.cameras)} cameras, {len(scene.points)} points)")


@app.command()
def inspect(config: Path = typer.Argument(..., help="scene YAML"),
            as_json: bool = typer.Option(False, "--json", help="print one JSON object")):
    """Summarise the scene: images, registered images, points, bounding box, camera models."""
    cfg, scene = _load(config, check_images=False)
    info = scene.summary()
    if as_json:
        typer.echo(json.dumps(info))
    else:
        for k, v in info.items():
            typer.echo(f"{k:>18}: {v}")


@app.command("demo-scene")
def demo_scene(out_dir: Path = typer.Argument(..., help="folder to write (replaced atomically)"),
               seed: int = typer.Option(0, help="random seed; same seed, same scene")):
    """Write the synthetic demo district: images, COLMAP model, ground-truth mesh."""
    from rich.progress import Progress
    from core.demo_scene import DemoSpec, write_demo_scene
    with Progress(transient=True) as p:
        task = p.add_task("rendering demo images", total=None)
        info = write_demo_scene(out_dir, DemoSpec(seed=seed),
                                progress=lambda i, n: p.update(task, completed=i, total=n))
    typer.echo(f"wrote {out_dir}: {info['n_images']} images, {info['n_points']} points, "
               f"{info['n_buildings']} buildings")


@app.command()
def plan(config: Path = typer.Argument(..., help="scene YAML"),
         out: Optional[Path] = typer.Option(None, "--out", help="run folder (default: the config's output)")):
    """Plan the partition: align, build LOD anchors, split cells, assign cameras, write RUN_DIR/plan."""
    from orchestrator.stages import stage_plan
    cfg, scene = _load(config)
    run_dir = out or cfg.output
    p = stage_plan(cfg, scene, run_dir, force=True)
    for b in p.blocks:
        typer.echo(f"block {b.id}: {len(b.core_cameras)} core cameras, {len(b.cameras)} cameras, "
                   f"{b.core_anchors} core / {b.train_anchors} train anchors")
    typer.echo(f"wrote {run_dir / 'plan' / 'plan.json'} and {run_dir / 'plan' / 'partition.png'}")


def main():  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
