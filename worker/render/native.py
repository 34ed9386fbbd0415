"""Builds (once, cached by source hash) and loads the native CPU rasterizer via ctypes.

Plain C++ with OpenMP and a C ABI: no torch headers, so it compiles in seconds with the
system g++ on a fresh machine and needs no CUDA. `python -m worker.render.native` prebuilds it."""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import logging
import os
import subprocess
import sys
from pathlib import Path

log = logging.getLogger(__name__)
SRC = Path(__file__).with_name("csrc") / "rasterize.cpp"
FLAGS = ["-O3", "-std=c++17", "-fPIC", "-shared", "-fopenmp", "-fno-math-errno"]
_lib = None


def cache_dir() -> Path:
    d = Path(os.environ.get("GIGA_CACHE_DIR", Path.home() / ".cache" / "giga-orchestrate"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def build() -> Path:
    cxx = os.environ.get("CXX", "g++")
    key = hashlib.sha256(SRC.read_bytes() + " ".join([cxx] + FLAGS).encode()).hexdigest()[:16]
    so = cache_dir() / f"giga_rasterize_{key}.so"
    if so.exists():
        return so
    with open(cache_dir() / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if so.exists():
            return so
        tmp = so.with_suffix(f".{os.getpid()}.tmp")
        cmd = [cxx, *FLAGS, str(SRC), "-o", str(tmp)]
        log.info("building native rasterizer: %s", " ".join(cmd))
        try:
            r = subprocess.run(cmd, capture_output=True, text=True)
        except FileNotFoundError:
            raise RuntimeError(
                f"no C++ compiler '{cxx}' found: install g++ (apt-get install g++) to build the CPU rasterizer"
            ) from None
        if r.returncode != 0:
            raise RuntimeError(f"building {SRC} failed:\n{r.stderr}")
        os.replace(tmp, so)
    return so


def lib() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        L = ctypes.CDLL(str(build()))
        P, I64, I32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
        for suf in ("f32", "f64"):
            getattr(L, f"giga_bin_{suf}").argtypes = [I64, P, P, P, I32, I32, I32, P, P, I64, I32]
            getattr(L, f"giga_bin_{suf}").restype = I64
            getattr(L, f"giga_fwd_{suf}").argtypes = [I64, I32, P, P, P, P, I32, I32, I32, P, P, P, P, P, P, I32]
            getattr(L, f"giga_bwd_{suf}").argtypes = [
                I64,
                I32,
                P,
                P,
                P,
                P,
                I32,
                I32,
                I32,
                P,
                P,
                P,
                P,
                P,
                P,
                P,
                P,
                P,
                P,
                I32,
            ]
        _lib = L
    return _lib


if __name__ == "__main__":
    print(f"native rasterizer: {build()}", file=sys.stderr)
