"""The view and render API of a trained block, shared by training, the merge, export and
evaluation: a camera in the plan's aligned frame (`View`), the views of a plan, the level of
detail a camera renders, and `render_view` (decode the anchors a view sees, rasterize them, move
the colours to the photo's exposure). Nothing here trains."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from . import checkpoint as ckpt
from .model import AnchorModel
from .render import rasterize
from .tone import Tone, expose


@dataclass
class View:
    index: int  # scene camera index
    viewmat: torch.Tensor
    K: torch.Tensor
    center: torch.Tensor
    width: int
    height: int
    gain: float = 1.0  # the photo's exposure over the survey's (`Scene.gain`): renders are moved by it
    tone: Optional[Tone] = None  # through the camera's response (`Plan.tone`); None: multiplied

    def to(self, device) -> "View":
        return replace(
            self,
            viewmat=self.viewmat.to(device),
            K=self.K.to(device),
            center=self.center.to(device),
            tone=None if self.tone is None else self.tone.to(device),
        )


def aligned_views(scene, T: np.ndarray, indices, device=None, response=None) -> list[View]:
    """The cameras `indices` in the plan's frame `T`, at their photos' exposures through the
    camera's `response` (`core.exposure.Response`; None: one factor). `plan_views` takes both
    from a plan."""
    Ti = np.linalg.inv(T)
    tone = None if response is None else Tone(response, device)  # one copy, shared by the views
    out = []
    for i in indices:
        c = scene.cameras[i]
        vm = c.viewmat @ Ti
        v = View(
            i,
            torch.tensor(vm, dtype=torch.float32),
            torch.tensor(c.K, dtype=torch.float32),
            torch.tensor((T @ np.append(c.center, 1))[:3], dtype=torch.float32),
            c.width,
            c.height,
            scene.gain(i),
            tone,
        )
        out.append(v if device is None else v.to(device))
    return out


def plan_views(scene, plan, indices, device=None) -> list[View]:
    """`aligned_views` in `plan`'s frame, through its camera response."""
    return aligned_views(scene, plan.T, indices, device, plan.tone())


def neighbours(views: list[View], max_angle: float = 30.0, k: int = 8) -> list[list[int]]:
    """PGSR's neighbour choice: viewing directions within `max_angle`, centres not coincident, nearest k."""
    fw = torch.stack([v.viewmat[2, :3] for v in views]).cpu()
    cc = torch.stack([v.center for v in views]).cpu()
    d = torch.cdist(cc, cc)
    med = d[d > 0].median() if (d > 0).any() else torch.tensor(1.0)
    cosang = fw @ fw.T
    out = []
    for i in range(len(views)):
        ok = (cosang[i] > math.cos(math.radians(max_angle))) & (d[i] > 0.01 * med) & (d[i] < 3 * med)
        ok[i] = False
        cand = torch.nonzero(ok)[:, 0]
        out.append(cand[d[i, cand].argsort()[:k]].tolist())
    return out


def level_fn(levels):
    """`planner.anchors.Levels.level_for` on tensors: the level a camera at distance d renders."""

    def f(d: torch.Tensor) -> torch.Tensor:
        x = torch.round(torch.log2(levels.d_max / d.clamp_min(1e-9)) / math.log2(levels.fork))
        return x.clamp(0, levels.K - 1).long()

    return f


def render_view(
    model,
    v: View,
    level_of,
    appearance=None,
    slot=None,
    colour: bool = True,
    drop: Optional[Callable[[int], torch.Tensor]] = None,
    **kw,
):
    """Decode the anchors `v` sees at its level and rasterize them. `colour=False` renders only
    the geometry (alpha, normal, plane distance, depth): 4 channels instead of 7, the same values.
    `drop(n)` gives opacity factors for the n decoded Gaussians (training only, `drop_weights`);
    the returned `dec` then carries the opacities that were rendered."""
    idx = model.visible_anchors(v.center, v.viewmat, v.K, v.width, v.height, level_of)
    dec = model.decode(idx, v.center)
    if drop is not None:
        dec = replace(dec, opacities=dec.opacities * drop(len(dec.opacities)).to(dec.opacities))
    out = rasterize(
        dec.means,
        dec.quats,
        dec.scales,
        dec.opacities,
        dec.colors if colour else dec.colors[:, :0],
        v.viewmat,
        v.K,
        v.width,
        v.height,
        **kw,
    )
    return dec, at_exposure(out, v)


def at_exposure(out, v: View):
    """The render as the photo of `v` shows it: its colours (background included) at the
    photo's exposure over the survey's (`core.exposure`), through the camera's response where
    the plan has one. The scene is learned and exported at the survey's median exposure."""
    return out if v.gain == 1.0 else replace(out, image=expose(out.image, v.gain, v.tone))


def load_block_model(out_dir: Path, cfg, device=None) -> tuple[AnchorModel, dict]:
    ck = ckpt.load(Path(out_dir) / "ckpt.pt")
    m = AnchorModel.from_state(ck["model"], cfg.train.feat_dim, cfg.train.n_offsets)
    return (m if device is None else m.to(device)), ck
