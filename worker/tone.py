"""The camera's tone response on the training device: `core.exposure.Response.at_exposure` for
tensors, differentiable in the render (the photo loss reaches the scene through it)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def interp(x: Tensor, xp: Tensor, fp: Tensor) -> Tensor:
    """Piecewise-linear through (xp, fp), continued straight past both ends
    (`core.exposure._interp`)."""
    k = torch.searchsorted(xp, x.contiguous()).clamp(1, len(xp) - 1)
    x0, x1, f0, f1 = xp[k - 1], xp[k], fp[k - 1], fp[k]
    return f0 + (x - x0) * (f1 - f0) / (x1 - x0)


class Tone:
    """A `core.exposure.Response` as tensors on one device."""

    def __init__(self, response, device=None, dtype=torch.float32):
        self.response = response
        self.x = torch.tensor(response.log_levels, dtype=dtype, device=device)
        self.u = torch.tensor(response.log_exposure, dtype=dtype, device=device)

    def to(self, device) -> "Tone":
        return self if self.x.device == torch.device(device) else Tone(self.response, device, self.x.dtype)

    def at_exposure(self, img: Tensor, gain: float) -> Tensor:
        """Values [..., 3] at the survey's exposure as a photo exposed `gain` x longer shows them."""
        if gain == 1.0:
            return img
        lg = math.log(gain)
        lv = torch.log(img.clamp_min(1e-4))
        return torch.exp(
            torch.stack([interp(interp(lv[..., c], self.x, self.u[c]) + lg, self.u[c], self.x) for c in range(3)], -1)
        )


def expose(img: Tensor, gain: float, tone: "Tone | None") -> Tensor:
    """A render [..., 3] at a photo's exposure `gain`: through `tone`, or multiplied (None)."""
    if gain == 1.0 or img.shape[-1] == 0:  # a geometry-only render has no colour
        return img
    return img * gain if tone is None else tone.at_exposure(img, gain)
