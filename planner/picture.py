"""partition.png: a top-down picture of the plan. Anchor density as the grey background, cell
borders, cameras coloured by their core cell with a ring per extra cell they serve, and the
camera / anchor counts of every cell."""

from __future__ import annotations

import numpy as np

PALETTE = np.array(
    [
        [230, 25, 75],
        [60, 180, 75],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [0, 128, 128],
        [170, 110, 40],
        [128, 0, 0],
        [0, 0, 128],
        [128, 128, 0],
        [255, 225, 25],
        [170, 255, 195],
        [0, 0, 0],
    ]
)


def partition_picture(path, plan, extras, size: int = 900):
    import cv2

    xyz, cc = extras["xyz"], extras["centers"]
    allxy = np.concatenate([xyz[:, :2], cc[:, :2]])
    lo, hi = allxy.min(0), allxy.max(0)
    span = (hi - lo).max() * 1.08
    lo = (lo + hi) / 2 - span / 2
    px = lambda p: (np.asarray(p) - lo) / span * size
    H = np.histogram2d(px(xyz[:, :2])[:, 1], px(xyz[:, :2])[:, 0], bins=size // 3, range=[[0, size], [0, size]])[0]
    H = np.log1p(H)
    H = (255 - 180 * H / max(H.max(), 1e-9)).astype(np.uint8)
    img = cv2.cvtColor(cv2.resize(H, (size, size), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)
    for b in plan.blocks:
        (x0, y0), (x1, y1) = b.bounds.min, b.bounds.max
        a = px([x0 if x0 is not None else lo[0], y0 if y0 is not None else lo[1]]).astype(int)
        c = px([x1 if x1 is not None else lo[0] + span, y1 if y1 is not None else lo[1] + span]).astype(int)
        cv2.rectangle(img, tuple(a), tuple(c), (40, 40, 40), 2)
        col = tuple(int(v) for v in PALETTE[b.id % len(PALETTE)][::-1])
        cv2.putText(
            img,
            f"block {b.id}: {len(b.core_cameras)} core / {len(b.cameras)} cams",
            (int(a[0]) + 6, int(a[1]) + 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            col,
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img,
            f"{b.core_anchors} core / {b.train_anchors} train anchors",
            (int(a[0]) + 6, int(a[1]) + 36),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            col,
            1,
            cv2.LINE_AA,
        )
    lab, assigned = extras["cam_label"], extras["assigned"]
    for i, p in enumerate(px(cc[:, :2]).astype(int)):
        col = tuple(int(v) for v in PALETTE[lab[i] % len(PALETTE)][::-1])
        cv2.circle(img, tuple(p), 5, col, -1, cv2.LINE_AA)
        for r in range(int(assigned[i].sum()) - 1):  # one ring per extra cell served
            cv2.circle(img, tuple(p), 8 + 3 * r, col, 1, cv2.LINE_AA)
    cv2.putText(
        img,
        "grey: anchor density; dots: cameras by core cell; rings: extra cells served",
        (8, size - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    ok = cv2.imwrite(str(path), img)
    if not ok:
        raise OSError(f"{path}: could not write the partition picture")
