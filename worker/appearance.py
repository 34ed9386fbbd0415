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
        # each photo's last mean log gain per channel: what `drift` averages over the photos
        self.register_buffer("mean_log_gain", torch.zeros(n_images, 3))

    def log_gain(self, image: Tensor, index: int) -> Tensor:
        """image [H,W,3] -> log of the multiplier [1,3,h,w] at 1/down. Starts at 0 (identity) and
        stays in [-log max_gain, log max_gain]: an unbounded gain went negative on a poorly
        started block and reversed every colour gradient to the scene (its opacities died)."""
        H, W, _ = image.shape
        x = image.permute(2, 0, 1)[None]
        small = F.interpolate(x, size=(max(1, H // self.down), max(1, W // self.down)), mode="area")
        e = self.embedding.weight[index][None, :, None, None].expand(1, -1, *small.shape[-2:])
        raw = self.net(torch.cat([small, e], 1))
        return self.max_log_gain * torch.tanh(raw / self.max_log_gain)

    @staticmethod
    def apply(image: Tensor, log_gain: Tensor) -> Tensor:
        H, W, _ = image.shape
        mult = F.interpolate(torch.exp(log_gain), size=(H, W), mode="bilinear", align_corners=False)
        return (image.permute(2, 0, 1)[None] * mult)[0].permute(1, 2, 0)

    def forward(self, image: Tensor, index: int) -> Tensor:
        """image [H,W,3] -> I_a [H,W,3]."""
        return self.apply(image, self.log_gain(image, index))

    def drift(self, log_gain: Tensor, index: int) -> Tensor:
        """Squared mean log gain over all photos (this one's with its gradient, the others' as last
        seen), times the number of photos so that this photo's gradient does not shrink with it.
        The scene's colours and the gains are only defined up to a common factor; left free, a
        block's colours drifted about 8 % brighter than its photos (and the next block's 4 %),
        which is what test views and the merged model, rendered without appearance, show."""
        g = log_gain.mean((0, 2, 3))
        n = len(self.mean_log_gain)
        mean = (self.mean_log_gain.sum(0) - self.mean_log_gain[index] + g) / n
        with torch.no_grad():
            self.mean_log_gain[index] = g.detach()
        return n * (mean**2).sum()
