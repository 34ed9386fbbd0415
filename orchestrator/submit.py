"""Submit a run as a Ray job. Shared-storage assumption: every node sees the repository, the
config, the images and the run folder at the same paths (a shared volume), because the job's
entrypoint and all block workers read and write those paths directly."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def submit_job(config: Path, address: str, wait: bool = True, python: str | None = None,
               timeout: float | None = None) -> int:
    from ray.job_submission import JobStatus, JobSubmissionClient
    os.environ.setdefault("RAY_AUTH_MODE", "token")
    client = JobSubmissionClient(address)
    py = python or sys.executable
    entry = f"{py} -m orchestrator.cli run {Path(config).resolve()} --quiet"
    for attempt in range(60):     # a freshly started head needs a few seconds for its job agent
        try:
            job = client.submit_job(entrypoint=entry, runtime_env={
                "env_vars": {"RAY_AUTH_MODE": "token", "PYTHONPATH": str(REPO)}})
            break
        except RuntimeError as e:
            if "No available agent" not in str(e) or attempt == 59:
                raise
            time.sleep(1.0)
    print(job, flush=True)
    if not wait:
        return 0
    t0 = time.time()
    seen = 0
    while True:
        st = client.get_job_status(job)
        logs = client.get_job_logs(job)
        if len(logs) > seen:
            sys.stdout.write(logs[seen:]); sys.stdout.flush(); seen = len(logs)
        if st in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED):
            print(f"job {job}: {st.value}", flush=True)
            return 0 if st == JobStatus.SUCCEEDED else 1
        if timeout and time.time() - t0 > timeout:
            print(f"job {job}: still {st.value} after {timeout:.0f} s", flush=True)
            return 3
        time.sleep(1.0)
