"""The Ray actor that trains blocks. Its state is all on disk: a restarted actor re-reads the
config and the scene and `train_block` resumes from the block's last checkpoint."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

from core.atomic import write_json
from worker.device import DeviceError, describe

from .signals import stop_poller


def actor_device(setting: str, gpu_ids: list[str], cuda_available: bool):
    """The device an actor trains on. Ray sets CUDA_VISIBLE_DEVICES to the actor's GPUs, so a
    GPU actor's device is cuda:0. A GPU slot without CUDA in torch (Ray's logical GPUs, a CPU
    build of torch) trains on the CPU under `auto` and is an error under `cuda`; the journal
    records the device actually used."""
    import torch

    if setting != "cpu" and gpu_ids and cuda_available:
        return torch.device("cuda", 0)
    if setting == "cuda":
        raise DeviceError(
            f"train.device: 'cuda' but this actor (GPU ids {gpu_ids or 'none'}) has no usable CUDA device in torch"
        )
    return torch.device("cpu")


class BlockWorker:
    def __init__(self, config_path: str, run_dir: str, threads: int):
        import torch

        self.config_path, self.run_dir, self.threads = config_path, Path(run_dir), threads
        torch.set_num_threads(max(1, threads))
        self._cfg = self._scene = None

    def _load(self):
        if self._cfg is None:
            from core.config import load_config
            from core.scene import scene_from_config

            self._cfg = load_config(self.config_path)
            self._cfg.output = self.run_dir
            self._scene = scene_from_config(self._cfg, check_images=False, tracks=False)  # once per actor
        return self._cfg, self._scene

    def _attempt(self, folder: Path) -> int:
        """This attempt's number within the run (the driver clears the count when it queues a block)."""
        attempts = folder / "attempts"
        n = int(attempts.read_text()) + 1 if attempts.exists() else 1
        attempts.write_text(str(n))
        return n

    def _where(self, block_id: int, dev, gpu_ids: list[str], n: int) -> dict:
        """Where this attempt runs, for the journal: node, host, device, GPU ids, threads."""
        import ray
        import torch

        return {
            "block": block_id,
            "node_id": ray.get_runtime_context().get_node_id(),
            "host": socket.gethostname(),
            "device": describe(dev),
            "gpu_ids": gpu_ids,
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
            "attempt": n,
            "threads": torch.get_num_threads(),
        }

    def _reporter(self, block_id: int, folder: Path, journal, dash, where: dict):
        """The trainer's progress callback: renders to the dashboard, progress to progress.json
        (what the live table reads) and the dashboard, every event to the journal."""

        def progress(ev: dict):
            if ev["event"] == "render":
                dash.renders(block_id, ev["iteration"], ev["color"], ev["depth"], ev["normal"])
                return
            if ev["event"] == "guard_trip":  # the event log of the dashboard shows every trip
                back = f"; back to iteration {ev['restored_to']}" if "restored_to" in ev else ""
                dash.text(f"block {block_id}: {ev['guard']} guard at iteration {ev['iteration']}: {ev['detail']}{back}")
            if ev["event"] == "progress":
                extra = {"pid": os.getpid(), "host": where["host"], "attempt": where["attempt"], "time": time.time()}
                write_json(folder / "progress.json", {**ev, **extra}, durable=False)
                dash.progress(block_id, ev)
            journal.log(ev["event"], **{k: v for k, v in ev.items() if k != "event"}, block=block_id)

        return progress

    def train(self, block_id: int) -> dict:
        import ray
        import torch

        from core.memory import peak_rss_mb
        from orchestrator.dashboard import Dashboard
        from orchestrator.journal import Journal
        from worker.checkpoint import peek_iteration
        from worker.train import train_block

        cfg, scene = self._load()
        folder = self.run_dir / "blocks" / str(block_id)
        folder.mkdir(parents=True, exist_ok=True)
        n = self._attempt(folder)
        ckpt_iter = peek_iteration(folder)
        journal = Journal.open_new(folder)
        gpu_ids = [str(g) for g in ray.get_gpu_ids()]
        try:
            dev = actor_device(cfg.train.device, gpu_ids, torch.cuda.is_available())
        except DeviceError as e:
            journal.log("failed", block=block_id, error=str(e), attempt=n)
            journal.close()
            raise
        where = self._where(block_id, dev, gpu_ids, n)
        journal.log("retried" if n > 1 else "started", **where, resumed_from=ckpt_iter)
        dash = Dashboard(self.run_dir, f"block-{block_id}")
        t0 = time.time()
        progress = self._reporter(block_id, folder, journal, dash, where)
        try:
            stop = stop_poller(self.run_dir)
            result = train_block(
                self.run_dir / "plan", block_id, scene, cfg, folder, progress=progress, device=dev, should_stop=stop
            )
        except Exception as e:
            journal.log("failed", block=block_id, error=f"{type(e).__name__}: {e}", attempt=n)
            raise
        finally:
            dash.close()
        host = {"host": where["host"]}
        if result.get("interrupted"):
            journal.log("interrupted", block=block_id, iteration=result["stopped_at"], attempt=n)
            journal.close()
            return {**result, **host, "attempt": n}
        c = scene.cache
        mem = {
            "peak_rss_mb": peak_rss_mb(),
            "pid": os.getpid(),
            "cache": {"hits": c.hits, "misses": c.misses, "bytes": c.nbytes, "budget": c.budget},
        }
        host["node_id"] = where["node_id"]
        done = {"seconds": time.time() - t0, "test_psnr": result.get("test_psnr"), "attempt": n, **host}
        journal.log("done", block=block_id, **mem, **done)
        journal.close()
        return {**result, **mem, **host, "attempt": n}
