"""Kill-and-resume cycles of a small benchmark: does an interrupted run ever cost a row
(``pss-drake bench resume``)?

Each cycle starts ``pss-drake benchmark`` on a few configurations in one results folder,
kills it (SIGKILL, no chance to clean up) after a random time, and checks the folder: every
line of the results file must be a whole row (after the next run's repair of a torn tail),
no row written before may be gone, and no worker process may outlive the killed run. A last
run then completes the benchmark; every configuration must have a row.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .batch import RESULTS_FILE, TORN_FILE

COMMAND = (
    "benchmark",
    "--methods",
    "plain_cbf",
    "backup_cbf",
    "--cases",
    "stack",
    "dominoes",
    "--poses",
    "5",
    "--workers",
    "2",
)
"""The small benchmark: 2 methods × 20 route cases × 5 poses = 200 short episodes, more than
twenty cut-short runs finish on 2 cores, so that every cycle's kill falls in a run."""
CONFIGURATIONS = 200
WORKER_GRACE = 5.0
"""A worker of a killed run must be gone this long after the kill, s."""


def _children(pid: int) -> list[int]:
    """Every process whose parent is ``pid`` (read from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _lines(path: Path) -> tuple[list[dict], int]:
    """Whole rows of a results file, and how many lines are not whole rows."""
    if not path.exists():
        return [], 0
    rows, broken = [], 0
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            broken += 1
    return rows, broken


def cycles(out: Path, n: int = 20, seed: int = 0, kill_after=(2.0, 5.0)) -> dict:
    """Run ``n`` kill-and-resume cycles into ``out`` (a fresh folder), then a last complete
    run; return the counts."""
    rng = np.random.default_rng(seed)
    out = Path(out)
    command = [sys.executable, "-m", "pss_drake.diagrams.cli", *COMMAND, "--out", str(out)]
    environ = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    kept: set[str] = set()
    lost = torn_after_kill = orphans = killed = 0
    rows_after: list[int] = []
    for _ in range(n):
        process = subprocess.Popen(
            command, env=environ, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        wait = float(rng.uniform(*kill_after))
        time.sleep(wait)
        workers = _children(process.pid)
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
            killed += 1
        process.wait()
        deadline = time.monotonic() + WORKER_GRACE
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        orphans += sum(_alive(w) for w in workers)
        rows, broken = _lines(out / RESULTS_FILE)
        torn_after_kill += broken
        now = {json.dumps(r, sort_keys=True) for r in rows}
        lost += len(kept - now)
        kept |= now
        rows_after.append(len(rows))
    final = subprocess.run(command, env=environ, capture_output=True, text=True)
    rows, broken = _lines(out / RESULTS_FILE)
    now = {json.dumps(r, sort_keys=True) for r in rows}
    lost += len(kept - now)
    done = {(r["case_id"], r["method"]) for r in rows if r.get("error") is None}
    torn = (out / TORN_FILE).read_text().count("\n") if (out / TORN_FILE).exists() else 0
    return {
        "cycles": n,
        "killed": killed,
        "rows_lost": lost,
        "torn_tails_after_kills": torn_after_kill,
        "torn_lines_repaired": torn,
        "unreadable_lines_left": broken,
        "orphaned_workers": orphans,
        "configurations_done": len(done),
        "configurations": CONFIGURATIONS,
        "final_exit_status": final.returncode,
        "rows_after_each_cycle": rows_after,
    }
