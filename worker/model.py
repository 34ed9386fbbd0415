"""Hierarchical anchor Gaussians (Octree-GS / Scaffold-GS style).

Each anchor has a fixed position and LOD level, a feature, a 6-d log scale and n learnable
offsets. Small MLPs decode, per offset and view, opacity, scale + rotation and colour. Colour
does not see the appearance embedding: appearance is a separate per-image multiplier
(`appearance.py`), so evaluation and export render a clean, appearance-free model."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


def mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(True), nn.Linear(h, o))


@dataclass
class Decoded:
    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor
    anchor_idx: Tensor  # anchor of each Gaussian
    offset_mask: Tensor  # [A_vis, n] which offsets of the visible anchors were kept
    anchor_vis: Tensor  # indices of anchors that passed LOD + frustum
    opacity_all: Tensor  # [A_vis, n] raw opacities (densification statistics)


class AnchorModel(nn.Module):
    def __init__(
        self,
        xyz: Tensor,
        level: Tensor,
        voxel: Tensor,
        feat_dim: int = 32,
        n_offsets: int = 10,
        normal: Tensor | None = None,
    ):
        super().__init__()
        A = len(xyz)
        self.n_offsets, self.feat_dim = n_offsets, feat_dim
        self.register_buffer("xyz", xyz.float())
        self.register_buffer("level", level.long())
        # the SfM surface normal around each anchor (planner.anchors.anchor_normals; 0 = none),
        # an orientation prior for its Gaussians
        self.register_buffer("normal", torch.zeros(A, 3) if normal is None else normal.float())
        self.anchor_feat = nn.Parameter(torch.zeros(A, feat_dim))
        self.scaling = nn.Parameter(torch.log(voxel.float())[:, None].repeat(1, 6))
        self.offsets = nn.Parameter(torch.zeros(A, n_offsets, 3))
        self.mlp_opacity = mlp(feat_dim + 3, feat_dim, n_offsets)
        self.mlp_cov = mlp(feat_dim + 3, feat_dim, 7 * n_offsets)
        self.mlp_color = mlp(feat_dim + 3, feat_dim, 3 * n_offsets)

    @property
    def num_anchors(self) -> int:
        return len(self.xyz)

    def anchor_params(self) -> list[str]:
        return ["anchor_feat", "scaling", "offsets"]

    def visible_anchors(
        self, cam_center: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int, level_of, pad: float = 0.15
    ) -> Tensor:
        """LOD mask (level <= L(d), rounded) and frustum pre-filter with a margin."""
        d = (self.xyz - cam_center).norm(dim=-1)
        keep = self.level <= level_of(d)
        pc = self.xyz @ viewmat[:3, :3].T + viewmat[:3, 3]
        z = pc[:, 2]
        u = K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]
        mw, mh = pad * width, pad * height
        keep &= (z > 0.01) & (u > -mw) & (u < width + mw) & (v > -mh) & (v < height + mh)
        return torch.nonzero(keep)[:, 0]

    def _mlp_input(self, idx: Tensor, cam_center: Tensor) -> Tensor:
        """Anchor feature + unit view direction (camera -> anchor): what every decoder sees."""
        dirs = self.xyz[idx] - cam_center
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return torch.cat([self.anchor_feat[idx], dirs], -1)

    def view_colors(self, idx: Tensor, cam_center: Tensor) -> Tensor:
        """[A, n, 3] colour of every offset (kept or not) seen from `cam_center` (SH fitting)."""
        return torch.sigmoid(self.mlp_color(self._mlp_input(idx, cam_center))).reshape(-1, self.n_offsets, 3)

    def decode(self, idx: Tensor, cam_center: Tensor) -> Decoded:
        xyz = self.xyz[idx]
        h = self._mlp_input(idx, cam_center)
        n = self.n_offsets
        op = torch.tanh(self.mlp_opacity(h))  # [A,n]
        mask = op > 0
        cov = self.mlp_cov(h).reshape(-1, n, 7)
        col = torch.sigmoid(self.mlp_color(h)).reshape(-1, n, 3)
        sc = torch.exp(self.scaling[idx])  # [A,6]
        means = xyz[:, None] + self.offsets[idx] * sc[:, None, :3]
        scales = sc[:, None, 3:] * torch.sigmoid(cov[..., :3])
        quats = cov[..., 3:]
        quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        aidx = idx[:, None].expand(-1, n)
        return Decoded(means[mask], quats[mask], scales[mask], op[mask], col[mask], aidx[mask], mask, idx, op.detach())

    @torch.no_grad()
    def extend(self, xyz: Tensor, level: Tensor, feat: Tensor, voxel: Tensor, normal: Tensor | None = None) -> dict:
        """Append anchors; returns the new rows of each anchor parameter (for the optimizer)."""
        A = len(xyz)
        new = {
            "anchor_feat": feat.clone(),
            "scaling": torch.log(voxel)[:, None].repeat(1, 6),
            "offsets": torch.zeros(A, self.n_offsets, 3, device=self.xyz.device),
        }
        self.xyz = torch.cat([self.xyz, xyz.to(self.xyz)])
        self.level = torch.cat([self.level, level.to(self.level)])
        self.normal = torch.cat(
            [self.normal, torch.zeros_like(xyz).to(self.normal) if normal is None else normal.to(self.normal)]
        )
        return new

    @torch.no_grad()
    def keep_anchors(self, keep: Tensor) -> None:
        """Drop the buffers of pruned anchors (parameters: `optim.replace_rows`)."""
        self.xyz, self.level, self.normal = self.xyz[keep], self.level[keep], self.normal[keep]

    @classmethod
    def from_state(cls, state: dict, feat_dim: int, n_offsets: int) -> "AnchorModel":
        state = dict(state)
        state.setdefault("normal", torch.zeros(len(state["xyz"]), 3))  # models from before the prior
        m = cls(state["xyz"], state["level"], torch.ones(len(state["xyz"])), feat_dim, n_offsets)
        m.load_state_dict(state)
        return m
