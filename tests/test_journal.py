"""The MCAP journal survives a killed writer; `status` reads truncated files."""

import json
import os
import subprocess
import sys
import textwrap

from typer.testing import CliRunner

from orchestrator.cli import app
from orchestrator.journal import Journal, journal_files, read_events, read_file


def test_killed_writer_loses_at_most_the_last_event(tmp_path):
    code = textwrap.dedent(f"""
        import os, sys
        from orchestrator.journal import Journal
        j = Journal.open_new({str(tmp_path)!r})
        for i in range(200):
            j.log("progress", block=0, iteration=i, total=200)
        os.kill(os.getpid(), 9)
    """)
    subprocess.run([sys.executable, "-c", code])
    ev = list(read_file(tmp_path / "journal.mcap"))
    assert len(ev) >= 199 and [e["iteration"] for e in ev] == list(range(len(ev)))
    # a new process gets a new file rather than appending to the crashed one
    j = Journal.open_new(tmp_path)
    assert j.path.name == "journal-1.mcap"
    j.log("done", block=0, test_psnr=30.0)
    j.close()
    assert len(journal_files(tmp_path)) == 2


def test_truncated_file_and_status(tmp_path):
    j = Journal.open_new(tmp_path)
    j.log("stage_started", stage="plan")
    j.log("stage_done", stage="plan", seconds=1.5)
    j.log("started", block=0, host="h", device="cpu")
    j.log("progress", block=0, iteration=10, total=20, psnr=21.0)
    j.log("started", block=1, host="h", device="cpu")
    j._f.flush()
    size = os.path.getsize(j.path)
    os.truncate(j.path, size - 10)  # the last event is cut in half
    w = Journal.open_new(tmp_path / "blocks" / "1")
    w.log("failed", block=1, error="OOM")
    w.close()
    ev = read_events(tmp_path)
    assert [e["event"] for e in ev].count("started") == 1
    from core.lock import RunLock

    with RunLock(tmp_path, "run"):  # an operator is alive: the block is running
        r = CliRunner().invoke(app, ["status", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    b = {x["block"]: x for x in s["blocks"]}
    assert b[0]["state"] == "running" and b[0]["iteration"] == 10
    assert s["lock"]["command"] == "run" and s["lock"]["alive"]
    # nobody holds the run any more (a driver killed with SIGKILL): not "running" forever
    s2 = json.loads(CliRunner().invoke(app, ["status", str(tmp_path), "--json"]).stdout)
    assert {x["block"]: x["state"] for x in s2["blocks"]}[0] == "stopped"
    assert b[1]["state"] == "failed" and b[1]["error"] == "OOM"
    assert {g["stage"]: g["state"] for g in s["stages"]}["plan"] == "done"
    r = CliRunner().invoke(app, ["status", str(tmp_path)])
    assert "failed" in r.stdout and "OOM" in r.stdout
