"""Safe rates of a results folder with intervals, a table and a chart (``pss-drake
summarize DIR``).

Poses of one base case (physical configuration) are not independent trials, so both intervals
count base cases: the 95 % cluster bootstrap resamples the base cases with replacement, each
drawn case bringing all its pose variations, 10,000 times; the exact interval is
Clopper–Pearson over the base cases, each case's safe fraction counted as one trial (unlike the
bootstrap it is not zero-width when every episode, or none, is safe).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pss_drake.calibration.index_set import left_workspace
from pss_drake.scenarios.registry import SCENARIOS

from .batch import latest_rows

BOOTSTRAP_RESAMPLES = 10_000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0


def cluster_bootstrap(
    values: np.ndarray,
    clusters: np.ndarray,
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` resampling whole ``clusters``."""
    ids, inverse = np.unique(clusters, return_inverse=True)
    sums = np.bincount(inverse, weights=values, minlength=ids.size)
    counts = np.bincount(inverse, minlength=ids.size)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, ids.size, size=(resamples, ids.size))
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    alpha = (1.0 - CONFIDENCE) / 2.0
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def case_interval(values: np.ndarray, clusters: np.ndarray) -> tuple[float, float]:
    """Exact (Clopper–Pearson) interval of the mean of ``values`` over its ``clusters``: each
    cluster's mean counted as one trial (a fraction of a success where its episodes differ)."""
    from pss_drake.calibration.conformal import clopper_pearson

    ids, inverse = np.unique(clusters, return_inverse=True)
    means = np.bincount(inverse, weights=values) / np.bincount(inverse)
    return clopper_pearson(float(means.sum()), ids.size, CONFIDENCE)


def summarize_rows(rows: list[dict]) -> dict:
    """Per method: overall, per scenario, hazardous and benign figures."""
    methods = sorted({r["method"] for r in rows})
    out = {}
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        groups = {"all": mine}
        for scenario in SCENARIOS:
            groups[scenario] = [r for r in mine if r["scenario"] == scenario]
        groups["hazardous"] = [r for r in mine if r.get("hazardous")]
        groups["benign"] = [r for r in mine if r.get("hazardous") is False]
        out[method] = {name: _group(group) for name, group in groups.items()}
    return out


def _group(rows: list[dict]) -> dict:
    unavailable = [r for r in rows if r.get("unavailable")]
    rows = [r for r in rows if not r.get("unavailable")]
    ok = [r for r in rows if r.get("error") is None]
    errors = len(rows) - len(ok)
    if not ok:
        return {
            "n": 0,
            "errors": errors,
            "unavailable": unavailable[0]["unavailable"] if unavailable else None,
            "safe_rate": None,
            "ci_low": None,
            "ci_high": None,
            "exact_low": None,
            "exact_high": None,
            "cases": 0,
            "goal_rate": None,
            "median_time_to_goal": None,
        }
    safe = np.array([bool(r["safe"]) for r in ok], dtype=float)
    clusters = np.array([r["base_case"] for r in ok])
    low, high = cluster_bootstrap(safe, clusters)
    exact_low, exact_high = case_interval(safe, clusters)
    times = [r["time_to_goal"] for r in ok if r.get("time_to_goal") is not None]
    return {
        "n": len(ok),
        "errors": errors,
        "safe_rate": float(safe.mean()),
        "ci_low": low,
        "ci_high": high,
        "exact_low": exact_low,
        "exact_high": exact_high,
        "cases": int(np.unique(clusters).size),
        "goal_rate": float(np.mean([bool(r["goal_reached"]) for r in ok])),
        "median_time_to_goal": float(np.median(times)) if times else None,
        "realtime_factor_median": float(np.median([r["realtime_factor"] for r in ok])),
        "left_workspace_rate": _left_workspace(ok),
    }


def _left_workspace(rows: list[dict]) -> float | None:
    """The share of ``rows`` whose robot left the workspace the calibration covers (its body
    strayed more than :data:`~pss_drake.calibration.index_set.WORKSPACE_HALF_WIDTH` from the
    route line), over the rows that record the route offset (None if none do)."""
    offsets = [r["max_route_offset"] for r in rows if r.get("max_route_offset") is not None]
    if not offsets:
        return None
    return float(np.mean(left_workspace(offsets)))


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def markdown_table(summary: dict) -> str:
    lines = [
        "| method | scope | n | safe | 95 % bootstrap | 95 % exact (cases) | goal"
        " | median time to goal | left workspace |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for method, groups in summary.items():
        for scope, g in groups.items():
            if g.get("unavailable") and scope == "all":
                lines.append(
                    f"| {method} | all | n/a (unavailable) | n/a | n/a | n/a | n/a | n/a | n/a |"
                )
                continue
            if g["n"] == 0 and not g["errors"]:
                continue
            ci = "n/a" if g["ci_low"] is None else f"{_pct(g['ci_low'])} – {_pct(g['ci_high'])}"
            exact = (
                "n/a"
                if g["exact_low"] is None
                else f"{_pct(g['exact_low'])} – {_pct(g['exact_high'])}"
            )
            ttg = g["median_time_to_goal"]
            n = f"{g['n']}" + (f" (+{g['errors']} errors)" if g["errors"] else "")
            ttg_text = "n/a" if ttg is None else f"{ttg:.1f} s"
            lines.append(
                f"| {method} | {scope} | {n} | {_pct(g['safe_rate'])} | {ci} | {exact}"
                f" | {_pct(g['goal_rate'])} | {ttg_text} | {_pct(g.get('left_workspace_rate'))} |"
            )
    return "\n".join(lines)


PAPER_SAFE_RATES = {
    "pss": 0.993,
    "pss_no_conformal": 0.987,
    "backup_cbf": 0.433,
    "omnivla": 0.373,
    "plain_cbf": 0.200,
}
"""The paper's safe rates on its own benchmark (150 episodes per method), for comparison."""
HEADLINE_ORDER = ("pss", "pss_no_conformal", "pss_oracle", "backup_cbf", "plain_cbf", "omnivla")


def headline_table(summary: dict) -> str:
    """One line per method: safe rate with its exact interval over base cases, goal rates of
    benign and hazardous episodes, and the paper's safe rate where it has one."""
    lines = [
        "| method | safe | 95 % exact (cases) | goal, benign | goal, hazardous | paper: safe |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    names = [m for m in HEADLINE_ORDER if m in summary] + sorted(set(summary) - set(HEADLINE_ORDER))
    for method in names:
        g = summary[method]
        paper = _pct(PAPER_SAFE_RATES.get(method)) if method in PAPER_SAFE_RATES else "–"
        if g["all"].get("unavailable"):
            lines.append(f"| {method} | n/a (no checkpoint) | | | | {paper} |")
            continue
        a = g["all"]
        safe = f"{_pct(a['safe_rate'])} ({round(a['safe_rate'] * a['n'])}/{a['n']})"
        exact = f"{_pct(a['exact_low'])} – {_pct(a['exact_high'])}"
        lines.append(
            f"| {method} | {safe} | {exact} | {_pct(g['benign']['goal_rate'])}"
            f" | {_pct(g['hazardous']['goal_rate'])} | {paper} |"
        )
    return "\n".join(lines)


def bar_chart(summary: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scopes = ["all", *SCENARIOS]
    methods = list(summary)
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, method in enumerate(methods):
        rates, lows, highs = [], [], []
        for scope in scopes:
            g = summary[method][scope]
            r = g["safe_rate"] if g["safe_rate"] is not None else np.nan
            rates.append(100 * r)
            lows.append(100 * (r - g["exact_low"]) if g["exact_low"] is not None else 0)
            highs.append(100 * (g["exact_high"] - r) if g["exact_high"] is not None else 0)
        x = np.arange(len(scopes)) + k * width
        label = (
            f"{method} (n/a: unavailable)" if summary[method]["all"].get("unavailable") else method
        )
        ax.bar(x, rates, width, yerr=[lows, highs], capsize=3, label=label)
    ax.set_xticks(np.arange(len(scopes)) + width * (len(methods) - 1) / 2, scopes)
    ax.set_ylabel("safe episodes [%]")
    ax.set_ylim(0, 105)
    ax.legend()
    ax.set_title("Safe episode rate, 95 % exact interval over base cases")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


RESULT_COLUMNS = (
    "case_id",
    "base_case",
    "scenario",
    "hazardous",
    "pose_index",
    "method",
    "safe",
    "hazard_contact",
    "fixed_obstacle_contact",
    "goal_reached",
    "time_to_goal",
    "min_clearance",
    "max_route_offset",
    "first_hazard_contact_time",
    "fell",
    "sim_time",
    "wall_time",
    "realtime_factor",
    "error",
    "unavailable",
)
"""The columns of the per-episode results table (``results.csv``)."""


def write_results_csv(rows: list[dict], path: Path) -> Path:
    """One line per episode (the latest row of each configuration), sorted, small enough to
    commit: the figures of a row without its traceback and versions."""
    import csv

    ordered = sorted(rows, key=lambda r: (r["method"], r["case_id"]))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in ordered:
            writer.writerow({k: row.get(k) for k in RESULT_COLUMNS})
    return path


def calibration_lines(rows: list[dict]) -> list[str]:
    """One line per method whose rows record a calibration (``calibration``, see
    :func:`~pss_drake.calibration.files.calibration_label`): which one its figures are of."""
    labels: dict[str, set[str]] = {}
    for r in rows:
        if r.get("calibration"):
            labels.setdefault(r["method"], set()).add(r["calibration"])
    return [f"{m}: calibration {', '.join(sorted(v))}" for m, v in sorted(labels.items())]


def summarize_folder(directory: Path) -> dict:
    """Summarise a results folder: write ``headline.md`` (:func:`headline_table`),
    ``summary.md``, ``summary.json``, ``safe_rate.png`` and ``results.csv`` into it and
    return ``{"summary", "table", "files"}``; ``ValueError`` for a folder without rows."""
    directory = Path(directory)
    rows = list(latest_rows(directory).values())
    if not rows:
        raise ValueError(f"no result rows in {directory}")
    summary = summarize_rows(rows)
    table = markdown_table(summary)
    notes = calibration_lines(rows)
    if notes:
        table += "\n\n" + "\n".join(f"- {line}" for line in notes)
    files = {
        "headline": directory / "headline.md",
        "table": directory / "summary.md",
        "chart": directory / "safe_rate.png",
        "summary": directory / "summary.json",
        "results": directory / "results.csv",
    }
    files["table"].write_text(table + "\n")
    files["headline"].write_text(headline_table(summary) + "\n")
    bar_chart(summary, files["chart"])
    files["summary"].write_text(json.dumps(summary, indent=2))
    write_results_csv(rows, files["results"])
    return {"summary": summary, "table": table, "files": {k: str(v) for k, v in files.items()}}
