"""Score a calibration trajectory folder two ways and compare (docs/experiments.md, "Scoring
after the contract"): the design's score ``‖p − p̂‖`` and the candidate residual beyond the
hypotheses' spread ``max(0, ‖p − p̂‖ − d_j)``; then shuffle whole case seeds between the
calibration and the held-out trajectories.

    python experiments/score_variants.py out/calibration [--n-train 180 --n-cal 1000]

The folder is one ``pss-drake calibrate --coverage`` made (its trajectories keep their truth).
For each score: q_hat, held-out joint coverage per scenario, and the disk radius
``r_j + d_j + ρ`` at the index set's first future time over the held-out answers (median,
p75, p90). Not a library command: the residual is scored by wrapping the library's own
``trajectory_errors`` (the forecasts' spread is subtracted where it takes distances).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import pss_drake.calibration.records as records
from pss_drake.calibration.classes import split_by_class
from pss_drake.calibration.conformal import coverage_of_scores, scores
from pss_drake.calibration.files import calibrate_set
from pss_drake.calibration.index_set import EVENT_CLASSES, object_index_set, scenario_index_set
from pss_drake.calibration.trajectories import (
    censor_after_contact,
    load_recorded_run,
    load_trajectory,
    trajectory_path,
)
from pss_drake.motion import ForecastError, MotionConfig, forecast
from pss_drake.scenarios.registry import SCENARIOS


def _residual_errors(answers, truth, inventory, index_set, region):
    """``trajectory_errors`` with each distance less the forecast's spread there."""
    spread = {}
    library_forecast, library_distance = records.forecast, records.position_errors

    def forecast_keeping_spread(prediction, tracks, inv, config, s):
        out = library_forecast(prediction, tracks, inv, config, s)
        spread["now"] = np.stack([f.spread[1:] for f in out])
        return out

    def distance_beyond_spread(predicted, has_disk, true_xy, true_low):
        e = library_distance(predicted, has_disk, true_xy, true_low)
        if e.ndim == 2 and "now" in spread:  # the whole answer (not the matching's pairs)
            e = np.maximum(e - spread.pop("now"), 0.0)
        return e

    records.forecast, records.position_errors = forecast_keeping_spread, distance_beyond_spread
    try:
        return records.trajectory_errors(answers, truth, inventory, index_set, region=region)
    finally:
        records.forecast, records.position_errors = library_forecast, library_distance


def _load(path: Path):
    errors, classes, meta = load_trajectory(path)
    if errors is None:
        return meta, None
    run = load_recorded_run(path)
    answers, inventory, region, truth = run.records, run.inventory, run.region, run.truth
    saved = errors, classes
    layout = object_index_set(meta["scenario"])
    residual = _residual_errors(answers, truth, inventory, layout, region)
    base = np.zeros(layout.shape[:2])  # r_j + d_j at the first future time, per answer
    nodes = np.concatenate([[0.0], layout.future_times[:1]])
    by_time = {round(r.t_k, 6): r for r in answers}
    for o, t_k in enumerate(layout.observation_times):
        record = by_time.get(round(float(t_k), 6))
        if record is None or not record.prediction.valid:
            continue
        try:
            fs = forecast(record.prediction, record.tracks, inventory, MotionConfig(), nodes)
        except ForecastError:
            continue
        for obj, f in zip(inventory, fs, strict=True):
            base[layout.object_ids.index(obj.object_id), o] = obj.radius + float(f.spread[1])
    return meta, {"design": saved[0], "residual": residual, "classes": saved[1], "base": base}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path)
    parser.add_argument("--n-train", type=int, default=180)
    parser.add_argument("--n-cal", type=int, default=1000)
    args = parser.parse_args()
    paths = sorted((args.dir / "trajectories").glob("[0-9]*.npz"))
    runs = [_load(trajectory_path(args.dir, i)) for i in range(len(paths))]
    n_fit = args.n_train + args.n_cal
    for score in ("design", "residual"):

        def gather(indices, score=score):
            out = {s: [] for s in SCENARIOS}
            extra = {s: [] for s in SCENARIOS}
            for i in indices:
                meta, run = runs[i]
                layout = object_index_set(meta["scenario"])
                if run is None:
                    e, c = np.full(layout.shape, np.inf), np.zeros(layout.shape[:2], np.int8)
                    base = np.zeros(layout.shape[:2])
                else:
                    e = censor_after_contact(run[score], layout, meta["first_hazard_contact_time"])
                    c, base = run["classes"], run["base"]
                out[meta["scenario"]].append(split_by_class(e[None], c[None])[0])
                extra[meta["scenario"]].append((c, base))
            return {s: np.stack(v) for s, v in out.items()}, extra

        train, _ = gather(range(args.n_train))
        cal, _ = gather(range(args.n_train, n_fit))
        test, extra = gather(range(n_fit, len(runs)))
        made = calibrate_set(train, cal, {s: scenario_index_set(s) for s in SCENARIOS})
        q = made.q_hat
        print(f"{score}: q_hat {q:.3f}")
        covered = total = 0
        for s in SCENARIOS:
            part = made.part(s)
            c = coverage_of_scores(scores(test[s], part.sigma, part.index_set.mask), q)
            covered, total = covered + c.covered, total + c.n
            n_obj = len(object_index_set(s).object_ids)
            sigma = part.sigma.reshape(n_obj, len(EVENT_CLASSES), *part.sigma.shape[1:])
            radii = np.array(
                [
                    base[o, k] + q * sigma[o, classes[o, k], k, 0]
                    for classes, base in extra[s]
                    for o in range(classes.shape[0])
                    for k in range(classes.shape[1])
                ]
            )
            p50, p75, p90 = np.percentile(radii, [50, 75, 90])
            print(
                f"  {s:9s} held out {c.covered}/{c.n}; disk radius median {p50:.2f} m,"
                f" p75 {p75:.2f}, p90 {p90:.2f}"
            )
        print(f"  held out {covered}/{total}")
        if score == "design":
            _seed_resplits(made, cal, test, runs, args, q)


def _seed_resplits(made, cal, test, runs, args, q, n_resplits: int = 2000) -> None:
    """Shuffle whole case seeds (30 trajectories each) between calibration and held-out,
    q_hat from the first, coverage of the second; sigma fixed."""
    n_fit = args.n_train + args.n_cal
    by_seed: dict[int, list[float]] = {}
    for s in SCENARIOS:
        part = made.part(s)
        pooled = np.concatenate([cal[s], test[s]])
        r = scores(pooled, part.sigma, part.index_set.mask)
        seeds = [
            runs[i][0]["seed"]
            for i in range(args.n_train, len(runs))
            if runs[i][0]["scenario"] == s
        ]
        for seed, value in zip(seeds, r, strict=True):
            by_seed.setdefault(seed, []).append(float(value))
    seeds = sorted(by_seed)
    held = len({runs[i][0]["seed"] for i in range(n_fit, len(runs))})
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(n_resplits):
        order = rng.permutation(len(seeds))
        calib = np.concatenate([by_seed[seeds[j]] for j in order[held:]])
        out = np.concatenate([by_seed[seeds[j]] for j in order[:held]])
        k = math.ceil((calib.size + 1) * (1 - made.delta))
        q_j = np.sort(calib)[k - 1] if k <= calib.size else math.inf
        rates.append(float(np.mean(out <= q_j)))
    rates = np.array(rates)
    fixed = np.mean(np.concatenate([by_seed[s] for s in seeds[-held:]]) <= q)
    print(
        f"  seed re-splits ({n_resplits}, {held} seeds held out): mean {rates.mean():.3f},"
        f" 5-95 % {np.quantile(rates, 0.05):.3f}-{np.quantile(rates, 0.95):.3f};"
        f" at or below the last {held} seeds' {fixed:.3f} in {100 * np.mean(rates <= fixed):.2f} %"
    )


if __name__ == "__main__":
    main()
