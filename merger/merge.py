"""Prune every block to the anchors inside its cell and stitch the blocks into one model.
Each block keeps its own decoders; rendering the merged model decodes every block's visible
anchors with that block's MLPs and rasterizes them together."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from core.errors import InputError, StageError
from planner.cells import in_cell
from worker.checkpoint import CheckpointError
from worker.checkpoint import load as load_ckpt
from worker.model import AnchorModel
from worker.render import rasterize
from worker.views import at_exposure, level_fn

from .backdrop import Backdrop


class MergeError(StageError):
    pass


@dataclass
class Merged:
    blocks: list[tuple[int, AnchorModel]]
    alignment: np.ndarray
    levels: object
    background: Optional[np.ndarray] = None  # RGB shown where nothing covers a pixel (None: black)
    backdrop: Optional[Backdrop] = None  # scene.background: ground; shown instead of `background`

    @property
    def num_anchors(self) -> int:
        return sum(m.num_anchors for _, m in self.blocks)

    @property
    def device(self) -> torch.device:
        return self.blocks[0][1].xyz.device if self.blocks else torch.device("cpu")

    def to(self, device) -> "Merged":
        self.blocks = [(i, m.to(device)) for i, m in self.blocks]
        return self

    def decode(self, center: torch.Tensor, viewmat, K, width: int, height: int, level_of):
        """Decoded Gaussians of all blocks for a camera (each block with its own decoders)."""
        parts = []
        for _, m in self.blocks:
            idx = m.visible_anchors(center, viewmat, K, width, height, level_of)
            parts.append(m.decode(idx, center))
        cat = lambda k: torch.cat([getattr(p, k) for p in parts]) if parts else torch.zeros(0)
        return {k: cat(k) for k in ("means", "quats", "scales", "opacities", "colors")}

    def background_tensor(self) -> Optional[torch.Tensor]:
        return (
            None
            if self.background is None
            else torch.as_tensor(self.background, dtype=torch.float32, device=self.device)
        )

    def background_for(self, view) -> Optional[torch.Tensor]:
        """What `view` shows where nothing covers a pixel: the ground backdrop's image [H,W,3] when
        there is one, else the background colour [3] (None: black)."""
        return self.backdrop.image(view) if self.backdrop is not None else self.background_tensor()

    @torch.no_grad()
    def render(self, view, **kw):
        """The merged model from `view`, over its background unless `background=` says otherwise."""
        g = self.decode(view.center, view.viewmat, view.K, view.width, view.height, level_fn(self.levels))
        if "background" not in kw:
            kw["background"] = self.background_for(view)
        return at_exposure(
            rasterize(
                g["means"],
                g["quats"],
                g["scales"],
                g["opacities"],
                g["colors"],
                view.viewmat,
                view.K,
                view.width,
                view.height,
                **kw,
            ),
            view,
        )


def prune_to_cell(model: AnchorModel, bounds) -> AnchorModel:
    cell = (tuple(bounds.min), tuple(bounds.max))
    keep = torch.from_numpy(in_cell(model.xyz[:, :2].cpu().numpy().astype(np.float64), cell)).to(model.xyz.device)
    state = {k: v for k, v in model.state_dict().items()}
    for k in ("xyz", "level", "normal", "anchor_feat", "scaling", "offsets"):
        if k in state:
            state[k] = state[k][keep]
    return AnchorModel.from_state(state, model.feat_dim, model.n_offsets)


def merge_blocks(run_dir: Path, cfg, plan) -> Merged:
    run_dir = Path(run_dir)
    blocks = []
    for b in plan.blocks:
        folder = run_dir / "blocks" / str(b.id)
        path = folder / "ckpt.pt"
        if not folder.is_dir():
            raise MergeError(f"{folder}: block folder missing (train block {b.id} first)")
        if not (folder / "result.json").is_file():
            raise MergeError(f"{folder}: block {b.id} has not finished training (no result.json)")
        try:
            ck = load_ckpt(path, plan.config_hash)
        except CheckpointError as e:
            raise MergeError(
                f"{e}; rerun `giga-orchestrate run`: it trains the block again from its newest good checkpoint"
            ) from None
        m = AnchorModel.from_state(ck["model"], cfg.train.feat_dim, cfg.train.n_offsets)
        blocks.append((b.id, prune_to_cell(m, b.bounds)))
    return Merged(blocks, plan.T, plan.lv())


def diverged_blocks(train_psnr: dict, mc) -> dict:
    """{block: why} for the blocks whose final training PSNR (`result.json`'s `train_psnr`) is
    below `merge.min_block_psnr`, or `merge.block_psnr_margin` dB below the median of the other
    blocks': merged silently, such a block would spoil every view that sees its cell."""
    known = {k: float(v) for k, v in train_psnr.items() if v is not None}
    out = {}
    for k, p in known.items():
        others = [v for j, v in known.items() if j != k]
        if p < mc.min_block_psnr:
            out[k] = f"final training PSNR {p:.2f} dB, below merge.min_block_psnr ({mc.min_block_psnr:g} dB)"
        elif others and p < float(np.median(others)) - mc.block_psnr_margin:
            out[k] = (
                f"final training PSNR {p:.2f} dB, {float(np.median(others)) - p:.1f} dB below the other blocks' "
                f"median {float(np.median(others)):.2f} (merge.block_psnr_margin {mc.block_psnr_margin:g})"
            )
    return out


def stitch(run_dir: Path, cfg, plan, scene) -> Merged:
    """`merge_blocks` with what is seen behind the model: the background colour of
    `scene.background`, and with `ground` the backdrop built from the training photos."""
    from core.scene import background_colour

    merged = merge_blocks(run_dir, cfg, plan)
    train = scene.training_indices(cfg.scene)
    merged.background = background_colour(cfg.scene.background, scene, train, response=plan.tone())
    if cfg.scene.background == "ground":
        from .backdrop import build_backdrop

        merged.backdrop = build_backdrop(
            scene,
            plan.T,
            train,
            merged.background,
            cell=cfg.train.coverage_cell,
            anchors=torch.cat([m.xyz.detach().cpu() for _, m in merged.blocks]),
            response=plan.tone(),
        )
    return merged


def save_merged(path: Path, merged: Merged, plan) -> None:
    import io

    from core.atomic import write_bytes
    from worker.device import to_cpu

    buf = io.BytesIO()
    torch.save(
        {
            "format": "giga-merged/1",
            "alignment": merged.alignment.tolist(),
            "levels": plan.levels.model_dump(),
            "plan_hash": plan.config_hash,
            "background": None if merged.background is None else [float(x) for x in merged.background],
            "backdrop": None if merged.backdrop is None else merged.backdrop.state(),
            "blocks": [{"id": i, "model": to_cpu(m.state_dict())} for i, m in merged.blocks],
        },
        buf,
    )
    write_bytes(path, buf.getbuffer(), durable=False)  # fsynced with its folder (atomic_dir)


class MergedModelError(InputError):
    """merged/model.pt is missing, truncated or not ours."""


def load_merged_state(path: Path) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError / UnpicklingError / EOFError on a bad file
        raise MergedModelError(
            f"{path}: unreadable merged model ({type(e).__name__}: "
            f"{str(e).strip().splitlines()[0] if str(e).strip() else 'truncated'}); "
            "rerun `giga-orchestrate run` to merge again"
        ) from None
    if not isinstance(ck, dict) or ck.get("format") != "giga-merged/1":
        raise MergedModelError(f"{path}: not a merged giga-orchestrate model")
    return ck


def load_merged(path: Path, cfg) -> Merged:
    from planner.anchors import Levels

    ck = load_merged_state(path)
    blocks = [
        (b["id"], AnchorModel.from_state(b["model"], cfg.train.feat_dim, cfg.train.n_offsets)) for b in ck["blocks"]
    ]
    bg = ck.get("background")  # absent in files merged before backgrounds: black
    bd = ck.get("backdrop")
    return Merged(
        blocks,
        np.asarray(ck["alignment"]),
        Levels(**ck["levels"]),
        None if bg is None else np.asarray(bg, dtype=np.float32),
        None if bd is None else Backdrop.from_state(bd),
    )
