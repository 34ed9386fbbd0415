"""Decoupled appearance (VastGaussian): a per-image embedding and a small conv net on a 1/downsample
render give a per-pixel colour multiplier, I_a = phi(I, emb) * I. Only used in training."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Appearance(nn.Module):
    def __init__(self, n_images: int, dim: int = 32, down: int = 16, hidden: int = 32, max_gain: float = 2.0):
        super().__init__()
        self.down = down
        self.max_log_gain = math.log(max_gain)
        self.embedding = nn.Embedding(n_images, dim)
        nn.init.zeros_(self.embedding.weight)
        self.net = nn.Sequential(
            nn.Conv2d(3 + dim, hidden, 3, padding=1),
            nn.ReLU(True),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(True),
            nn.Conv2d(hidden, 3, 3, padding=1),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # each photo's last small render (the net's input, in half precision: a block of 300 photos
        # of 1000x750 holds 5 MB), so `drift` can ask the net as it is now for other photos' gains;
        # `turn` rotates which ones (no RNG: resumes stay exact)
        self.register_buffer("small", torch.zeros(n_images, 3, 1, 1, dtype=torch.float16))
        self.register_buffer("cached", torch.zeros(n_images, dtype=torch.bool))
        self.register_buffer("turn", torch.zeros((), dtype=torch.long))

    def load_state(self, state: dict) -> None:
        """A checkpoint's state; one written before the render cache (with the old pin's
        `mean_log_gain` instead) starts with nothing cached."""
        state = dict(state)
        state.pop("mean_log_gain", None)
        if "small" in state:
            self.small = torch.zeros_like(state["small"]).to(self.small.device)
        else:
            state.update(small=self.small, cached=self.cached, turn=self.turn)
        self.load_state_dict(state)

    def _bounded(self, small: Tensor, index: Tensor) -> Tensor:
        """small renders [k,3,h,w] of photos `index` [k] -> their log gains [k,3,h,w]."""
        e = self.embedding.weight[index][:, :, None, None].expand(-1, -1, *small.shape[-2:])
        raw = self.net(torch.cat([small, e], 1))
        return self.max_log_gain * torch.tanh(raw / self.max_log_gain)

    def _remember(self, small: Tensor, index: int) -> None:
        with torch.no_grad():
            if not bool(self.cached.any()) and self.small.shape[-2:] != small.shape[-2:]:
                self.small = small.new_zeros(len(self.small), 3, *small.shape[-2:], dtype=torch.float16)
            if small.shape[-2:] != self.small.shape[-2:]:  # a photo of another size: the net sees it resized
                small = F.interpolate(small, size=tuple(self.small.shape[-2:]), mode="area")
            self.small[index] = small[0].detach()
            self.cached[index] = True

    def log_gain(self, image: Tensor, index: int) -> Tensor:
        """image [H,W,3] -> log of the multiplier [1,3,h,w] at 1/down. Starts at 0 (identity) and
        stays in [-log max_gain, log max_gain]: an unbounded gain went negative on a poorly
        started block and reversed every colour gradient to the scene (its opacities died)."""
        H, W, _ = image.shape
        x = image.permute(2, 0, 1)[None]
        small = F.interpolate(x, size=(max(1, H // self.down), max(1, W // self.down)), mode="area")
        if self.training and torch.is_grad_enabled():
            self._remember(small, index)
        return self._bounded(small, torch.tensor([index], device=small.device))

    @staticmethod
    def apply(image: Tensor, log_gain: Tensor) -> Tensor:
        H, W, _ = image.shape
        mult = F.interpolate(torch.exp(log_gain), size=(H, W), mode="bilinear", align_corners=False)
        return (image.permute(2, 0, 1)[None] * mult)[0].permute(1, 2, 0)

    def forward(self, image: Tensor, index: int) -> Tensor:
        """image [H,W,3] -> I_a [H,W,3]."""
        return self.apply(image, self.log_gain(image, index))

    def drift(self, log_gain: Tensor, index: int, fresh: int = 8) -> Tensor:
        """The squared mean log gain of this photo and `fresh` others spread over the block (their
        last small renders through the net as it is now; a different set each step), times their
        number. The scene's colours and the gains are only defined up to a common factor; left
        free, a block's colours drifted about 8 % brighter than its photos (and the next block's
        4 %), which is what test views and the merged model, rendered without appearance, show.
        Every gain in the mean is today's: the mean of all photos' gains as each was last seen
        (up to a block's photo count of steps old) made the pin correct what it had already
        corrected, and on a block of 72 photos its term swung from 0.1 to 61 and the training
        PSNR with it (a held-out city scene). A sample's mean holds the pin at any block size;
        the spread of the photos' own gains adds a constant to the term, not a pull."""
        g = log_gain.mean((0, 2, 3))
        others = torch.nonzero(self.cached, as_tuple=True)[0]
        others = others[others != index]
        k = min(fresh, len(others))
        gains = [g[None]]
        if k:
            stride = len(others) // k
            pick = others[(int(self.turn) + stride * torch.arange(k, device=others.device)) % len(others)]
            gains.append(self._bounded(self.small[pick].float(), pick).mean((2, 3)))  # with their gradient
            with torch.no_grad():
                self.turn += 1
        mean = torch.cat(gains).mean(0)
        return (k + 1) * (mean**2).sum()
