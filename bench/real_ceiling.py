"""How high can a held-out Brighton view score from these training photos at all? (issue 13)

`bench/real_depth.py` bounds what draws each pixel from *one* photo. A 3D model can do more: it
can blend what several photos saw. This is a ceiling for that, chosen with the answer (a cheat
twice over): per window (31x31 by default) one surface depth, the best of 41 in 0.6-1.4x the
model's, and the best linear blend of every training photo that frames the whole window, warped
through that depth, with the blend's weights fitted by least squares to the held-out photo
itself (one weight a photo, shared by the channels: exposure and mixing, no colour invention).
Beside it: the best single photo with one gain a window (what mixing adds), and the render itself
with one gain a window (how much of its loss is local brightness rather than structure).
Where no training photo frames a window the render's own error counts, so each view's figure is
directly comparable with its test PSNR and with issue 13's targets (>= 22 dB on average, no
view below 19). Prints one JSON line per view and a summary line.

    .venv/bin/python bench/real_ceiling.py RUN [--data tests/data/brighton_beach] [--window 31]"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.real_depth import load_run, run_args, view_rays, warp  # noqa: E402


def db(mse: float) -> float:
    return round(float(-10 * np.log10(max(mse, 1e-12))), 2)


def blend_error(
    warps: list[np.ndarray],
    valid: list[np.ndarray],
    gt: np.ndarray,
    window: int,
    masks: list[np.ndarray],
    ridge: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Per window (centred at each pixel): the least-squares blend sum_t w_t * warps[t] of the
    photos valid there (weights shared by the channels), fitted on the pixels each of `masks`
    [H,W] marks. Returns err [k,k,H,W], the blend fitted on masks[i] scored on masks[j] (mean
    squared error per channel; inf where no photo is valid), and single [k,H,W], the best valid
    photo times one gain, fitted and scored on masks[i]. Each mask's sums are made once."""
    import cv2

    box = lambda x: cv2.blur(x.astype(np.float32), (window, window))
    n, k = len(warps), len(masks)
    H, W = gt.shape[:2]
    V = np.stack(valid, -1)  # [H,W,n] photo frames the whole window
    any_v = V.any(-1)
    Vv = V[any_v]
    both = Vv[:, :, None] & Vv[:, None, :]
    systems = []
    for m in masks:
        G = np.zeros((int(any_v.sum()), n, n))
        b = np.zeros((int(any_v.sum()), n))
        for i in range(n):
            b[:, i] = box((warps[i] * gt).sum(-1) * m)[any_v]
            for j in range(i, n):
                G[:, i, j] = G[:, j, i] = box((warps[i] * warps[j]).sum(-1) * m)[any_v]
        # photos not valid in a window drop out of its system
        systems.append(
            (
                np.where(both, G, 0),
                np.where(Vv, b, 0),
                box((gt * gt).sum(-1) * m)[any_v].astype(np.float64),
                np.maximum(box(m.astype(np.float32))[any_v], 1e-6),
            )
        )
    err = np.full((k, k, H, W), np.inf, np.float32)
    single = np.full((k, H, W), np.inf, np.float32)
    for i, (G, b, g2, frac) in enumerate(systems):
        A = G + np.eye(n) * np.where(Vv, ridge, 1.0)[..., None]  # identity rows for the dropped
        w = np.linalg.solve(A, b[..., None])[..., 0]
        for j, (Gs, bs, g2s, fs) in enumerate(systems):
            res = g2s - 2 * (w * bs).sum(-1) + np.einsum("ki,kij,kj->k", w, Gs, w)
            err[i, j][any_v] = np.maximum(res, 0) / 3 / fs
        one = np.where(Vv, g2[:, None] - b**2 / np.maximum(np.einsum("kii->ki", G), 1e-12), np.inf).min(-1)
        single[i][any_v] = np.maximum(one, 0) / 3 / frac
    return err, single


def draw_gain(rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], dst: Path, stops: float = 0.5) -> None:
    """photo | render | the render's local gain (log2 of the per-window gain that best brings it
    to the photo; blue: the render too bright there, red: too dark, +-`stops` full scale), a row a view."""
    import cv2

    out = []
    for name, photo, render, log2_gain in rows:
        c = (np.clip((log2_gain + stops) / (2 * stops), 0, 1) * 255).astype(np.uint8)
        gain = cv2.applyColorMap(c, cv2.COLORMAP_JET).astype(np.float32) / 255  # BGR
        row = np.concatenate([photo[..., ::-1], render[..., ::-1], gain], 1)
        img = (np.clip(row, 0, 1) * 255 + 0.5).astype(np.uint8)
        cv2.putText(
            img,
            f"{name}  photo | render | render's local gain: blue too bright, red too dark (+-{stops} stops)",
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        out.append(img)
    dst.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dst), np.concatenate(out, 0))


def main(argv=None) -> list[dict]:
    import cv2
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    run_args(ap)
    ap.add_argument("--window", type=int, default=31)
    ap.add_argument("--depths", type=int, default=41, help="depth ratios tried in 0.6-1.4x the model's")
    ap.add_argument(
        "--cross",
        action="store_true",
        help="also fit on a checkerboard half of the pixels and score on the other (about 2x the time)",
    )
    ap.add_argument("--png", type=Path, help="draw photo | render | the render's local gain here")
    a = ap.parse_args(argv)
    scene, plan, merged, tests, train = load_run(a)
    photos = {t.index: scene.image(t.index) for t in train}
    ratios = np.linspace(0.6, 1.4, a.depths)
    box = lambda x: cv2.blur(x.astype(np.float32), (a.window, a.window))
    erode = lambda m: cv2.erode(m.astype(np.uint8), np.ones((a.window, a.window), np.uint8)) > 0
    out, pictures = [], []
    for v in tests:
        with torch.no_grad():
            r = merged.render(v)
        render, depth = r.image.clamp(0, 1).numpy(), r.depth[..., 0].numpy()
        depth = np.where(depth > 0, depth, np.median(depth[depth > 0]))
        gt = scene.image(v.index)
        rays_w, centre = view_rays(v)
        render_err = box(((render - gt) ** 2).mean(-1))
        # the render itself times one gain per window, fitted to the answer: how much of its loss
        # is local brightness rather than structure
        rg, rr = box((render * gt).sum(-1)), np.maximum(box((render * render).sum(-1)), 1e-9)
        render_gain = np.maximum(box((gt * gt).sum(-1)) - rg**2 / rr, 0) / 3
        pictures.append((scene.cameras[v.index].name, gt, render, np.log2(np.maximum(rg, 1e-9) / rr)))
        H, W = depth.shape
        A = ((np.add.outer(np.arange(H), np.arange(W)) % 2) == 0).astype(np.float32)  # a checkerboard
        ones = np.ones_like(A)
        inf = lambda: np.full(depth.shape, np.inf, np.float32)
        best_in, best_single, fit_a, fit_b, test_a, test_b = inf(), inf(), inf(), inf(), inf(), inf()
        for ratio in ratios:
            warps, valid = [], []
            for t in train:
                w = warp(photos[t.index], t, rays_w, centre, depth * ratio)
                ok = w[..., 0] >= 0
                if not ok.any():
                    continue
                warps.append(np.where(ok[..., None], w, 0))
                valid.append(erode(ok))
            if not warps:
                continue
            err, single = blend_error(warps, valid, gt, a.window, [ones])
            best_in, best_single = np.minimum(best_in, err[0, 0]), np.minimum(best_single, single[0])
            if a.cross:
                # cross-validated: depth and weights chosen on one half of the pixels, scored on the other
                err, _ = blend_error(warps, valid, gt, a.window, [A, 1 - A])
                for fit, held, i in ((fit_a, test_a, 0), (fit_b, test_b, 1)):
                    up = err[i, i] < fit
                    fit[up], held[up] = err[i, i][up], err[i, 1 - i][up]
        covered = np.isfinite(best_in)
        cross = (test_a + test_b) / 2
        view = lambda e: db(float(np.where(covered, np.minimum(e, render_err), render_err).mean()))
        line = {
            "case": "brighton_ceiling",
            "run": str(a.run),
            "view": scene.cameras[v.index].name,
            "window": a.window,
            "covered": round(float(covered.mean()), 3),
            "render_psnr": db(float(((render - gt) ** 2).mean())),
            "render_psnr_covered": db(float(render_err[covered].mean())),
            "render_gain_view_psnr": db(float(render_gain.mean())),
            "blend_psnr_covered": db(float(best_in[covered].mean())),
            "one_photo_gain_psnr_covered": db(float(best_single[covered].mean())),
            # the whole view: the oracle where it has a window and beats the render, the render elsewhere
            "ceiling_view_psnr": view(best_in),
            "one_photo_gain_view_psnr": view(best_single),
        }
        if a.cross:
            line |= {
                "blend_cross_psnr_covered": db(float(cross[covered].mean())),
                "ceiling_cross_view_psnr": view(cross),
            }
        out.append(line)
        print(json.dumps(line), flush=True)
    kinds = ("ceiling", "one_photo_gain", "render_gain") + (("ceiling_cross",) if a.cross else ())
    summary = {
        "case": "brighton_ceiling_summary",
        "run": str(a.run),
        "window": a.window,
        "render_psnr": round(float(np.mean([l["render_psnr"] for l in out])), 2),
        **{f"{k}_psnr": round(float(np.mean([l[f"{k}_view_psnr"] for l in out])), 2) for k in kinds},
        **{f"{k}_worst_view": min(l[f"{k}_view_psnr"] for l in out) for k in kinds},
    }
    print(json.dumps(summary), flush=True)
    if a.png:
        draw_gain(pictures, a.png)
    return out + [summary]


if __name__ == "__main__":
    main()
