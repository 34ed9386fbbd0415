"""The merge's last step, the fused tiles to mesh.ply and mesh_clean.ply, the way the driver did it
before (every tile loaded, welded, moved, given normals, written, cleaned and written again, all
in memory: `whole`) and as it does now (`merger.meshfile.write_tile_mesh`, one tile at a time:
`tiles`). Both start from the same tiles on disk (exact depth frames of the demo's ground-truth
mesh fused at `--voxel` into a `merger.tsdf.TileStore`), each in its own process, so the peak RSS
(the kernel's VmHWM) measures the mesh step alone.

    .venv/bin/python -m bench.mesh_write                 # 5 cm voxel: about 2M triangles
    .venv/bin/python -m bench.mesh_write --voxel 0.04 --results bench/results/mesh_write.jsonl

One JSON line per mode (seconds, peak RSS, triangles), then one comparing the two files."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def fuse_to_store(out: Path, voxel: float) -> None:
    """The demo's ground-truth frames fused into the store under `out` (once)."""
    from bench.tsdf_budget import frames
    from merger.tsdf import TileStore, fuse_stream

    if (out / "tiles" / "done").is_file():
        return
    fr = frames()
    store = TileStore(out / "tiles", f"bench-{voxel}")
    fuse_stream(lambda i: fr[i], len(fr), voxel, 4 * voxel, 1500, 200.0, store=store)
    (out / "tiles" / "done").write_text("")


def parts_of(out: Path, voxel: float):
    from merger.tsdf import TileParts, TileStore

    store = TileStore(out / "tiles", f"bench-{voxel}")
    _, tiles, _, _ = store.layout()
    return TileParts(tiles, voxel, store=store)


def run_mode(name: str, out: Path, voxel: float) -> dict:
    import numpy as np

    from core.memory import peak_rss_mb

    parts = parts_of(out, voxel)
    T = np.eye(4)
    T[:3, 3] = [1000.0, 2000.0, 50.0]  # an outputs' frame apart from the aligned one
    t0 = time.perf_counter()
    if name == "whole":
        from merger.mesh import write_mesh
        from merger.tsdf import clean

        mesh = parts.weld()
        mesh.transform(T)
        mesh.compute_vertex_normals()
        write_mesh(out / "whole.ply", mesh)
        cm = clean(mesh, 0.01)
        write_mesh(out / "whole_clean.ply", cm)
        n, nc = len(mesh.triangles), len(cm.triangles)
    else:
        from merger.meshfile import write_tile_mesh

        c = write_tile_mesh(parts, T, out / "tiles.ply", out / "tiles_clean.ply", 0.01)
        n, nc = c["triangles"], c["clean_triangles"]
    return {
        "bench": "mesh_write",
        "mode": name,
        "voxel": voxel,
        "tiles": len(parts.boxes),
        "triangles": n,
        "clean_triangles": nc,
        "seconds": round(time.perf_counter() - t0, 1),
        "peak_rss_mb": round(peak_rss_mb()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--out", type=Path, default=Path("/tmp/giga_mesh_write"))
    ap.add_argument("--results", type=Path, default=None, help="append the JSON lines to this file")
    ap.add_argument("--mode", choices=("whole", "tiles"), help=argparse.SUPPRESS)  # one mode, in this process
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.mode:
        print(json.dumps(run_mode(a.mode, a.out, a.voxel)))
        return
    subprocess.run(
        [
            PY,
            "-c",
            f"from bench.mesh_write import fuse_to_store as f; from pathlib import Path; f(Path({str(a.out)!r}), {a.voxel})",
        ],
        cwd=ROOT,
        check=True,
    )
    rows = []
    for mode in ("whole", "tiles"):
        p = subprocess.run(
            [PY, "-m", "bench.mesh_write", "--mode", mode, "--voxel", str(a.voxel), "--out", str(a.out)],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        if p.returncode:
            sys.exit(f"{mode}: failed\n{p.stderr[-2000:]}")
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    import open3d as o3d

    same = {}
    for a_, b_ in (("whole.ply", "tiles.ply"), ("whole_clean.ply", "tiles_clean.ply")):
        m1, m2 = (o3d.io.read_triangle_mesh(str(a.out / f)) for f in (a_, b_))
        same[b_] = {
            "vertices": [len(m1.vertices), len(m2.vertices)],
            "triangles": [len(m1.triangles), len(m2.triangles)],
            "bounds_diff": float(abs(m1.get_max_bound() - m2.get_max_bound()).max()),
        }
    rows.append({"bench": "mesh_write", "compare": same})
    print(json.dumps(rows[-1]))
    if a.results:
        with open(a.results, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
