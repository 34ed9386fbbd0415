"""The rerun dashboard. Every process (driver, each block worker) logs into the same recording
id: each writes its own .rrd under RUN_DIR/rerun/ (and, when a live server runs, streams to it);
`finalize` merges them into RUN_DIR/run.rrd."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np

APP = "giga-orchestrate"
STATE_COLORS = {"queued": [150, 150, 150], "running": [240, 180, 30], "done": [40, 180, 80], "failed": [220, 40, 40]}


def recording_id(run_dir: Path) -> str:
    p = Path(run_dir) / "recording_id"
    if not p.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp")
        tmp.write_text(str(uuid.uuid4()))
        try:
            os.link(tmp, p)  # first writer wins
        except FileExistsError:
            pass
        tmp.unlink(missing_ok=True)
    return p.read_text().strip()


def rerun_bin() -> str:
    cand = Path(sys.executable).with_name("rerun")
    return str(cand) if cand.exists() else (shutil.which("rerun") or "rerun")


class Dashboard:
    def __init__(self, run_dir: Path, name: str, url: str | None = None):
        import rerun as rr

        self.rr = rr
        run_dir = Path(run_dir)
        (run_dir / "rerun").mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(APP, recording_id=recording_id(run_dir))
        self.path = run_dir / "rerun" / f"{name}-{os.getpid()}.rrd"
        sinks = [rr.FileSink(str(self.path))]
        url = url or os.environ.get("GIGA_RERUN_URL")
        if url:
            sinks.append(rr.GrpcSink(url))
        self.rec.set_sinks(*sinks)

    def scene(self, points_al, colors, views, names):
        rr = self.rr
        self.rec.log("world/sfm_points", rr.Points3D(points_al, colors=colors, radii=0.05), static=True)
        for v, n in zip(views, names):
            vm = v.viewmat.numpy().astype(np.float64)
            p = f"world/cameras/{Path(n).stem}"
            self.rec.log(
                p,
                rr.Transform3D(translation=vm[:3, 3], mat3x3=vm[:3, :3], relation=rr.TransformRelation.ChildFromParent),
                static=True,
            )
            self.rec.log(
                p,
                rr.Pinhole(
                    image_from_camera=v.K.numpy(),
                    width=v.width,
                    height=v.height,
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=1.0,
                ),
                static=True,
            )

    def cells(self, plan, states: dict, zrange):
        rr = self.rr
        centers, halves, cols, labels = [], [], [], []
        span = 1e3
        for b in plan.blocks:
            lo = [b.bounds.min[i] if b.bounds.min[i] is not None else -span for i in (0, 1)]
            hi = [b.bounds.max[i] if b.bounds.max[i] is not None else span for i in (0, 1)]
            lo = np.maximum(lo, zrange[0][:2])
            hi = np.minimum(hi, zrange[1][:2])
            centers.append([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (zrange[0][2] + zrange[1][2]) / 2])
            halves.append([(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, (zrange[1][2] - zrange[0][2]) / 2])
            st = states.get(b.id, "queued")
            cols.append(STATE_COLORS.get(st, [150, 150, 150]))
            labels.append(f"block {b.id}: {st}")
        self.rec.log("world/cells", rr.Boxes3D(centers=centers, half_sizes=halves, colors=cols, labels=labels))

    def camera_states(self, plan, centers_al, names, states: dict):
        """Camera centres coloured by the state of the block whose cell holds them."""
        owner = {n: b.id for b in plan.blocks for n in b.core_cameras}
        st = [states.get(owner.get(n), "queued") for n in names]
        self.rec.log(
            "world/camera_states",
            self.rr.Points3D(
                centers_al,
                colors=[STATE_COLORS.get(x, [150, 150, 150]) for x in st],
                radii=0.4,
                labels=[f"{Path(n).stem}: block {owner.get(n)} {x}" for n, x in zip(names, st)],
            ),
        )

    def progress(self, block: int, ev: dict):
        """One series per block under metrics/<name>/, so one plot compares all blocks."""
        rr = self.rr
        self.rec.set_time("iteration", sequence=int(ev["iteration"]))
        for k in ("loss", "psnr", "gaussians", "anchors"):
            if k in ev:
                self.rec.log(f"metrics/{k}/block_{block}", rr.Scalars(float(ev[k])))

    def blueprint(self, plan):
        """The layout a viewer opens with: the 3D scene, PSNR and loss plots with a series per
        block, the latest render of every block, the block table and the event log."""
        import rerun.blueprint as rrb

        renders = [rrb.Spatial2DView(name=f"block {b.id}", origin=f"blocks/{b.id}/render/color") for b in plan.blocks]
        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(name="scene: SfM points, cameras, cells, merged model", origin="world"),
                    rrb.Grid(*renders, name="latest render per block"),
                    row_shares=[3, 2],
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="training PSNR per block", origin="metrics/psnr"),
                    rrb.TimeSeriesView(name="loss per block", origin="metrics/loss"),
                    rrb.TextDocumentView(name="blocks", origin="status"),
                    rrb.TextLogView(name="events", origin="log"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )
        self.rec.send_blueprint(bp, make_active=True)

    def status(self, plan, prog: dict):
        """The terminal's block table, as a markdown document."""
        from .progress import _fmt

        cols = ("state", "iteration", "PSNR", "Gaussians", "it/s", "ETA")
        rows = ["| block | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
        for b in plan.blocks:
            f = _fmt(prog.get(b.id, {"state": "queued"}))
            rows.append(f"| {b.id} | " + " | ".join(f[c] or "-" for c in cols) + " |")
        self.rec.log("status", self.rr.TextDocument("\n".join(rows), media_type=self.rr.MediaType.MARKDOWN))

    def renders(self, block: int, iteration: int, color, depth, normal):
        rr = self.rr
        self.rec.set_time("iteration", sequence=int(iteration))
        self.rec.log(f"blocks/{block}/render/color", rr.Image((np.clip(color, 0, 1) * 255).astype(np.uint8)))
        self.rec.log(f"blocks/{block}/render/depth", rr.DepthImage(depth.astype(np.float32)))
        self.rec.log(f"blocks/{block}/render/normal", rr.Image(((np.clip(normal, -1, 1) + 1) * 127.5).astype(np.uint8)))

    def gaussians(self, means, colors):
        rr = self.rr
        self.rec.log(
            "world/merged/gaussians", rr.Points3D(means, colors=np.clip(colors, 0, 1), radii=0.03), static=True
        )

    def mesh(self, V, F, C):
        rr = self.rr
        self.rec.log(
            "world/merged/mesh", rr.Mesh3D(vertex_positions=V, triangle_indices=F, vertex_colors=C), static=True
        )

    def text(self, msg: str):
        self.rec.log("log", self.rr.TextLog(msg))

    def close(self):
        self.rec.flush()
        self.rec.disconnect()


def finalize(run_dir: Path) -> Path:
    """Merge every process's recording into RUN_DIR/run.rrd (atomically)."""
    run_dir = Path(run_dir)
    parts = sorted(str(p) for p in (run_dir / "rerun").glob("*.rrd"))
    out = run_dir / "run.rrd"
    tmp = run_dir / ".run.rrd.tmp"
    r = subprocess.run(
        [rerun_bin(), "rrd", "merge", "--continue-on-error", "-o", str(tmp), *parts], capture_output=True, text=True
    )
    if r.returncode != 0 or not tmp.exists():
        raise RuntimeError(f"rerun rrd merge failed: {r.stderr.strip()[-500:]}")
    os.replace(tmp, out)
    return out
