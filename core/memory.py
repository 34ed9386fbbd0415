"""Peak memory of this process, as the kernel counts it (VmHWM), for benchmarks and journals.
`reset_peak` lets one process report a peak per stage (Linux `clear_refs`; elsewhere a no-op)."""

from __future__ import annotations

import resource
import sys


def _status_mb(field: str):
    """A memory line of /proc/self/status in MB (None where there is no /proc)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def peak_rss_mb() -> float:
    v = _status_mb("VmHWM")
    if v is not None:
        return v
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024


def rss_mb() -> float:
    v = _status_mb("VmRSS")
    return v if v is not None else peak_rss_mb()


def reset_peak() -> bool:
    """Start a new peak from the current RSS (True where the kernel supports it)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False
