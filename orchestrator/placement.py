"""Where block actors run: one per GPU (or per `gpus_per_worker` of one) on a GPU cluster,
one per `cpus_per_worker` CPUs otherwise. Sized from what the Ray cluster has *after* waiting
for GPUs that are expected but have not joined yet (a fresh KubeRay cluster's head has none),
and never a silent CPU fallback for `train.device: cuda`."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from core.errors import InputError


class PlacementError(InputError):
    """The cluster cannot run the configured training; the message names the setting."""


@dataclass
class Placement:
    kind: str  # "gpu" or "cpu": which resource each actor reserves
    actors: int  # how many block actors run at once
    options: dict  # Ray actor resource options
    threads: int  # torch threads per actor

    def describe(self) -> str:
        per = ", ".join(f"{k}={v:g}" for k, v in self.options.items())
        return f"{self.actors} {self.kind.upper()} actor(s), each {per}, {self.threads} thread(s)"


def wait_for_gpus(
    cfg, resources: Callable[[], dict], log: Callable[[str], None], joined: bool, sleep=time.sleep, clock=time.monotonic
) -> dict:
    """Poll the cluster's resources until it has the GPUs the config expects: `expect_gpus`, or
    one GPU for `train.device: cuda`. Only a joined cluster waits (nothing joins a local one)."""
    cc, dev = cfg.cluster, cfg.train.device
    want = cc.expect_gpus if dev != "cpu" else 0
    if dev == "cuda":
        want = max(1, want)
    res = resources()
    if want == 0 or not joined or res.get("GPU", 0) >= want:
        return res
    deadline = clock() + cc.wait_for_gpus_s
    last_said = -math.inf
    while res.get("GPU", 0) < want and clock() < deadline:
        if clock() - last_said >= 30:
            log(
                f"waiting for GPUs: cluster has {res.get('GPU', 0):g} of {want} "
                f"(cluster.expect_gpus / train.device; up to {deadline - clock():.0f} s more, "
                "cluster.wait_for_gpus_s)"
            )
            last_said = clock()
        sleep(min(5.0, max(0.0, deadline - clock())))
        res = resources()
    return res


def plan_placement(cfg, resources: dict, n_blocks: int, node_cpus: Optional[list[float]] = None) -> Placement:
    """Actor count, resources and threads for `n_blocks` blocks on a cluster with `resources`
    (Ray's cluster_resources) and nodes with `node_cpus` CPUs each."""
    cc, dev = cfg.cluster, cfg.train.device
    gpus = float(resources.get("GPU", 0))
    if dev == "cuda" and gpus <= 0:
        raise PlacementError(
            "train.device: 'cuda' but the Ray cluster has no GPU "
            f"(resources: {resources.get('CPU', 0):g} CPU, 0 GPU); use train.device: auto or cpu, "
            "or set cluster.expect_gpus to wait for GPU nodes that are still joining"
        )
    if dev != "cpu" and gpus > 0:
        slots = int(math.floor(gpus / cc.gpus_per_worker + 1e-9))
        if slots == 0:
            raise PlacementError(f"cluster.gpus_per_worker: {cc.gpus_per_worker:g} but the cluster has {gpus:g} GPU(s)")
        n = max(1, min(slots, cc.workers or slots, n_blocks))
        return Placement("gpu", n, {"num_gpus": cc.gpus_per_worker, "num_cpus": cc.cpus_per_worker}, cc.cpus_per_worker)
    cpus = float(resources.get("CPU", 1))
    slots = max(1, int(cpus // cc.cpus_per_worker))
    n = max(1, min(slots, cc.workers or slots, n_blocks))
    per = cc.cpus_per_worker
    if node_cpus is not None and len(node_cpus) == 1 and n < slots:
        # one node and fewer actors than slots: the spare cores train too
        per = max(per, int(node_cpus[0] // n))
    return Placement("cpu", n, {"num_cpus": per}, per)
