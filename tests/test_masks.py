"""Masks (`scene.masks`): COLMAP's and nerfstudio's layouts, the same lens and downscale as the
photo, and masked pixels out of every loss and out of the mesh."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import BRIGHTON


def brighton_copy(dst, n_images=None):
    """The real flight's model and photos (all, or the first n) in a folder of its own."""
    shutil.copytree(BRIGHTON / "sparse", dst / "sparse")
    (dst / "images").mkdir(parents=True)
    for p in sorted((BRIGHTON / "images").iterdir())[:n_images]:
        shutil.copy(p, dst / "images" / p.name)
    return dst


def test_masks_in_both_layouts_follow_the_photo(tmp_path):
    import cv2

    from core.scene import SceneError, check_image, load_scene

    d = brighton_copy(tmp_path / "s")
    m = tmp_path / "s" / "masks"
    m.mkdir()
    left = np.full((450, 800), 255, np.uint8)
    left[:, :400] = 0  # left half of the stored photo out
    cv2.imwrite(str(m / "DJI_0018.JPG.png"), left)  # COLMAP: <name>.png
    cv2.imwrite(str(m / "DJI_0019.png"), 255 - left)  # nerfstudio: <stem>.png
    s = load_scene(d / "sparse" / "0", d / "images", downscale=2, masks=m)
    a, b = s.mask_u8(0), s.mask_u8(1)
    assert a.shape == b.shape == (s.cameras[0].height, s.cameras[0].width) and a.dtype == np.uint8
    assert set(np.unique(a)) == {0, 1}
    assert a[:, :180].max() == 0 and a[:, 220:].min() == 1  # undistorted, downscaled: still halves
    assert b[:, :180].min() == 1 and b[:, 220:].max() == 0
    assert s.mask_u8(2) is None  # no mask: every pixel counts (COLMAP)
    cv2.imwrite(str(m / "DJI_0020.JPG.png"), left[:200])  # wrong size: named, with both sizes
    s = load_scene(d / "sparse" / "0", d / "images", downscale=2, masks=m)
    with pytest.raises(SceneError, match=r"DJI_0020.JPG.png: mask is 800x200, its photo DJI_0020.JPG is 800x450"):
        check_image(s.cameras[2])
    with pytest.raises(SceneError, match="scene.masks"):
        load_scene(d / "sparse" / "0", d / "images", masks=tmp_path / "nowhere")


def test_masked_losses_ignore_the_masked_pixels():
    from worker.losses import local_consistency_loss, masked_mean, psnr, ssim

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(40, 60, 3, generator=g), torch.rand(40, 60, 3, generator=g)
    mask = torch.ones(40, 60, 1)
    mask[:, 30:] = 0
    b2 = b.clone()
    b2[:, 36:] = 1 - b2[:, 36:]  # changed only beyond the SSIM window of the kept pixels
    assert torch.equal(masked_mean((a - b).abs(), mask), masked_mean((a - b2).abs(), mask))
    assert abs(ssim(a, b, mask) - ssim(a, b2, mask)) < 1e-6 and abs(ssim(a, b) - ssim(a, b2)) > 1e-3
    assert psnr(a, b, mask) == psnr(a, b2, mask)
    assert abs(masked_mean((a - b).abs(), None) - (a - b).abs().mean()) < 1e-7
    K = torch.tensor([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    depth = 5 + torch.rand(40, 60, 1, generator=g)
    normal = torch.nn.functional.normalize(torch.rand(40, 60, 3, generator=g), dim=-1)
    alpha = torch.ones(40, 60, 1)
    n2 = normal.clone()
    n2[:, 36:] = -n2[:, 36:]
    assert torch.allclose(
        local_consistency_loss(normal, depth, K, a, alpha, mask), local_consistency_loss(n2, depth, K, a, alpha, mask)
    )


def _masked_copy(src, dst, alter: bool):
    """The flight with a mask over a block in the middle of every photo; with `alter`, the
    photos' pixels well inside it (60 px from its edge: 15 training pixels) are replaced by noise."""
    import cv2

    shutil.copytree(src / "sparse", dst / "sparse")
    (dst / "images").mkdir(parents=True)
    (dst / "masks").mkdir()
    rng = np.random.default_rng(0)
    for p in sorted((src / "images").iterdir()):
        img = cv2.imread(str(p))
        if alter:
            img[200:250, 320:480] = rng.integers(0, 256, (50, 160, 3), dtype=np.uint8)
        cv2.imwrite(str(dst / "images" / (p.stem + ".png")), img)
        m = np.full(img.shape[:2], 255, np.uint8)
        m[140:310, 240:560] = 0
        cv2.imwrite(str(dst / "masks" / f"{p.stem}.png.png"), m)
    # the model names .JPG photos: rename them in a text copy of the model
    import pycolmap

    rec = pycolmap.Reconstruction(str(dst / "sparse" / "0"))
    for im in rec.images.values():
        im.name = Path(im.name).stem + ".png"
    rec.write(str(dst / "sparse" / "0"))
    return dst


@pytest.mark.slow
def test_masked_pixels_give_no_gradient(tmp_path):
    """Training steps on photos that differ only inside their masks give bit-identical models
    (every loss term: L1, SSIM, the local edge weight, NCC on reference and neighbour, starts
    at step 0 here); without the masks the same photos give different models."""
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from orchestrator.stages import stage_plan
    from worker.train import BlockTrainer

    a = _masked_copy(BRIGHTON, tmp_path / "a", alter=False)
    b = _masked_copy(BRIGHTON, tmp_path / "b", alter=True)
    params = {}
    for use_masks in (True, False):
        for name, d in (("a", a), ("b", b)):
            run = tmp_path / f"run_{name}_{use_masks}"
            scene_over = {"downscale": 4, "test_every": 0, "gt_mesh": None}
            if use_masks:
                scene_over["masks"] = str(d / "masks")
            cfg = load_config(
                write_config(
                    tmp_path / f"{name}{use_masks}.yaml",
                    d,
                    run,
                    scene=scene_over,
                    partition={"cells": [1, 1]},
                    train={
                        "iterations": 12,
                        "local_from": 0.0,
                        "multiview_from": 0.0,
                        "flatten_from": 0.0,
                        "threads": 1,
                        "coverage": True,
                        "random_background": True,
                    },
                )
            )
            scene = scene_from_config(cfg)
            stage_plan(cfg, scene, run, quiet=True)
            t = BlockTrainer(run / "plan", 0, scene, cfg, run / "blocks" / "0")
            terms = [t.step(it) for it in range(12)]
            assert any("ncc" in x for x in terms) and any("local" in x for x in terms)
            params[name, use_masks] = torch.cat([p.detach().flatten() for p in t.model.parameters()])
    assert torch.equal(params["a", True], params["b", True])
    pa, pb = params["a", False], params["b", False]  # different photos: different seeds, or values
    assert pa.shape != pb.shape or not torch.allclose(pa, pb)


@pytest.mark.slow
def test_masked_pixels_stay_out_of_the_mesh(tmp_path):
    from conftest import write_config

    from core.config import load_config
    from core.scene import scene_from_config
    from merger.merge import merge_blocks
    from merger.mesh import render_frames
    from orchestrator.stages import stage_plan
    from worker.train import train_block

    d = _masked_copy(BRIGHTON, tmp_path / "s", alter=False)
    run = tmp_path / "run"
    cfg = load_config(
        write_config(
            tmp_path / "c.yaml",
            d,
            run,
            scene={"downscale": 8, "test_every": 0, "gt_mesh": None},
            partition={"cells": [1, 1]},
            train={
                "iterations": 300,
                "checkpoint_every": 300,
                "threads": 2,
                "coverage": True,
                "random_background": True,
            },
        )
    )
    scene = scene_from_config(cfg)
    plan = stage_plan(cfg, scene, run, quiet=True)
    train_block(run / "plan", 0, scene, cfg, run / "blocks" / "0")
    merged = merge_blocks(run, cfg, plan)
    cfg.scene.masks = d / "masks"
    masked_scene = scene_from_config(cfg)
    sq = masked_scene.mask_u8(4) == 0
    f0 = render_frames(merged, scene, plan, [4])[0]
    f = render_frames(merged, masked_scene, plan, [4])[0]
    assert 0.1 < sq.mean() < 0.3 and (f0.depth[sq] > 0).mean() > 0.3  # the model has a surface there
    assert (f.depth[sq] == 0).all()  # the masked pixels are not fused
    assert np.array_equal(f.depth[~sq], f0.depth[~sq])  # the others are, as they were
