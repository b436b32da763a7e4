"""``pss-drake calibrate``: calibration trajectories, the conformal calibration set and its
held-out coverage (:func:`pss_drake.diagrams.calibration.calibrate`).

``--predictor vlm --checkpoint DIR`` calibrates the paper's VLM (a local checkpoint folder,
offline) instead of the world model, e.g. ``pss-drake calibrate --predictor vlm --checkpoint
~/models/Code-as-World-VL-9B --dir out/calibration-vlm``; its raw answers go to
``DIR/responses.jsonl`` (or ``--responses FILE``). Use a ``--dir`` per backend.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from . import (
    RESPONSES_FILE,
    CliError,
    add_json,
    add_predictor,
    emit,
    non_negative_int,
    positive_int,
    predictor_spec,
    probability,
    say,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pss_drake.calibration.conformal import DELTA, N_CAL
    from pss_drake.calibration.files import PER_SCENARIO, QUANTILES
    from pss_drake.calibration.trajectories import (
        CALIBRATION_SEED,
        DATA_POLICY,
        DEPLOYED,
        FIXED_POINT_ROUNDS,
        FIXED_POINT_TOLERANCE,
        LOOPS,
        N_CAL_IN_LOOP,
        N_TEST,
        N_TEST_IN_LOOP,
        N_TRAIN,
        N_TRAIN_IN_LOOP,
        POLICIES,
    )

    parser.add_argument(
        "--dir", type=Path, default=Path("out/calibration"), help="trajectory folder (resumable)"
    )
    parser.add_argument(
        "--loop",
        choices=LOOPS,
        default=DEPLOYED,
        help="the closed loop the calibration's trajectories run in: deployed (default; pss"
        " with the calibration in the loop, iterated to a fixed point from a round of the data"
        f" policy) or {DATA_POLICY} (one pass of the data policy)",
    )
    parser.add_argument(
        "--n-train",
        type=positive_int,
        default=None,
        help=f"sigma trajectories (per round; default {N_TRAIN_IN_LOOP} deployed,"
        f" {N_TRAIN} {DATA_POLICY})",
    )
    parser.add_argument(
        "--n-cal",
        type=positive_int,
        default=None,
        help=f"score trajectories (per round; default {N_CAL_IN_LOOP} deployed,"
        f" {N_CAL} {DATA_POLICY})",
    )
    parser.add_argument(
        "--rounds",
        type=positive_int,
        default=FIXED_POINT_ROUNDS,
        help="deployed loop: most rounds in pss's loop after the data policy's start",
    )
    parser.add_argument(
        "--tolerance",
        type=probability,
        default=FIXED_POINT_TOLERANCE,
        help="deployed loop: stop once every scenario's q_hat changes by less than this"
        " fraction from one round to the next",
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=CALIBRATION_SEED, help="first case seed"
    )
    parser.add_argument("--delta", type=probability, default=DELTA, help="miscoverage level")
    parser.add_argument("--workers", type=positive_int, default=1)
    parser.add_argument(
        "--out", type=Path, default=None, help="calibration file (default: DIR/calibration.json)"
    )
    parser.add_argument(
        "--coverage",
        action="store_true",
        help="also run held-out trajectories and report empirical joint coverage",
    )
    parser.add_argument(
        "--n-test",
        type=positive_int,
        default=None,
        help=f"held-out trajectories (default {N_TEST_IN_LOOP} deployed, {N_TEST} {DATA_POLICY})",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="check this calibration file's coverage instead of calibrating",
    )
    parser.add_argument(
        "--resplits",
        type=non_negative_int,
        default=0,
        metavar="K",
        help="with --coverage: also shuffle the calibration and held-out scores K times"
        " (sigma fixed), recalibrate q_hat on each shuffle's first N_cal and report the spread"
        " of the others' coverage",
    )
    parser.add_argument(
        "--policy",
        choices=POLICIES,
        default=DATA_POLICY,
        help="with --calibration FILE: the closed loop of the held-out trajectories,"
        f" {DATA_POLICY} (the data policy, default) or pss running with FILE in the loop (use"
        " a --dir of its own)",
    )
    parser.add_argument(
        "--quantile",
        choices=QUANTILES,
        default=PER_SCENARIO,
        help="q_hat of each scenario's own scores (default: coverage within each scenario) or"
        " one joint q_hat of all the scores (coverage over their mixture)",
    )
    parser.add_argument(
        "--rescore",
        action="store_true",
        help="first score every trajectory DIR holds again from the answers and truth it"
        " recorded, with this code's scoring and class rules (after a change to either; no"
        " episode runs again)",
    )
    add_predictor(parser)
    add_json(parser)


def _number(x) -> str:
    return x if isinstance(x, str) else f"{x:.3f}"


def _text(figures: dict) -> str:
    q = figures["q_hat"]
    lines = [
        f"calibration: {figures['calibration']} (predictor {figures['predictor']},"
        f" trajectories run by {figures.get('data_policy', 'the data policy')})"
    ]
    if "fixed_point" in figures:
        fp = figures["fixed_point"]
        for entry in fp["history"]:
            own = ", ".join(f"{k} {_number(v)}" for k, v in entry["q_hat"].items())
            margin = ", ".join(f"{k} {_number(v)}" for k, v in entry["median_margin"].items())
            change = "" if entry["change"] is None else f"; change {_number(entry['change'])}"
            lines.append(
                f"  round {entry['round']} ({entry['policy']}): q_hat {own}; median margin"
                f" {margin} m{change}"
            )
        for name, c in figures.get("rounds_coverage", {}).items():
            o = c["overall"]
            per = ", ".join(
                f"{k} {v['covered']}/{v['n']}"
                for k, v in c.items()
                if k not in ("round", "overall")
            )
            lines.append(
                f"  {name} in its own loop (round {c['round']}): covers {o['covered']}/{o['n']}"
                f" = {o['rate']:.3f} ({per})"
            )
        for name, e in figures.get("rounds_episodes", {}).items():
            per = ", ".join(
                f"{k} {v['safe']}/{v['n']} safe, {v['goal']} at the goal" for k, v in e.items()
            )
            lines.append(f"  {name} episodes: {per}")
        state = "converged" if fp["converged"] else "did not converge"
        lines.append(
            f"  fixed point: {state} after round {fp['round']} (tolerance {fp['tolerance']},"
            f" at most {fp['rounds_max']} rounds in pss's loop)"
        )
    lines.append(
        f"q_hat = {q:.3f} (joint; delta {figures['delta']}, N_cal {figures['n_cal']}, "
        f"N_train {sum(figures['n_train'].values())})"
        if math.isfinite(q)
        else "q_hat = inf: too few calibration trajectories or too many uncovered"
    )
    if figures.get("quantile") == "per_scenario":
        own = ", ".join(f"{k} {v:.3f}" for k, v in figures["q_hat_per_scenario"].items())
        lines.append(f"q_hat per scenario (what the radii use): {own}")
    for k, v in figures["scores_per_part"].items():
        lines.append(f"  {k:9s} {v['n']:4d} scores, median {v['median']}, infinite {v['infinite']}")
    for k, v in figures.get("latency", {}).items():
        lines.append(
            f"  predictor latency {k:9s} median {v['median_ms']:.1f} ms, p95 {v['p95_ms']:.1f}"
            f" ms, p99 {v['p99_ms']:.1f} ms over {v['n']} answers"
        )
    if "answers" in figures:
        lines.append(f"  invalid answers {figures['invalid_answers']} of {figures['answers']}")
    if "coverage" in figures:
        lines.append(
            f"held-out trajectories run by {figures['coverage_policy']} asking"
            f" {figures['coverage_predictor']}; coverage of the entries"
            " before the robot's first hazard contact"
        )
        for k, c in figures["coverage"].items():
            lo, hi = c["interval"]
            lines.append(
                f"coverage {k:9s} {c['covered']}/{c['n']} = {c['rate']:.3f} "
                f"(95 % Clopper-Pearson [{lo:.3f}, {hi:.3f}])"
            )
    if figures.get("held_out_episodes"):
        per = ", ".join(
            f"{k} {v['safe']}/{v['n']} safe, {v['goal']} at the goal"
            for k, v in figures["held_out_episodes"].items()
        )
        lines.append(f"held-out episodes: {per}")
    left = figures.get("held_out_left_workspace")
    if left and left["n"]:
        lines.append(
            f"robot's body outside the workspace band: {left['left']} of {left['n']} held-out"
            " trajectories"
        )
    if "held_out_q_hat" in figures:
        own = ", ".join(f"{k} {_number(v)}" for k, v in figures["held_out_q_hat"].items())
        lines.append(f"q_hat the held-out scores would give themselves: {own}")
    if "coverage_by_seed" in figures:
        rates = [
            f"{seed} {c['covered']}/{c['n']}" for seed, c in figures["coverage_by_seed"].items()
        ]
        lines.append("coverage by case seed (calibration, then held out): " + ", ".join(rates))
    if "resplit_coverage" in figures:
        r = figures["resplit_coverage"]
        lines.append(
            f"coverage over {r['resplits']} random re-splits ({r['n_cal']} calibration, "
            f"{r['n_test']} held out): mean {r['mean']:.3f}, 5-95 % {r['p05']:.3f}-"
            f"{r['p95']:.3f}, below {1 - figures['delta']:.2f} in {100 * r['below_target']:.0f} %"
        )
        if "theory" in r:
            lo, hi = r["theory"]
            at = "within" if lo <= r["mean"] <= hi else ("below" if r["mean"] < lo else "above")
            lines.append(
                f"split conformal's mean coverage for exchangeable scores: {lo:.3f}-{hi:.3f};"
                f" the re-splits' mean is {at} it"
            )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from pss_drake.calibration.conformal import N_CAL
    from pss_drake.calibration.trajectories import (
        DATA_POLICY,
        DEPLOYED,
        N_CAL_IN_LOOP,
        N_TEST,
        N_TEST_IN_LOOP,
        N_TRAIN,
        N_TRAIN_IN_LOOP,
    )
    from pss_drake.diagrams.calibration import calibrate, calibrate_in_loop, rescore

    from . import writable_folder

    if args.calibration is not None and not args.calibration.is_file():
        raise CliError(f"no calibration file {args.calibration}")
    writable_folder(args.dir)
    predictor = predictor_spec(args, default_log=args.dir / RESPONSES_FILE)
    if args.out is not None:
        writable_folder(args.out.parent)
    try:
        if args.rescore:
            counts = rescore(args.dir, progress=not args.json)
            done, failed = counts["rescored"], counts["failed"]
            say(args, f"rescored {done} trajectories ({failed} failed runs left as they are)")
        common = {
            "seed0": args.seed,
            "delta": args.delta,
            "workers": args.workers,
            "out": args.out,
            "coverage": args.coverage,
            "resplits": args.resplits,
            "predictor": predictor,
            "quantile": args.quantile,
        }
        if args.calibration is None and args.loop == DEPLOYED:
            if args.policy != DATA_POLICY:
                raise ValueError(
                    "--policy is for checking a --calibration FILE; the deployed"
                    " loop runs pss itself"
                )
            figures = calibrate_in_loop(
                args.dir,
                n_train=args.n_train or N_TRAIN_IN_LOOP,
                n_cal=args.n_cal or N_CAL_IN_LOOP,
                n_test=args.n_test or N_TEST_IN_LOOP,
                rounds=args.rounds,
                tolerance=args.tolerance,
                **common,
            )
        else:
            figures = calibrate(
                args.dir,
                n_train=args.n_train or N_TRAIN,
                n_cal=args.n_cal or N_CAL,
                n_test=args.n_test or N_TEST,
                calibration=args.calibration,
                policy=args.policy,
                **common,
            )
    except ValueError as error:
        raise CliError(str(error)) from None
    if args.json:
        say(args, f"calibration: {figures['calibration']}")
    emit(args, figures, _text(figures))
    return 0
