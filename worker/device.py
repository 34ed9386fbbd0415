"""The one device of a worker process, and moving data to it.

Everything a block trains with (model, appearance net, optimizer state, images, losses,
densification statistics, renders) lives on the device `resolve_device` returns; images are
decoded to uint8 on the host and converted on the device, so the host-to-device copy is a
quarter of a float32 one. Checkpoints hold CPU tensors (`to_cpu`) and load anywhere."""

from __future__ import annotations

import logging
from typing import Any, Optional

import numpy as np
import torch

from core.errors import InputError

log = logging.getLogger(__name__)


class DeviceError(InputError):
    """The configured device cannot be had; the message names the setting."""


def resolve_device(setting: str = "auto") -> torch.device:
    """`train.device` -> a torch device. `cuda` without a usable GPU is an error, never a silent
    fallback; `auto` takes the GPU when this process has one. Under Ray, CUDA_VISIBLE_DEVICES is
    set per actor, so the actor's GPU is always `cuda:0`."""
    if setting == "cpu":
        return torch.device("cpu")
    if setting not in ("auto", "cuda"):
        raise DeviceError(f"train.device: unknown device {setting!r} (auto, cpu, cuda)")
    if torch.cuda.is_available():
        return torch.device("cuda", 0)
    if setting == "cuda":
        raise DeviceError(
            "train.device: 'cuda' but this process sees no CUDA GPU "
            f"(torch {torch.__version__}, CUDA build: {torch.version.cuda is not None}); "
            "use train.device: auto or cpu"
        )
    return torch.device("cpu")


def image_to(img: np.ndarray, device: torch.device) -> torch.Tensor:
    """An RGB image [H,W,3] (uint8 or float in [0,1]) as float32 in [0,1] on `device`; uint8 is
    copied first (a quarter of the bytes) and converted there."""
    # a plain copy: pinning a fresh buffer every iteration costs more than it saves
    t = torch.from_numpy(np.ascontiguousarray(img)).to(device)
    if t.dtype == torch.uint8:
        return t.float().div_(255.0)
    return t.float()


def mask_to(mask: Optional[np.ndarray], device: torch.device) -> Optional[torch.Tensor]:
    """A uint8 mask [H,W] (1 = the pixel counts) as float32 [H,W,1] on `device`; None stays None."""
    if mask is None:
        return None
    return torch.from_numpy(np.ascontiguousarray(mask)).to(device).float()[..., None]


def to_cpu(x: Any) -> Any:
    """A copy of a nested dict/list of tensors with every tensor on the CPU (checkpoint payloads)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: to_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_cpu(v) for v in x)
    return x


def describe(device: torch.device) -> str:
    """What the journal says about a device: 'cpu' or 'cuda:0 (NVIDIA H100 ...)'."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)
