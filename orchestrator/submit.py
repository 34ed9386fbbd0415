"""Submit a run as a Ray job. Shared-storage assumption: every node sees the repository, the
config, the images and the run folder at the same paths (a shared volume), because the job's
entrypoint and all block workers read and write those paths directly."""

from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


async def _follow(client, job: str) -> None:
    """Stream the job's log as it grows (Ray sends only the new lines); ends with the job."""
    async for chunk in client.tail_job_logs(job):
        sys.stdout.write(chunk)
        sys.stdout.flush()


def submit_job(
    config: Path,
    address: str,
    wait: bool = True,
    python: str | None = None,
    timeout: float | None = None,
    log_every_s: float = 30.0,
    overrides=(),
) -> int:
    from ray.job_submission import JobStatus, JobSubmissionClient

    os.environ.setdefault("RAY_AUTH_MODE", "token")
    client = JobSubmissionClient(address)
    py = python or sys.executable
    import shlex

    # no --quiet: without a terminal `run` prints one line per block every `log_every_s`
    entry = " ".join(
        [
            shlex.quote(py),
            "-m",
            "orchestrator.cli",
            "run",
            shlex.quote(str(Path(config).resolve())),
            "--log-every-s",
            str(log_every_s),
        ]
        + [f"--set {shlex.quote(o)}" for o in overrides]
    )
    for attempt in range(60):  # a freshly started head needs a few seconds for its job agent
        try:
            job = client.submit_job(
                entrypoint=entry, runtime_env={"env_vars": {"RAY_AUTH_MODE": "token", "PYTHONPATH": str(REPO)}}
            )
            break
        except RuntimeError as e:
            if "No available agent" not in str(e) or attempt == 59:
                raise
            time.sleep(1.0)
    print(job, flush=True)
    if not wait:
        return 0
    try:
        asyncio.run(asyncio.wait_for(_follow(client, job), timeout))
    except asyncio.TimeoutError:
        st = client.get_job_status(job)
        print(f"job {job}: still {st.value} after {timeout:.0f} s", flush=True)
        return 3
    while True:  # the log ends a moment before the status is final
        st = client.get_job_status(job)
        if st in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED):
            print(f"job {job}: {st.value}", flush=True)
            return 0 if st == JobStatus.SUCCEEDED else 1
        time.sleep(0.5)
