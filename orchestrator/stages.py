"""Stages as functions from files to files under the run folder. A stage whose outputs exist and
were made from the same config (hash of the sections it depends on) is skipped."""
from __future__ import annotations

import logging
from pathlib import Path

from rich.progress import Progress

log = logging.getLogger(__name__)

PLAN_SECTIONS = ("scene", "partition")
TRAIN_SECTIONS = ("scene", "partition", "train")


def plan_hash(cfg) -> str:
    return cfg.stage_hash(*PLAN_SECTIONS) + f"-{cfg.seed}"


def stage_plan(cfg, scene, run_dir: Path, force: bool = False, quiet: bool = False):
    from planner.plan import load_plan, make_plan, write_plan
    run_dir = Path(run_dir)
    h = plan_hash(cfg)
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
        p, arrays, extras = make_plan(scene, cfg.partition, h, seed=cfg.seed,
                                      progress=lambda i, n: prog.update(task, completed=i))
    write_plan(run_dir, p, arrays, extras)
    return p
