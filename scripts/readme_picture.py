"""The README's picture: a held-out photo, the merged model's render of that view (from
RUN/eval/renders) and the fused mesh seen from the same camera (ray-cast, shaded by its normals),
side by side, as a JPEG.

    .venv/bin/python scripts/readme_picture.py runs/demo docs/images/demo_view.jpg --view img_0030.png"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def mesh_view(mesh_path: Path, cam, world=None) -> np.ndarray:
    """The mesh from camera `cam` (world frame), grey shaded by its normals; black where it misses."""
    import open3d as o3d

    from merger.tsdf import raycast_depth

    rs = o3d.t.geometry.RaycastingScene()
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if world is not None:  # a georeferenced mesh: back into the cameras' (SfM) frame
        mesh.transform(np.linalg.inv(world))
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    z, n = raycast_depth(rs, cam.K, cam.viewmat, cam.width, cam.height)
    light = np.array([0.6, -0.6, -0.5]) / np.linalg.norm([0.6, -0.6, -0.5])  # low, from the upper right
    shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)  # faces turned away stay grey, misses black
    return np.where(z[..., None] > 0, shade[..., None].repeat(3, -1), 0.0).astype(np.float32)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--view", help="held-out image name (default: the first)")
    ap.add_argument("--width", type=int, default=480, help="width of each panel")
    args = ap.parse_args(argv)
    from core.config import load_config
    from core.scene import scene_from_config
    from planner.plan import load_plan

    cfg = load_config(args.run / "config.yaml")
    scene = scene_from_config(cfg, tracks=False)
    held = scene.held_out(cfg.scene)
    names = [scene.cameras[i].name for i in held]
    i = held[names.index(args.view)] if args.view else held[0]
    cam = scene.cameras[i]
    render = cv2.imread(str(args.run / "eval" / "renders" / Path(cam.name).with_suffix(".png")))[:, :, ::-1]
    panels = [
        scene.image(i),
        render.astype(np.float32) / 255,
        mesh_view(args.run / "merged" / "mesh_clean.ply", cam, load_plan(args.run).world),
    ]
    h = round(cam.height * args.width / cam.width)
    row = np.concatenate([cv2.resize(p, (args.width, h), interpolation=cv2.INTER_AREA) for p in panels], 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), (row[:, :, ::-1] * 255 + 0.5).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {args.out}: {cam.name}")


if __name__ == "__main__":
    main()
