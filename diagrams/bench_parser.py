"""How the model-answer parser holds up: its time on pathological answers of growing length,
and a fuzz run over generated answers (``pss-drake bench parser``).

The pathological answers are the ones that made a backtracking parser super-linear: an
opening code fence followed by thousands of whitespace characters, and a fence whose closing
part never comes. The fuzz run draws answers of three kinds — valid ones (the schema's own
answers, bare or fenced), valid ones with one schema violation, and arbitrary text — and
counts exceptions that escape the parser (there must be none) and answers whose validity
differs from what was drawn.
"""

from __future__ import annotations

import json
import time

import numpy as np

from pss_drake.events import DISPLACEMENT_DT, Tracks
from pss_drake.predictors.base import PredictionRequest
from pss_drake.predictors.vlm import MAX_ANSWER_CHARS, parse_answer
from pss_drake.scenarios.base import SceneObject

SIZES = (1_000, 10_000, 60_000, 100_000)
"""Lengths of the pathological answers timed, characters (60,000 is under the size limit,
100,000 over it)."""
PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
ROUTE = (
    SceneObject("block0", "block0", 0.23, shape="box", size=(0.43, 0.16, 0.24)),
    SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,)),
)
CEILING_REQUEST = PredictionRequest(3.0, "ceiling", (), Tracks(3.0), (PANEL,))
ROUTE_REQUEST = PredictionRequest(3.0, "stack", (), Tracks(3.0), ROUTE)


def pathological(size: int) -> dict[str, str]:
    """Answers of about ``size`` characters that a backtracking fence pattern chokes on."""
    spaces = (" \n\t" * size)[:size]
    half = spaces[: size // 2]
    return {
        "open_fence_then_whitespace": "```json\n" + spaces,
        "whitespace_inside_a_fence": "```json" + half + "x" + half + "```",
        "unclosed_object_in_a_fence": "```json\n{" + "\n" * size,
    }


def time_pathological(repeat: int = 5) -> dict[str, float]:
    """Median parse time (ms) of each pathological answer at each size."""
    out = {}
    for size in SIZES:
        for name, text in pathological(size).items():
            times = []
            for _ in range(repeat):
                start = time.perf_counter()
                prediction = parse_answer(CEILING_REQUEST, text, source="bench")
                times.append(time.perf_counter() - start)
                if prediction.valid:
                    raise AssertionError(f"a pathological answer ({name}) was accepted")
            out[f"{name}_{size}_ms"] = 1e3 * float(np.median(times))
    return out


def _valid(rng: np.random.Generator) -> tuple[PredictionRequest, object]:
    if rng.random() < 0.5:
        lo = float(rng.uniform(0.0, 4.0))
        return CEILING_REQUEST, {
            "id": "panel",
            "attachment_state": "loose",
            "evolution": "free_fall",
            "release_interval_s": [lo, lo + float(rng.uniform(0.0, 4.0))],
            "motion": "hangs from one support",
        }
    answer = []
    for obj in ROUTE:
        step = rng.uniform(-0.5, 0.5, 3)
        rows = [[dt, *(step * dt).tolist()] for dt in DISPLACEMENT_DT]
        answer.append({"id": obj.object_id, "attachment_state": "grounded", "displacements": rows})
    return ROUTE_REQUEST, answer


def _violate(rng: np.random.Generator, request, value):
    """``value`` with one schema violation, as text."""
    text = json.dumps(value)
    kind = int(rng.integers(6))
    if kind == 0:
        return text[: int(rng.integers(1, len(text)))]  # truncated
    if kind == 1:
        return text.replace("[", "[" + "9" * int(rng.integers(20, 400)) + ", ", 1)  # huge int
    if kind == 2:
        return text + " and some prose"
    if kind == 3:
        return text.replace('"', "'", 2)
    if kind == 4:
        return "```json\n" + text + "\n" + " " * int(rng.integers(0, 5000))  # unclosed fence
    return text.replace("0.", "1e400", 1) if "0." in text else text[:-1]  # overflow


def _arbitrary(rng: np.random.Generator) -> str:
    alphabet = list(' \n\t{}[]",:`<>/thinkjson0123456789.-eE')
    n = int(rng.integers(0, 2000))
    return "".join(rng.choice(alphabet, size=n))


def fuzz(n: int = 20_000, seed: int = 0) -> dict:
    """Parse ``n`` generated answers; count escaped exceptions and validity mismatches."""
    rng = np.random.default_rng(seed)
    escaped = mismatched = accepted = 0
    longest = 0.0
    for _ in range(n):
        kind = int(rng.integers(3))
        request, value = _valid(rng)
        if kind == 0:
            text, expect = json.dumps(value, indent=int(rng.integers(0, 3)) or None), True
            if rng.random() < 0.5:
                text = f"```json\n{text}\n```"
        elif kind == 1:
            text, expect = _violate(rng, request, value), False
        else:
            text, expect = _arbitrary(rng), False
        start = time.perf_counter()
        try:
            prediction = parse_answer(request, text, source="fuzz")
        except Exception:  # noqa: BLE001 - counted: there must be none
            escaped += 1
            continue
        longest = max(longest, time.perf_counter() - start)
        accepted += prediction.valid
        mismatched += prediction.valid != expect
    return {
        "answers": n,
        "escaped_exceptions": escaped,
        "validity_mismatches": mismatched,
        "accepted": accepted,
        "slowest_ms": 1e3 * longest,
        "size_limit": MAX_ANSWER_CHARS,
    }
