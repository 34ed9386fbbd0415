"""COLMAP's binary model (cameras.bin, images.bin, points3D.bin) read and written with numpy.

pycolmap's objects cost a Python call per observation: loading a survey of 1M points and 5M
observations through them takes minutes and gigabytes. These functions read the files straight
into flat arrays (the layout the scene model keeps) and write them from flat arrays, in seconds.
The format is COLMAP's own (src/colmap/scene/reconstruction_io_binary.cc); tests check it against
pycolmap both ways."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# COLMAP camera model ids and their number of parameters
MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
MODEL_IDS = {name: (i, n) for i, (name, n) in MODELS.items()}


@dataclass
class BinCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class BinImage:
    image_id: int
    name: str
    camera_id: int
    qvec: np.ndarray  # w, x, y, z (cam_from_world)
    tvec: np.ndarray
    xy: np.ndarray  # [n,2] float64 keypoints
    point3D_ids: np.ndarray  # [n] int64, -1 = none


@dataclass
class BinPoints:
    ids: np.ndarray  # [P] uint64
    xyz: np.ndarray  # [P,3] float64
    rgb: np.ndarray  # [P,3] uint8
    error: np.ndarray  # [P] float64
    track_offsets: np.ndarray  # [P+1] int64 (CSR)
    track_image: np.ndarray  # [T] uint32 image ids
    track_point2D: np.ndarray  # [T] uint32 keypoint index in that image


class ColmapFormatError(ValueError):
    """A binary model file that is not what COLMAP writes; the message names the file."""


def _records(path: Path, data: bytes, read_one, what: str) -> list:
    """`read_one(data, off) -> (record, next_off)` for each of the file's records; a file cut short,
    or longer than its records (trailing bytes), is an error naming the file and the record."""
    try:
        (n,), off = struct.unpack_from("<Q", data, 0), 8
    except struct.error:
        raise ColmapFormatError(f"{path.name}: {len(data)} bytes, too short for the {what} count") from None
    out = []
    for i in range(n):
        try:
            rec, off = read_one(data, off)
        except (struct.error, ValueError, IndexError) as e:
            if isinstance(e, ColmapFormatError):
                raise
            raise ColmapFormatError(f"{path.name}: truncated in {what} {i + 1} of {n} (at byte {off})") from None
        out.append(rec)
    if off != len(data):
        raise ColmapFormatError(f"{path.name}: {len(data) - off} bytes after the last of its {n} {what}s")
    return out


def _unique(path: Path, ids, what: str) -> None:
    u, c = np.unique(np.asarray(ids), return_counts=True)
    if (c > 1).any():
        raise ColmapFormatError(f"{path.name}: {what} {u[c > 1][0]} appears {c[c > 1][0]} times")


def _camera(data: bytes, off: int):
    cid, mid, w, h = struct.unpack_from("<iiQQ", data, off)
    if mid not in MODELS:
        raise ColmapFormatError(f"camera {cid}: unknown camera model id {mid} (COLMAP's are 0-{max(MODELS)})")
    name, k = MODELS[mid]
    if len(data) < off + 24 + 8 * k:
        raise ValueError("short")
    params = np.frombuffer(data, "<f8", k, off + 24).copy()
    return BinCamera(cid, name, int(w), int(h), params), off + 24 + 8 * k


def read_cameras(path: Path) -> dict[int, BinCamera]:
    path = Path(path)
    try:
        cams = _records(path, path.read_bytes(), _camera, "camera")
    except ColmapFormatError as e:
        raise ColmapFormatError(str(e) if str(e).startswith(path.name) else f"{path.name}: {e}") from None
    _unique(path, [c.camera_id for c in cams], "camera id")
    return {c.camera_id: c for c in cams}


_P2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


def _image(data: bytes, off: int):
    iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<I7dI", data, off)
    off += 64
    end = data.index(b"\0", off)
    name = data[off:end].decode("utf-8")
    off = end + 1
    (k,) = struct.unpack_from("<Q", data, off)
    off += 8
    p = np.frombuffer(data, _P2D, k, off)
    off += 24 * k
    xy = np.stack([p["x"], p["y"]], 1)
    return BinImage(iid, name, cid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), xy, p["id"].copy()), off


def read_images(path: Path) -> list[BinImage]:
    path = Path(path)
    out = _records(path, path.read_bytes(), _image, "image")
    _unique(path, [im.image_id for im in out], "image id")
    names = sorted(im.name for im in out)
    dup = next((a for a, b in zip(names, names[1:]) if a == b), None)
    if dup is not None:
        raise ColmapFormatError(f"{path.name}: image name {dup!r} appears more than once")
    return out


_PT_HEAD = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("err", "<f8"), ("n", "<u8")])


def read_points3D(path: Path, chunk: int = 200_000) -> BinPoints:
    """Variable-length records: one cheap pass finds the offsets, then numpy gathers the fields."""
    data = Path(path).read_bytes()
    if len(data) < 8:
        raise ColmapFormatError(f"{Path(path).name}: {len(data)} bytes, too short for the point count")
    (n,) = struct.unpack_from("<Q", data, 0)
    if 8 + 51 * n > len(data):
        raise ColmapFormatError(f"{Path(path).name}: truncated (room for fewer than its {n} points)")
    offs = np.empty(n, np.int64)
    lens = np.empty(n, np.int64)
    unpack = struct.Struct("<Q").unpack_from
    off = 8
    try:
        for i in range(n):  # ~0.5 us per point
            offs[i] = off
            (L,) = unpack(data, off + 43)
            lens[i] = L
            off += 51 + 8 * L
    except struct.error:
        raise ColmapFormatError(f"{Path(path).name}: truncated in point {i + 1} of {n} (at byte {off})") from None
    if off != len(data):
        what = "truncated" if off > len(data) else f"{len(data) - off} bytes after the last of its {n} points"
        raise ColmapFormatError(f"{Path(path).name}: {what}")
    buf = np.frombuffer(data, np.uint8)
    ids = np.empty(n, np.uint64)
    xyz = np.empty((n, 3))
    rgb = np.empty((n, 3), np.uint8)
    err = np.empty(n)
    T = int(lens.sum())
    track_offsets = np.zeros(n + 1, np.int64)
    np.cumsum(lens, out=track_offsets[1:])
    tr = np.empty((T, 2), np.uint32)
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        head = buf[offs[a:b, None] + np.arange(51)].copy().view(_PT_HEAD)[:, 0]
        ids[a:b], xyz[a:b], rgb[a:b], err[a:b] = head["id"], head["xyz"], head["rgb"], head["err"]
        t0, t1 = track_offsets[a], track_offsets[b]
        start = np.repeat(offs[a:b] + 51, lens[a:b])
        within = np.arange(t1 - t0) - np.repeat(track_offsets[a:b] - t0, lens[a:b])
        pos = start + 8 * within
        tr[t0:t1] = buf[pos[:, None] + np.arange(8)].copy().view("<u4")
    _unique(Path(path), ids, "point id")
    if n and np.any(ids[1:] < ids[:-1]):  # by point id, as COLMAP and pycolmap iterate them
        order = np.argsort(ids, kind="stable")
        new_lens = lens[order]
        new_offs = np.zeros(n + 1, np.int64)
        np.cumsum(new_lens, out=new_offs[1:])
        gather = np.repeat(track_offsets[:-1][order] - new_offs[:-1], new_lens) + np.arange(T)
        ids, xyz, rgb, err, tr = ids[order], xyz[order], rgb[order], err[order], tr[gather]
        track_offsets = new_offs
    return BinPoints(ids, xyz, rgb, err, track_offsets, tr[:, 0].copy(), tr[:, 1].copy())


def write_cameras(path: Path, cams: list[BinCamera]) -> None:
    parts = [struct.pack("<Q", len(cams))]
    for c in cams:
        mid, k = MODEL_IDS[c.model]
        assert len(c.params) == k, f"{c.model} takes {k} parameters"
        parts.append(struct.pack("<iiQQ", c.camera_id, mid, c.width, c.height) + np.asarray(c.params, "<f8").tobytes())
    Path(path).write_bytes(b"".join(parts))


def write_images(path: Path, images: list[BinImage]) -> None:
    parts = [struct.pack("<Q", len(images))]
    for im in images:
        p = np.empty(len(im.xy), _P2D)
        p["x"], p["y"], p["id"] = im.xy[:, 0], im.xy[:, 1], im.point3D_ids
        parts.append(
            struct.pack("<I7dI", im.image_id, *im.qvec, *im.tvec, im.camera_id)
            + im.name.encode("utf-8")
            + b"\0"
            + struct.pack("<Q", len(p))
            + p.tobytes()
        )
    Path(path).write_bytes(b"".join(parts))


def write_points3D(path: Path, pts: BinPoints) -> None:
    """Records grouped by track length, each group one packed numpy array (the order of points
    in the file carries no meaning)."""
    lens = np.diff(pts.track_offsets)
    parts = [struct.pack("<Q", len(lens))]
    for L in np.unique(lens):
        sel = np.nonzero(lens == L)[0]
        dt = np.dtype(
            [
                ("id", "<u8"),
                ("xyz", "<f8", 3),
                ("rgb", "u1", 3),
                ("err", "<f8"),
                ("n", "<u8"),
                ("track", "<u4", (int(L), 2)),
            ]
        )
        rec = np.empty(len(sel), dt)
        rec["id"], rec["xyz"], rec["rgb"], rec["err"], rec["n"] = (
            pts.ids[sel],
            pts.xyz[sel],
            pts.rgb[sel],
            pts.error[sel],
            L,
        )
        idx = pts.track_offsets[sel, None] + np.arange(int(L))
        rec["track"][..., 0], rec["track"][..., 1] = pts.track_image[idx], pts.track_point2D[idx]
        parts.append(rec.tobytes())
    Path(path).write_bytes(b"".join(parts))


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q
