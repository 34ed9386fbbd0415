"""The one block checkpoint format: a dict of CPU tensors and plain values, written atomically
and durably (fsync before the rename) and loadable with `torch.load(weights_only=True)` on any
device (a checkpoint written on CUDA resumes on the CPU and the other way round).

The previous checkpoint is kept beside the latest (`ckpt.prev.pt`): a latest one that is
truncated or corrupt (a full disk, a dying node) is moved aside and training resumes from the
previous one. A checkpoint made for another plan or training config is refused, never guessed."""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import Callable, Optional

import torch

from core.atomic import write_bytes, write_json
from core.errors import InputError

FORMAT = "giga-block-ckpt/1"
PREVIOUS = "ckpt.prev.pt"


class CheckpointError(InputError):
    pass


class CorruptCheckpoint(CheckpointError):
    """The file is not a readable checkpoint (as opposed to one made for another config)."""


def save(path: Path, payload: dict) -> None:
    from .device import to_cpu

    buf = io.BytesIO()
    torch.save({"format": FORMAT, **to_cpu(payload)}, buf)
    write_bytes(path, buf.getbuffer(), keep_previous=PREVIOUS)
    # what the folder holds, readable without loading the checkpoint (the driver's change check)
    write_json(
        Path(path).with_suffix(".json"),
        {k: payload.get(k) for k in ("plan_hash", "config_hash", "iteration")},
        durable=False,
    )


def load(
    path: Path, plan_hash: str | None = None, config_hash: str | None = None, max_iteration: int | None = None
) -> dict:
    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:
        msg = (str(e).strip().splitlines()[0] if str(e).strip() else "truncated")[:120]
        raise CorruptCheckpoint(f"{path}: unreadable checkpoint ({type(e).__name__}: {msg})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CorruptCheckpoint(f"{path}: not a giga-orchestrate block checkpoint")
    if plan_hash is not None and ck["plan_hash"] != plan_hash:
        raise CheckpointError(
            f"{path}: made for another plan (plan {ck['plan_hash']}, this run {plan_hash}); "
            "use --replan, --fresh or a new output folder"
        )
    if config_hash is not None and ck["config_hash"] != config_hash:
        raise CheckpointError(
            f"{path}: made with another train config ({ck['config_hash']} vs {config_hash}); "
            "use --replan, --fresh or a new output folder"
        )
    if max_iteration is not None and int(ck["iteration"]) > max_iteration:
        raise CheckpointError(
            f"{path}: trained to iteration {int(ck['iteration'])}, more than train.iterations "
            f"= {max_iteration}; raise train.iterations, or use --replan / --fresh to retrain"
        )
    return ck


def load_latest(
    folder: Path,
    plan_hash: str | None = None,
    config_hash: str | None = None,
    max_iteration: int | None = None,
    on_corrupt: Optional[Callable[[str, Path], None]] = None,
) -> Optional[dict]:
    """The newest usable checkpoint in `folder` (ckpt.pt, else ckpt.prev.pt), or None. A corrupt
    one is renamed to `<name>.corrupt-<time>` (kept for inspection) and reported to `on_corrupt`."""
    folder = Path(folder)
    for name in ("ckpt.pt", PREVIOUS):
        p = folder / name
        if not p.is_file():
            continue
        try:
            return load(p, plan_hash, config_hash, max_iteration)
        except CorruptCheckpoint as e:
            aside = p.with_name(f"{name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
            p.rename(aside)
            if on_corrupt is not None:
                on_corrupt(str(e), aside)
    return None


def peek_iteration(folder: Path) -> Optional[int]:
    """The iteration of the newest readable checkpoint in `folder`, without side effects (for
    the journal's "started" event; `load_latest` does the real work)."""
    for name in ("ckpt.pt", PREVIOUS):
        try:
            return int(load(Path(folder) / name)["iteration"])
        except (OSError, CheckpointError, KeyError):
            continue
    return None


def check_final(folder: Path, iterations: int, plan_hash: str, config_hash: str) -> tuple[bool, Optional[str]]:
    """Whether a finished block's checkpoint holds its final iteration, and what was done if not
    (a line for the log). A corrupt ckpt.pt is moved aside; when ckpt.prev.pt holds the final
    iteration it takes its place; otherwise result.json goes aside too, so the block is trained
    again from its newest good checkpoint. Never leaves a block that is done and cannot merge."""
    folder = Path(folder)
    try:
        if int(load(folder / "ckpt.pt", plan_hash, config_hash)["iteration"]) == iterations:
            return True, None
        why = "ckpt.pt does not hold the final iteration"
    except FileNotFoundError:
        why = "ckpt.pt is missing"
    except CorruptCheckpoint as e:
        aside = folder / f"ckpt.pt.corrupt-{time.strftime('%Y%m%d-%H%M%S')}"
        (folder / "ckpt.pt").rename(aside)
        why = f"ckpt.pt is corrupt ({str(e).split(': ', 1)[-1]}; moved to {aside.name})"
    except CheckpointError as e:
        why = str(e)
    try:
        ck = load(folder / PREVIOUS, plan_hash, config_hash)
        prev = int(ck["iteration"])
    except (OSError, CheckpointError, KeyError):
        prev = None
    if prev == iterations:
        write_bytes(folder / "ckpt.pt", (folder / PREVIOUS).read_bytes())
        write_json(folder / "ckpt.json", {k: ck.get(k) for k in ("plan_hash", "config_hash", "iteration")})
        return True, f"{folder}: {why}; ckpt.prev.pt holds the final iteration and stands in for it"
    result = folder / "result.json"
    if result.exists():
        result.rename(folder / f"result.json.stale-{time.strftime('%Y%m%d-%H%M%S')}")
    start = f"iteration {prev}" if prev is not None else "zero (no good checkpoint left)"
    return False, f"{folder}: {why}; the block is trained again from {start}"
