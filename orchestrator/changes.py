"""What a config change does to a run folder's finished work.

Before `run` touches an existing run folder it compares the new config with the outputs there
(their identities: plan hash, each block's train hash and iteration) and with the config they
were made with (RUN_DIR/config.yaml). Changes that only affect how a run runs pass; raising
`train.iterations` continues every block; a merge setting redoes the merge. A change that
would throw trained blocks away is refused with the list of settings and outputs, unless the
user says `--replan` (redo them here; the old outputs are moved to RUN_DIR/superseded/) or
`--fresh` (a new folder)."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from core.config import Config, stage_of, train_hash
from core.errors import InputError

PATH_KEYS = ("scene.colmap", "scene.images", "scene.gt_mesh", "output")


class ChangeRefused(InputError):
    pass


@dataclass
class Assessment:
    settings: list[tuple[str, object, object, Optional[str]]]  # (key, old, new, stage it affects)
    plan_stale: bool = False
    inputs_changed: bool = False
    redo_blocks: dict[int, str] = field(default_factory=dict)  # block -> why it would retrain from zero
    continue_blocks: dict[int, int] = field(default_factory=dict)  # block -> iteration it continues from

    @property
    def refused(self) -> bool:
        return self.plan_stale or bool(self.redo_blocks)

    def message(self, run_dir: Path) -> str:
        lines = [
            f"{run_dir}: the config differs from the one its finished work was made with; running it "
            "would redo that work:"
        ]
        for k, a, b, st in self.settings:
            if st in ("plan", "train") or (st == "iterations" and b < a):
                lines.append(f"  {k}: {json.dumps(a)} -> {json.dumps(b)}  ({_effect(st)})")
        if self.inputs_changed:
            lines.append("  scene inputs: the COLMAP model or the image list changed  (replans)")
        if self.plan_stale:
            lines.append("  redo: the plan, then every block from zero, the merge")
        elif self.redo_blocks:
            lines.append(
                "  redo from zero: " + "; ".join(f"block {b} ({why})" for b, why in sorted(self.redo_blocks.items()))
            )
        lines.append(
            "rerun with --replan to redo them in this folder (the old outputs move to "
            f"{Path(run_dir) / 'superseded'}), or --fresh for a new folder"
        )
        return "\n".join(lines)


def _effect(stage: Optional[str]) -> str:
    return {
        "plan": "replans: the plan and every block",
        "train": "retrains every block from zero",
        "iterations": "fewer iterations than trained",
    }.get(stage, "")


def diff_settings(old: Config, new: Config) -> list[tuple[str, object, object, Optional[str]]]:
    a, b = old.flat(), new.flat()
    out = []
    for k in sorted(set(a) | set(b)):
        if k in PATH_KEYS or a.get(k) == b.get(k):
            continue
        out.append((k, a.get(k), b.get(k), stage_of(k)))
    return out


def _block_state(folder: Path) -> Optional[dict]:
    """plan_hash, config_hash and iteration of what a block folder holds (result, else checkpoint)."""
    for name in ("result.json", "ckpt.json"):
        try:
            d = json.loads((folder / name).read_text())
            it = d.get("iterations", d.get("iteration"))
            return {
                "plan_hash": d.get("plan_hash"),
                "config_hash": d.get("config_hash"),
                "iteration": it,
                "finished": name == "result.json",
            }
        except (OSError, ValueError):
            continue
    return None


def assess(cfg: Config, new_plan_hash: str, run_dir: Path) -> Assessment:
    run_dir = Path(run_dir)
    old_cfg = None
    if (run_dir / "config.yaml").is_file():
        from core.config import ConfigError, load_config

        try:
            old_cfg = load_config(run_dir / "config.yaml")
        except ConfigError:
            old_cfg = None  # from another version: the outputs' hashes still decide
    settings = diff_settings(old_cfg, cfg) if old_cfg is not None else []
    a = Assessment(settings)
    try:
        old_plan = json.loads((run_dir / "plan" / "plan.json").read_text())["config_hash"]
    except (OSError, ValueError, KeyError):
        old_plan = None
    a.plan_stale = old_plan is not None and old_plan != new_plan_hash
    a.inputs_changed = a.plan_stale and not any(st == "plan" for *_, st in settings)
    th = train_hash(cfg)
    blocks = run_dir / "blocks"
    for folder in sorted(blocks.iterdir() if blocks.is_dir() else [], key=lambda p: p.name):
        if not folder.name.isdigit():
            continue
        st = _block_state(folder)
        if st is None:
            continue
        b = int(folder.name)
        done = "trained" if st["finished"] else f"at iteration {st['iteration']}"
        if a.plan_stale or (old_plan is not None and st["plan_hash"] != old_plan):
            a.redo_blocks[b] = f"{done}, for another plan"
        elif st["config_hash"] != th:
            a.redo_blocks[b] = f"{done}, with other train settings"
        elif st["iteration"] is not None and st["iteration"] > cfg.train.iterations:
            a.redo_blocks[b] = f"trained to {st['iteration']} > train.iterations {cfg.train.iterations}"
        elif st["iteration"] is not None and st["iteration"] < cfg.train.iterations:
            a.continue_blocks[b] = int(st["iteration"])
    return a


def supersede(run_dir: Path, a: Assessment) -> Optional[Path]:
    """--replan: move what the change invalidates to RUN_DIR/superseded/<time>/ (kept, not lost)."""
    run_dir = Path(run_dir)
    moved = []
    dest = run_dir / "superseded" / time.strftime("%Y%m%d-%H%M%S")
    names = (["plan"] if a.plan_stale else []) + [f"blocks/{b}" for b in sorted(a.redo_blocks)]
    if a.refused:
        names += ["merged", "eval", "metrics.json"]
    for n in names:
        src = run_dir / n
        if src.exists():
            (dest / n).parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dest / n)
            moved.append(n)
    return dest if moved else None
