"""Where a robot stood still, and whose disk held it: ``pss-drake standstill TRACE …``.

Reads traces written by ``pss-drake episode --trace`` (:mod:`pss_drake.diagrams.trace`) and
adds up, per trace and over all of them, the time the robot's planar speed was below
:data:`STILL_SPEED`, by what the occupancy held it with at each sample: the nearest disk, as
``<object>:<event class>`` (``<object>`` where the trace has no classes: a current-geometry
baseline), ``whole plane`` while no prediction was in force (the robot brakes), ``none`` where
the episode has no occupancy. This is the question a hazardous configuration that misses its
goal raises: was it waiting, and for what?
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from pss_drake.looking import LookConfig

STILL_SPEED = LookConfig().still_speed
"""Below this planar speed the robot stands still, m/s (the heading rule's threshold)."""
WHOLE_PLANE = "whole plane"
"""What held a robot while no prediction was in force."""
NO_OCCUPANCY = "none"
"""What held a robot in an episode without an occupancy."""


def standstill(trace, *, after: float = 0.0, speed_below: float = STILL_SPEED) -> dict[str, float]:
    """Seconds the robot stood still in ``trace`` (a DataFrame of
    :class:`~pss_drake.diagrams.trace.TraceRecorder` rows) after ``after`` s, by what held it
    (see the module docstring), most first. A sample stands for the time to the next one;
    the last, for none, is left out."""
    if not (np.isfinite(speed_below) and speed_below > 0.0):
        raise ValueError(f"speed_below must be positive and finite, got {speed_below}")
    for column in ("t", "speed"):
        if column not in trace:
            raise ValueError(f"not a trace of `pss-drake episode --trace`: no {column!r} column")
    t = trace["t"].to_numpy(dtype=float)
    if t.size == 0:
        return {}
    if np.any(np.diff(t) < 0.0):
        raise ValueError("trace times must not decrease")
    dt = np.diff(t)
    still = (trace["speed"].to_numpy(dtype=float)[:-1] < speed_below) & (t[:-1] > after)
    held = Counter()
    for i in np.flatnonzero(still):
        held[_holder(trace, i)] += float(dt[i])
    return dict(held.most_common())


def _holder(trace, i: int) -> str:
    if "occupancy_whole" in trace and bool(trace["occupancy_whole"].iloc[i]):
        return WHOLE_PLANE
    nearest = trace["nearest"].iloc[i] if "nearest" in trace else None
    if not isinstance(nearest, str) or not nearest:
        return NO_OCCUPANCY
    column = f"{nearest}_class"
    label = trace[column].iloc[i] if column in trace else None
    return f"{nearest}:{label}" if isinstance(label, str) and label else nearest


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("traces", type=Path, nargs="+", help="traces of `episode --trace`")
    parser.add_argument(
        "--after", type=float, default=0.0, help="leave out samples up to this time, s"
    )
    parser.add_argument(
        "--speed-below", type=float, default=STILL_SPEED, help="still below this speed, m/s"
    )
    parser.add_argument("--top", type=int, default=3, help="holders listed per trace")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")


def main(args: argparse.Namespace) -> int:
    import pandas as pd

    per_trace = {}
    total = Counter()
    for path in args.traces:
        held = standstill(pd.read_parquet(path), after=args.after, speed_below=args.speed_below)
        per_trace[path.stem] = held
        total.update(held)
    total = dict(total.most_common())
    if args.json:
        print(json.dumps({"traces": per_trace, "total": total}, indent=1))
        return 0
    for name, held in per_trace.items():
        listed = ", ".join(f"{k} {v:.1f} s" for k, v in list(held.items())[: args.top])
        print(f"{name}: still {sum(held.values()):.1f} s" + (f" ({listed})" if listed else ""))
    print(
        f"{len(per_trace)} trace(s), still {sum(total.values()):.1f} s after {args.after:g} s"
        f" (below {args.speed_below:g} m/s): "
        + (", ".join(f"{k} {v:.1f} s" for k, v in total.items()) or "never")
    )
    return 0
