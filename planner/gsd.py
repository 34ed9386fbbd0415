"""The survey's ground sampling distance: the size of a photo's pixel on the ground, the unit in
which surveys judge their outputs (the orthophoto's pixel, the mesh's tolerances)."""

from __future__ import annotations

import numpy as np

NADIR_DEG = 25.0  # photos further than this from straight down are obliques: their GSD is no survey's


def nadir_gsd(scene, plan, training: bool = False) -> float:
    """The median over the photos looking down of their height above the ground (the SfM points'
    median height in the plan's aligned frame) over their focal length in pixels of the photos as
    stored (`training`: of the training images, after `scene.downscale`), in the training frame's
    units (SfM units; divide by `plan.metre` for metres)."""
    from .align import apply

    pts = apply(plan.T, scene.points)
    ground = float(np.median(pts[:, 2])) if len(pts) else 0.0
    up = plan.T[2, :3] / np.linalg.norm(plan.T[2, :3])
    heights = apply(plan.T, np.stack([c.center for c in scene.cameras]))[:, 2] - ground
    gsds = []
    for c, h in zip(scene.cameras, heights):
        if -(c.forward @ up) < np.cos(np.deg2rad(NADIR_DEG)) or h <= 0:
            continue
        f = c.K[0, 0] if training else c.K[0, 0] * (c.source_size or (c.width, c.height))[0] / c.width
        gsds.append(float(h) / f)
    if not gsds:
        raise ValueError("no camera looks down at the ground: the survey has no nadir GSD")
    return float(np.median(gsds))
