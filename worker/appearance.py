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
        self.net = nn.Sequential(nn.Conv2d(3 + dim, hidden, 3, padding=1), nn.ReLU(True),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(True),
                                 nn.Conv2d(hidden, 3, 3, padding=1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, image: Tensor, index: int) -> Tensor:
        """image [H,W,3] -> I_a [H,W,3]; starts as the identity (multiplier 1). The gain stays in
        [1/max_gain, max_gain]: an unbounded one went negative on a poorly started block and
        reversed every colour gradient to the scene (its opacities died)."""
        H, W, _ = image.shape
        x = image.permute(2, 0, 1)[None]
        small = F.interpolate(x, size=(max(1, H // self.down), max(1, W // self.down)), mode="area")
        e = self.embedding.weight[index][None, :, None, None].expand(1, -1, *small.shape[-2:])
        raw = self.net(torch.cat([small, e], 1))
        mult = torch.exp(self.max_log_gain * torch.tanh(raw / self.max_log_gain))
        mult = F.interpolate(mult, size=(H, W), mode="bilinear", align_corners=False)
        return (x * mult)[0].permute(1, 2, 0)
