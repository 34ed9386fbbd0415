"""SPZ v2, the Gaussian splat payload of glTF's KHR_gaussian_splatting_compression_spz_2 (the
form CesiumJS renders splat tiles from). No maintained Python package writes it, so it is packed
here with numpy and gzip, and the tests read it back with the decoder CesiumJS itself ships
(`@spz-loader/core`, Niantic's C++ reader compiled to WebAssembly).

The layout (Niantic's `load-spz.cc`, version 2), all of it gzip-compressed: a 16-byte header
(magic "NGSP", version, point count, SH degree, fractional bits, flags), then per attribute
for every point: positions as 24-bit fixed point (as many fractional bits as the farthest
position leaves, at most 20: 1/16 mm for a tile reaching 100 m), opacities as uint8 of the sigmoid, DC colour
as uint8 (scale 0.15 around 0.5), log-scales as uint8 in steps of 1/16 from -10, rotations as
the x, y, z of the unit quaternion with w >= 0 (uint8; of the four quaternions that give the
same Gaussian, the one with the largest w, `largest_w`), and the higher SH bands as uint8 in
steps of 1/128, colour channel innermost.

Coordinates are written as given: CesiumJS unpacks SPZ without a change of axes, so the caller
passes glTF's own frame (y up)."""

from __future__ import annotations

import gzip
import struct

import numpy as np

MAGIC = 0x5053474E
VERSION = 2
COLOR_SCALE = 0.15
MAX_BITS = 20  # fractional bits of the 24-bit positions: as many as the tile's extent leaves
MAX_ABS = float((1 << 23) - 1)  # with 0 fractional bits


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def largest_w(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions of the same Gaussians with the largest w, w >= 0. SPZ v2 stores x, y, z in
    8 bits and recomputes w, which loses degrees as w nears 0; but a Gaussian turned 180 degrees
    about one of its own axes is the same Gaussian (q times i, j or k: a signed permutation of
    q's components), so one of the four has |w| >= 1/2."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=1, keepdims=True).clip(1e-30)
    x, y, z, w = q.T
    cand = np.stack(
        [
            np.stack([x, y, z, w], -1),
            np.stack([w, z, -y, -x], -1),  # q * i
            np.stack([-z, w, x, -y], -1),  # q * j
            np.stack([y, -x, w, -z], -1),  # q * k
        ]
    )  # [4, N, 4] as x y z w
    pick = np.abs(cand[..., 3]).argmax(0)
    out = cand[pick, np.arange(len(q))]
    return out * np.where(out[:, 3:] < 0, -1.0, 1.0)


def pack(
    means: np.ndarray,
    quats_xyzw: np.ndarray,
    scales: np.ndarray,
    opacities: np.ndarray,
    sh: np.ndarray,
    antialiased: bool = False,
) -> bytes:
    """One SPZ blob. `means` [N,3] within +-MAX_ABS, `quats_xyzw` [N,4] (any norm), `scales`
    [N,3] linear, `opacities` [N] in 0..1, `sh` [N, (d+1)^2, 3] coefficients (band 0 first).
    `antialiased`: the flag for splats trained with Mip-Splatting's opacity compensation; ours
    render as classic 3DGS (a 0.3 px dilation, no compensation)."""
    means = np.asarray(means, np.float64)
    n = len(means)
    reach = float(np.abs(means).max()) if n else 0.0
    if not reach < MAX_ABS:
        raise ValueError(f"SPZ positions must lie within +-{MAX_ABS:g} of the tile's origin")
    bits = int(np.clip(np.floor(np.log2(MAX_ABS / max(reach, 1e-30))), 0, MAX_BITS))
    sh = np.asarray(sh, np.float64).reshape(n, -1, 3)
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    if (degree + 1) ** 2 != sh.shape[1] or not 0 <= degree <= 3:
        raise ValueError(f"SH with {sh.shape[1]} coefficients per channel is not of degree 0..3")
    fixed = np.rint(means * (1 << bits)).astype(np.int64) & 0xFFFFFF
    pos = np.stack([fixed & 0xFF, (fixed >> 8) & 0xFF, fixed >> 16], -1).astype(np.uint8)  # [N,3,3] LE
    alpha = _u8(np.clip(np.asarray(opacities, np.float64), 0, 1) * 255.0)
    color = _u8(sh[:, 0] * (COLOR_SCALE * 255.0) + 0.5 * 255.0)
    logs = np.log(np.clip(np.asarray(scales, np.float64), 1e-30, None))
    scale = _u8((logs + 10.0) * 16.0)
    q = largest_w(np.asarray(quats_xyzw, np.float64))
    rot = _u8(q[:, :3] * 127.5 + 127.5)
    rest = _u8(sh[:, 1:] * 128.0 + 128.0)  # [N, B-1, 3]: channel innermost
    flags = 1 if antialiased else 0
    header = struct.pack("<IIIBBBB", MAGIC, VERSION, n, degree, bits, flags, 0)
    body = b"".join(a.tobytes() for a in (pos, alpha, color, scale, rot, rest))
    return gzip.compress(header + body, compresslevel=6, mtime=0)


def unpack(blob: bytes) -> dict:
    """The inverse of `pack` (for tests and tools; CesiumJS has its own)."""
    raw = gzip.decompress(blob)
    magic, version, n, degree, fb, flags, _ = struct.unpack("<IIIBBBB", raw[:16])
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not an SPZ v2 blob (magic {magic:#x}, version {version})")
    a = np.frombuffer(raw, np.uint8, offset=16)
    B = (degree + 1) ** 2
    sizes = [9 * n, n, 3 * n, 3 * n, 3 * n, 3 * (B - 1) * n]
    parts = np.split(a, np.cumsum(sizes)[:-1])
    p = parts[0].reshape(n, 3, 3).astype(np.int64)
    fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    xyz = parts[4].reshape(n, 3) / 127.5 - 1.0
    w = np.sqrt(np.clip(1.0 - (xyz**2).sum(1), 0.0, None))
    dc = (parts[2].reshape(n, 1, 3) / 255.0 - 0.5) / COLOR_SCALE
    rest = (parts[5].reshape(n, B - 1, 3).astype(np.float64) - 128.0) / 128.0
    return {
        "means": fixed / float(1 << fb),
        "opacities": parts[1] / 255.0,
        "sh": np.concatenate([dc, rest], 1),
        "scales": np.exp(parts[3].reshape(n, 3) / 16.0 - 10.0),
        "quats_xyzw": np.c_[xyz, w],
        "antialiased": bool(flags & 1),
    }
