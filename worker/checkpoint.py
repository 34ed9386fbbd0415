"""The one block checkpoint format: a dict of CPU tensors and plain values, written atomically
and loadable with `torch.load(weights_only=True)` on any device (a checkpoint written on CUDA
resumes on the CPU and the other way round). It is refused when its plan or config differ."""
from __future__ import annotations

from pathlib import Path

import torch

from core.atomic import atomic_path

FORMAT = "giga-block-ckpt/1"


class CheckpointError(Exception):
    pass


def save(path: Path, payload: dict) -> None:
    from .device import to_cpu
    payload = {"format": FORMAT, **to_cpu(payload)}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load(path: Path, plan_hash: str | None = None, config_hash: str | None = None) -> dict:
    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a giga-orchestrate block checkpoint")
    if plan_hash is not None and ck["plan_hash"] != plan_hash:
        raise CheckpointError(f"{path}: made for another plan (plan {ck['plan_hash']}, this run {plan_hash}); "
                              "use --fresh or a new output folder")
    if config_hash is not None and ck["config_hash"] != config_hash:
        raise CheckpointError(f"{path}: made with another train config ({ck['config_hash']} vs {config_hash}); "
                              "use --fresh or a new output folder")
    return ck
