"""How fast the command line starts: ``pss-drake --help`` against ``python -c "import numpy"``,
each run as a fresh process, timed in one run of this benchmark on the same machine."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BASELINE = (sys.executable, "-c", "import numpy")
"""The reference process: the interpreter importing numpy."""


def _wall(argv: tuple[str, ...]) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    return time.perf_counter() - start


def bench(repeat: int = 20) -> dict:
    """Median and p90 wall times (s) of ``pss-drake --help`` and of :data:`BASELINE` over
    ``repeat`` interleaved runs each (after one untimed run of both), and their ratio."""
    script = Path(sys.executable).with_name("pss-drake")  # the installed entry point
    if script.is_file():
        help_ = (str(script), "--help")
    else:
        help_ = (sys.executable, "-m", "pss_drake.diagrams.cli", "--help")
    for argv in (help_, BASELINE):
        _wall(argv)
    times = {"help": [], "import_numpy": []}
    for _ in range(repeat):
        times["help"].append(_wall(help_))
        times["import_numpy"].append(_wall(BASELINE))
    figures = {
        f"{name}_{stat}_s": float(np.percentile(values, q))
        for name, values in times.items()
        for stat, q in (("median", 50), ("p90", 90))
    }
    figures["ratio_median"] = figures["help_median_s"] / figures["import_numpy_median_s"]
    figures["repeat"] = repeat
    figures["command"] = " ".join(help_)
    return figures
