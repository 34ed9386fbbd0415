"""Standard 3D Gaussian Splatting PLY (x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2
rot_0..3), as the common splat viewers read it: opacity as a logit, scales as logs, rotation as
a (w, x, y, z) quaternion, colour as SH coefficients of degree 0..3 (the number of f_rest
properties, 3 * ((d+1)^2 - 1), tells a viewer the degree), in the input's world frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .sh import C0 as SH_C0


def fields(n_rest: int) -> list[str]:
    """Property names in the order of 3DGS's own PLY: f_rest holds the higher SH coefficients
    channel by channel (all of red, then green, then blue), as its loader reshapes them."""
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(n_rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """[N,3,3] -> [N,4] (w,x,y,z). Vectorised Shepperd: each row takes the branch whose pivot
    (trace or largest diagonal element) is largest, so no division is ill-conditioned."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack(
        [
            [1 + tr, R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
            [R[:, 2, 1] - R[:, 1, 2], 1 + m00 - m11 - m22, R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0]],
            [R[:, 0, 2] - R[:, 2, 0], R[:, 0, 1] + R[:, 1, 0], 1 + m11 - m00 - m22, R[:, 1, 2] + R[:, 2, 1]],
            [R[:, 1, 0] - R[:, 0, 1], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1], 1 + m22 - m00 - m11],
        ]
    )  # [4 branches, 4 components, N]
    pick = np.argmax(np.stack([tr, m00, m11, m22]), 0)
    q = cand[pick, :, np.arange(len(R))]  # [N,4], proportional to the quaternion
    q = q / np.linalg.norm(q, axis=1, keepdims=True).clip(1e-300)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)  # w >= 0 (q and -q are the same rotation)


def to_world(g: dict, M: np.ndarray) -> dict:
    """Gaussians (tensors or arrays) through the 4x4 similarity `M` (the model's frame to the
    outputs': `Plan.out_from_aligned`): means moved, rotations turned, scales scaled; SH stay
    (fitted on the outputs' directions already, merger/export.py)."""
    from core.similarity import decompose
    from worker.render import quat_to_rotmat

    s, R, t = decompose(M)
    import torch

    host = lambda x: (x.detach().cpu() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))).double()
    means = host(g["means"]).numpy() @ (s * R).T + t
    Rg = R @ quat_to_rotmat(host(g["quats"])).numpy()
    out = {
        "means": means,
        "quats": _rotmat_to_quat(Rg),
        "scales": host(g["scales"]).numpy() * s,
        "opacities": host(g["opacities"]).numpy(),
    }
    if "sh" in g:
        out["sh"] = host(g["sh"]).numpy()
    else:
        out["colors"] = host(g["colors"]).numpy()
    if "background" in g:
        out["background"] = g["background"]
    return out


def ply_rows(g: dict) -> np.ndarray:
    """[N, fields] float32 rows of the PLY for `g`: means, quats, scales, opacities and either `sh`
    [N, B, 3] or `colors` [N, 3] (DC only)."""
    n = len(g["means"])
    sh = g["sh"] if "sh" in g else ((np.asarray(g["colors"]) - 0.5) / SH_C0)[:, None, :]
    n_rest = 3 * (sh.shape[1] - 1)
    arr = np.zeros((n, len(fields(n_rest))), np.float32)
    arr[:, 0:3] = g["means"]
    arr[:, 6:9] = sh[:, 0]
    arr[:, 9 : 9 + n_rest] = np.transpose(sh[:, 1:], (0, 2, 1)).reshape(n, n_rest)  # channel-major
    op = np.clip(g["opacities"], 1e-6, 1 - 1e-6)
    arr[:, 9 + n_rest] = np.log(op / (1 - op))
    arr[:, 10 + n_rest : 13 + n_rest] = np.log(np.maximum(g["scales"], 1e-12))
    arr[:, 13 + n_rest : 17 + n_rest] = g["quats"]
    return arr


def ply_header(n: int, n_rest: int, background=None) -> bytes:
    """The header of `n` Gaussians with `n_rest` f_rest properties; a `background` (RGB 0-1) goes
    into a comment that PLY readers skip, so a user can set a viewer's background to what the
    eval renders over."""
    header = "ply\nformat binary_little_endian 1.0\n"
    if background is not None:
        header += "comment background %s (RGB 0-1 behind the model, giga-orchestrate)\n" % " ".join(
            f"{float(x):.4f}" for x in background
        )
    header += "element vertex %d\n" % n
    return (header + "".join(f"property float {f}\n" for f in fields(n_rest)) + "end_header\n").encode()


def write_ply(path: Path, g: dict, durable: bool = False) -> int:
    """`g` (as `ply_rows` takes it) with an optional `background` as one PLY, atomically."""
    from core.atomic import write_bytes

    arr = ply_rows(g)
    header = ply_header(len(arr), arr.shape[1] - 17, g.get("background"))
    # atomic either way; not fsynced by default, as it is written inside an atomic_dir that is
    write_bytes(path, [header, np.ascontiguousarray(arr, "<f4")], durable=durable)
    return len(arr)


def write_ply_parts(path: Path, parts, n_rest: int, background=None, durable: bool = False) -> int:
    """One PLY of the Gaussians of `parts` (an iterable of `ply_rows` arrays, [n, 17 + n_rest]),
    which are never all in memory: the rows go to an unnamed scratch file beside `path` as they
    come, and the header (which needs their count) and the rows into the file, atomically."""
    import os
    import tempfile

    from core.atomic import atomic_path, write_all

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with tempfile.TemporaryFile(dir=path.parent) as spool:  # gone with the process, whatever happens
        for rows in parts:
            if rows.shape[1] != 17 + n_rest:
                raise ValueError(f"{path}: a part has {rows.shape[1] - 17} f_rest properties, not {n_rest}")
            write_all(spool.fileno(), np.ascontiguousarray(rows, "<f4"))
            n += len(rows)
        os.lseek(spool.fileno(), 0, os.SEEK_SET)
        with atomic_path(path, durable) as tmp:  # fsynced there when durable
            fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
            try:
                write_all(fd, ply_header(n, n_rest, background))
                while buf := os.read(spool.fileno(), 16 << 20):
                    write_all(fd, buf)
            finally:
                os.close(fd)
    return n


def read_ply(path: Path, max_points: int | None = None) -> dict:
    """Our PLY layout back as arrays. `max_points`: every k-th Gaussian, read through a memory
    map (a 3 GB export shown in the dashboard costs what it shows, not its size)."""
    with open(path, "rb") as f:
        head = b""
        while not head.endswith(b"end_header\n"):
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: not a PLY file")
            head += line
    lines = head.decode().splitlines()
    bg = next((l.split()[2:5] for l in lines if l.startswith("comment background ")), None)
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    props = [l.split()[-1] for l in lines if l.startswith("property")]
    arr = np.memmap(path, dtype="<f4", mode="r", offset=len(head), shape=(n, len(props)))
    if max_points is not None and n > max_points:
        arr = arr[:: -(-n // max_points)]
    arr = np.array(arr)
    col = {p: arr[:, i] for i, p in enumerate(props)}
    st = lambda *k: np.stack([col[x] for x in k], -1).astype(np.float64)
    n_rest = sum(p.startswith("f_rest_") for p in props)
    dc = st("f_dc_0", "f_dc_1", "f_dc_2")
    rest = (
        st(*[f"f_rest_{i}" for i in range(n_rest)]).reshape(len(dc), 3, n_rest // 3)
        if n_rest
        else np.zeros((len(dc), 3, 0))
    )
    return {
        "means": st("x", "y", "z"),
        "colors": dc * SH_C0 + 0.5,
        "sh": np.concatenate([dc[:, None, :], np.transpose(rest, (0, 2, 1))], 1),
        "opacities": 1 / (1 + np.exp(-col["opacity"].astype(np.float64))),
        "scales": np.exp(st("scale_0", "scale_1", "scale_2")),
        "quats": st("rot_0", "rot_1", "rot_2", "rot_3"),
        "background": None if bg is None else np.array([float(x) for x in bg]),
    }
