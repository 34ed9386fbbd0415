"""How well each way of moving a pixel value to another exposure predicts the held-out photos
(issue 13, `core.exposure.Response`).

The camera response is fitted on the training photos' SfM tracks (what the planner does). Then,
for every SfM point seen by a held-out photo and a training photo exposed at least 10 % apart,
the training photo's value is moved to the held-out photo's exposure and compared with what the
held-out photo shows there (median |log| error over the channels' values in 0.02-0.97): with the
exposures ignored, with one factor per photo (`scene.exposure: linear`), through the curve the
fitted response gives (`exif`), and through a curve from the slopes `bench/real_exposure.py`
found per brightness bin (`--warp-slopes`). One JSON line per way.

    .venv/bin/python bench/real_response.py"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
BRIGHTON = ROOT / "tests" / "data" / "brighton_beach"


def track_values(scene) -> dict:
    """{point: {photo: RGB}}: each SfM observation's 5x5-pixel mean colour."""
    import cv2

    pid = np.repeat(np.arange(len(scene.points)), np.diff(scene.track_offsets))
    out: dict = {}
    for i in range(len(scene.cameras)):
        sel = np.nonzero(scene.track_cams == i)[0]
        img = cv2.blur(scene.image(i), (5, 5))
        c = scene.cameras[i]
        xy = np.clip(scene.track_xy[sel].round().astype(int), 0, [c.width - 1, c.height - 1])
        for p, v in zip(pid[sel], img[xy[:, 1], xy[:, 0]]):
            out.setdefault(int(p), {})[i] = v
    return out


def pair_errors(scene, held_out, moves: dict, min_log_ratio: float = 0.1) -> dict:
    """{name: [n] |log| errors}: for each (held-out, training) observation pair of a point,
    `moves[name](value, gain_from, gain_to)` against the held-out photo's value."""
    held = set(held_out)
    errs = {k: [] for k in moves}
    for obs in track_values(scene).values():
        for t in held & set(obs):
            for i in set(obs) - held:
                gt, gi = scene.gain(t), scene.gain(i)
                if abs(np.log(gt / gi)) < min_log_ratio or not ((obs[t] > 0.02) & (obs[t] < 0.97)).all():
                    continue
                c = np.clip(obs[i], 0.02, 0.97)
                for k, move in moves.items():
                    errs[k].append(np.abs(np.log(move(c, gi, gt) / obs[t])))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in errs.items()}


def through(r):
    """A response's move from one photo's exposure to another's."""
    return lambda c, gi, gt: r.at_exposure(r.to_median(c, gi), gt)


WARP_SLOPES = "0.15:1.265,0.25:1.645,0.375:1.283,0.525:0.892,0.8:0.55"


def warp_curve(slopes: str = WARP_SLOPES):
    """A response with one slope for all channels, through the luma:slope pairs."""
    from core.exposure import LEVELS, Response

    at, sl = zip(*[(float(x), float(y)) for x, y in (p.split(":") for p in slopes.split(","))])
    return Response(np.tile(np.interp(np.log(LEVELS), np.log(at), sl), (3, 1)))


def main(argv=None):
    from core.exposure import response_from_tracks
    from core.scene import load_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test-every", type=int, default=6)
    ap.add_argument(
        "--warp-slopes", default=WARP_SLOPES, help="luma:slope pairs (bench/results/real_exposure.jsonl, ex3000's bins)"
    )
    a = ap.parse_args(argv)
    s = load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", downscale=2)
    test = s.test_indices(a.test_every)
    r = response_from_tracks(s, test)
    warp = warp_curve(a.warp_slopes)
    moves = {
        "ignore": lambda c, gi, gt: c,
        "linear": lambda c, gi, gt: c * gt / gi,
        "exif (tracks' response)": through(r),
        "warp bins' curve": through(warp),
    }
    for k, e in pair_errors(s, test, moves).items():
        print(
            json.dumps(
                {
                    "case": "brighton_response",
                    "move": k,
                    "values": int(e.size),
                    "median_log_error": round(float(np.median(e)), 4),
                    "mean_log_error": round(float(np.mean(e)), 4),
                }
            )
        )


if __name__ == "__main__":
    main()
