"""How tests/data/brighton_beach was made from the full-resolution flight in ../shared: every
image and the COLMAP model scaled by 1/2 (800x450 JPEGs; focal length, principal point and every
2D observation halved; the SIMPLE_RADIAL k is in normalised coordinates and stays; keypoints
without a 3D point are dropped). Written as a text model and, through pycolmap, as a binary one.
Each JPEG keeps its original's exposure (EXIF exposure time, f-number, ISO: `core.exposure`)
and GPS position (`core.gps`).

    .venv/bin/python scripts/make_test_data.py ../shared/data/brighton_beach tests/data/brighton_beach
    .venv/bin/python scripts/make_test_data.py ../shared/data/brighton_beach tests/data/brighton_beach --exif-only
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SCALE = 0.5


def copy_exif(src: Path, dst: Path) -> None:
    """Give the JPEG `dst` the EXIF exposure tags of `src` (time, f-number, ISO: `core.exposure`)
    and its GPS position (`core.gps`), as a segment after its JFIF header that replaces any EXIF
    it had: its pixels stay byte for byte what they were. Run on its own (`--exif-only`) it
    refreshes the copy's EXIF without encoding anything again."""
    from PIL import Image

    from core.exposure import EXIF_IFD, EXPOSURE_TIME, F_NUMBER, ISO
    from core.gps import GPS_IFD, insert_exif

    with Image.open(src) as im:
        ex = im.getexif()
        exposure, gps = ex.get_ifd(EXIF_IFD), ex.get_ifd(GPS_IFD)
    e = Image.Exif()
    e.get_ifd(EXIF_IFD).update({k: exposure[k] for k in (EXPOSURE_TIME, F_NUMBER, ISO) if k in exposure})
    e.get_ifd(GPS_IFD).update(dict(gps))
    dst.write_bytes(insert_exif(dst.read_bytes(), e))


def main(src: Path, dst: Path):
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    txt = dst / "sparse" / "0_txt"
    (dst / "images").mkdir(parents=True, exist_ok=True)
    txt.mkdir(parents=True, exist_ok=True)
    cams = []
    for cid, c in sorted(rec.cameras.items()):
        if c.model_name != "SIMPLE_RADIAL":
            raise SystemExit(f"expected SIMPLE_RADIAL, got {c.model_name}")
        f, cx, cy, k = (float(x) for x in c.params)
        w, h = round(c.width * SCALE), round(c.height * SCALE)
        cams.append(f"{cid} SIMPLE_RADIAL {w} {h} {f * SCALE!r} {cx * SCALE!r} {cy * SCALE!r} {k!r}")
    (txt / "cameras.txt").write_text("# Camera list\n" + "\n".join(cams) + "\n")
    lines = ["# Image list"]
    remap = {}  # (image, old point2D index) -> index among the observations kept
    for iid, im in sorted(rec.images.items()):
        kept = [i for i, p in enumerate(im.points2D) if p.has_point3D()]
        remap.update({(iid, old): new for new, old in enumerate(kept)})
        q = [float(x) for x in im.cam_from_world().rotation.quat]  # x, y, z, w
        t = [float(x) for x in im.cam_from_world().translation]
        lines.append(f"{iid} {q[3]!r} {q[0]!r} {q[1]!r} {q[2]!r} {t[0]!r} {t[1]!r} {t[2]!r} {im.camera_id} {im.name}")
        lines.append(
            " ".join(
                f"{float(p.xy[0]) * SCALE!r} {float(p.xy[1]) * SCALE!r} {p.point3D_id}"
                for p in (im.points2D[i] for i in kept)
            )
        )
        raw = cv2.imread(str(src / "images" / im.name), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        small = cv2.resize(
            raw, (round(raw.shape[1] * SCALE), round(raw.shape[0] * SCALE)), interpolation=cv2.INTER_AREA
        )
        cv2.imwrite(str(dst / "images" / im.name), small, [cv2.IMWRITE_JPEG_QUALITY, 90])
        copy_exif(src / "images" / im.name, dst / "images" / im.name)
    (txt / "images.txt").write_text("\n".join(lines) + "\n")
    pts = ["# 3D point list"]
    for pid, p in sorted(rec.points3D.items()):
        track = " ".join(f"{e.image_id} {remap[e.image_id, e.point2D_idx]}" for e in p.track.elements)
        x, y, z = (float(v) for v in p.xyz)
        pts.append(
            f"{pid} {x!r} {y!r} {z!r} {int(p.color[0])} {int(p.color[1])} {int(p.color[2])} {float(p.error)!r} {track}"
        )
    (txt / "points3D.txt").write_text("\n".join(pts) + "\n")
    binary = dst / "sparse" / "0"
    binary.mkdir(parents=True, exist_ok=True)
    pycolmap.Reconstruction(str(txt)).write_binary(str(binary))
    shutil.copy(src / "LICENSE", dst / "LICENSE")
    (dst / "README.md").write_text(
        "# Brighton Beach drone flight, reduced copy for the tests\n\n"
        "18 nadir photos from a DJI Phantom 3 (FC300S) over a park and parking lot, at 800x450 (half of\n"
        "the 1600x900 copy in the shared data folder beside the repository), with its COLMAP model scaled to match\n"
        "(`sparse/0` binary, `sparse/0_txt` text: 1 SIMPLE_RADIAL camera, 18 images, 3,390 points).\n"
        "Made by `scripts/make_test_data.py`.\n\n"
        'Images: OpenDroneMap sample dataset "drone_dataset_brighton_beach" by Piero Toffanin,\n'
        "BSD 2-Clause licence (see LICENSE).\n"
    )
    print(f"wrote {dst}: {len(rec.images)} images, {len(rec.points3D)} points")


if __name__ == "__main__":
    if "--exif-only" in sys.argv:
        a, b = (Path(x) for x in sys.argv[1:] if x != "--exif-only")
        for p in sorted((b / "images").glob("*.JPG")):
            copy_exif(a / "images" / p.name, p)
    else:
        main(Path(sys.argv[1]), Path(sys.argv[2]))
