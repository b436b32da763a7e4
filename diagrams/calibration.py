"""Calibration trajectories as episodes, run and saved (the files and the calibration they
make are :mod:`pss_drake.calibration.trajectories`).

A trajectory's episode is its policy's (:data:`POLICY_METHODS`), with the backend's answers
recorded (:class:`~pss_drake.diagrams.methods.Recorded`) and the world's state logged every
0.1 s, run over the whole horizon (it does not stop at the goal). Afterwards the answers are
scored against where the objects truly went (:mod:`pss_drake.calibration.records`) and the
trajectory is saved.

The backend is the policy's own (the world model) unless a ``predictor`` spec is given
(:class:`~pss_drake.diagrams.methods.Vlm`, :class:`~pss_drake.diagrams.methods.Replay`): a
calibration of the paper's VLM is ``pss-drake calibrate --predictor vlm --checkpoint DIR``.
Each trajectory records the backend it ran (``predictor``), and a folder of trajectories run
with another one is refused.
"""

from __future__ import annotations

import math
import shutil
import traceback
from collections.abc import Iterable
from concurrent.futures import as_completed
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from pss_drake.calibration import workspace
from pss_drake.calibration.conformal import DELTA, N_CAL, q_hat
from pss_drake.calibration.files import PER_SCENARIO, calibration_label
from pss_drake.calibration.index_set import object_index_set
from pss_drake.calibration.records import (
    TRUTH_PERIOD,
    ObjectTruth,
    RecordingPredictor,
    answers_to_json,
    object_truth,
    trajectory_classes,
    trajectory_errors,
)
from pss_drake.calibration.trajectories import (
    BLOCK,
    CALIBRATION_SEED,
    DATA_POLICY,
    FIXED_POINT_ROUNDS,
    FIXED_POINT_TOLERANCE,
    N_CAL_IN_LOOP,
    N_TEST,
    N_TEST_IN_LOOP,
    N_TRAIN,
    N_TRAIN_IN_LOOP,
    TrajectorySpec,
    calibration_from_runs,
    check_closed_loop,
    coverage_by_seed,
    coverage_of_held_out,
    episode_figures,
    held_out_scores,
    latency_figures,
    left_workspace_figures,
    load_trajectory,
    rescore_trajectory,
    save_trajectory,
    trajectory_case,
    trajectory_path,
)
from pss_drake.knowledge import SceneKnowledge
from pss_drake.prediction_updates import DECLARED_LATENCY
from pss_drake.scenarios.registry import SCENARIOS

from .batch import FolderLock, process_pool, runs_in_process
from .episode import Episode, add_episode, run_episode
from .methods import (
    METHODS,
    BackupCbf,
    MethodSpec,
    PredictedOccupancy,
    Recorded,
    WorldModel,
    predictor_label,
)

POLICY_METHODS: dict[str, MethodSpec] = {
    DATA_POLICY: MethodSpec(
        DATA_POLICY,
        PredictedOccupancy(WorldModel(), calibration=None),
        BackupCbf(),
        description="the calibration's data policy: the PSS chain without a conformal margin,"
        " filtered by the paper's Backup CBF",
    ),
    "pss": METHODS["pss"],
}
"""The method each trajectory policy runs. The data policy is ``pss_no_conformal``'s chain
with the paper's filter, without the PSS methods' held rows (the shipped calibration's
trajectories were run so); ``pss`` runs as the benchmark does, with the calibration under
test in the loop."""
IN_PROCESS_TRAJECTORIES = 20
"""With one worker, up to this many pending trajectories run in this process; more run in a
fresh subprocess per group (:func:`~pss_drake.diagrams.batch.runs_in_process`)."""


def trajectory_method(spec: TrajectorySpec, predictor: Any = None) -> MethodSpec:
    """The method trajectory ``spec`` runs, its backend's answers recorded; ``predictor``: a
    backend spec in place of the policy's own (None: the policy's)."""
    chosen = POLICY_METHODS[spec.policy]
    if spec.calibration is not None:
        chosen = chosen.with_calibration(spec.calibration)
    backend = chosen.occupancy.predictor if predictor is None else predictor
    occupancy = replace(chosen.occupancy, predictor=Recorded(backend))
    return replace(chosen, occupancy=occupancy)


def trajectory_predictor(predictor: Any = None) -> str:
    """What a trajectory records of its backend (the policies' own: ``world_model``)."""
    return predictor_label(WorldModel() if predictor is None else predictor)


def run_trajectory(
    spec: TrajectorySpec, predictor: Any = None
) -> tuple[np.ndarray, np.ndarray, dict, str, ObjectTruth]:
    """Run one calibration trajectory: its error entries
    (:func:`~pss_drake.calibration.records.trajectory_errors`), the event class of each answer
    (:func:`~pss_drake.calibration.records.trajectory_classes`), metadata, and the answers
    with what they were made from (:func:`~pss_drake.calibration.records.answers_to_json`),
    and the true object states they were scored against.
    ``predictor``: a backend spec in place of the policy's own world model."""
    case = trajectory_case(spec)
    builder = DiagramBuilder()
    method_spec = trajectory_method(spec, predictor)
    parts = add_episode(builder, case, method_spec, pose_index=spec.pose_index)
    log = LogVectorOutput(
        parts.station.GetOutputPort("state"), builder, publish_period=TRUTH_PERIOD
    )
    episode = Episode.from_builder(builder, parts)
    logged = {}

    def read_log(root) -> None:
        sink = log.FindLog(root)  # FindLog takes the root context
        logged["times"] = np.array(sink.sample_times())
        logged["states"] = np.array(sink.data()).T

    # Simulate a little past the horizon so the state at the horizon is logged too.
    row = run_episode(
        episode, horizon=case.horizon + 0.5 * TRUTH_PERIOD, stop_at_goal=False, on_finish=read_log
    )
    times, states = logged["times"], logged["states"]
    if times.size == 0 or times[-1] < case.horizon - 1e-6:
        raise RuntimeError(f"the episode ended at {times[-1] if times.size else 0} s")
    model = parts.station.world.model
    objects = parts.scene.objects
    truth = object_truth(model, objects, times, states)
    index_set = object_index_set(case.scenario)
    recording: RecordingPredictor = parts.perception.predictor.predictor
    # Scored with the inventory the episode's occupancy uses: the information contract's.
    inventory = SceneKnowledge.of(case.scenario, objects).objects
    region = workspace(case)
    errors = trajectory_errors(recording.records, truth, inventory, index_set, region=region)
    classes = trajectory_classes(recording.records, inventory, index_set, region=region)
    answers = answers_to_json(recording.records, inventory, region)
    meta = {
        "index": spec.index,
        "seed": spec.seed,
        "scenario": case.scenario,
        "case_id": case.case_id,
        "hazardous": case.hazardous,
        "pose_index": spec.pose_index,
        **spec.closed_loop(),
        "predictor": trajectory_predictor(predictor),
        "episode": {
            k: row[k] for k in ("safe", "goal_reached", "wall_time", "sim_time", "max_route_offset")
        },
        "first_hazard_contact_time": row["first_hazard_contact_time"],
        "latencies": [r.latency for r in recording.records],
        "invalid": sum(not r.prediction.valid for r in recording.records),
        "error": None,
    }
    return errors, classes, meta, answers, truth


def _run_and_save(
    directory: str,
    indices: list[int],
    seed0: int,
    policy: str = DATA_POLICY,
    calibration: str | None = None,
    predictor: Any = None,
) -> list[dict]:
    metas = []
    for index in indices:
        spec = TrajectorySpec(index, seed0, policy, calibration)
        try:
            errors, classes, meta, answers, truth = run_trajectory(spec, predictor)
        except Exception as error:  # noqa: BLE001 - a failed trajectory is recorded, not dropped
            errors = classes = answers = truth = None
            meta = {
                "index": index,
                "seed": spec.seed,
                "scenario": spec.scenario,
                **spec.closed_loop(),
                "predictor": trajectory_predictor(predictor),
                "error": "".join(traceback.format_exception(error))[-4000:],
            }
        save_trajectory(Path(directory), errors, meta, classes, answers, truth)
        metas.append(meta)
    return metas


def generate(
    directory: Path,
    indices: Iterable[int],
    *,
    seed0: int = CALIBRATION_SEED,
    workers: int = 2,
    policy: str = DATA_POLICY,
    calibration: Path | str | None = None,
    progress: bool = True,
    predictor: Any = None,
) -> list[dict]:
    """Run the trajectories of ``indices`` that ``directory`` does not hold yet, with
    ``policy`` (:data:`~pss_drake.calibration.trajectories.POLICIES`; ``pss`` with the
    ``calibration`` file) asking ``predictor`` (a backend spec; None: the policy's world
    model), and return their metadata. Raises ``ValueError`` before running any if one it
    holds was run with another closed loop or backend, and
    :class:`~pss_drake.diagrams.batch.ResultsFolderError` if another run holds the folder."""
    calibration = None if calibration is None else str(calibration)
    indices = list(indices)
    Path(directory).mkdir(parents=True, exist_ok=True)
    with FolderLock(Path(directory)):
        return _generate(
            directory, indices, seed0, workers, policy, calibration, progress, predictor
        )


def rescore(directory: Path, progress: bool = True) -> dict[str, int]:
    """Score every trajectory ``directory`` holds again with this code's scoring and class
    rules, from the answers and truth each recorded
    (:func:`~pss_drake.calibration.trajectories.rescore_trajectory`): after a change to
    either, the trajectories need not be run again. Returns the counts of ``rescored`` and
    ``failed`` (trajectories whose episode raised, left as they are). Raises ``ValueError``
    for a file that recorded no truth."""
    from tqdm import tqdm

    paths = sorted((Path(directory) / "trajectories").glob("[0-9]*.npz"))
    counts = {"rescored": 0, "failed": 0}
    with FolderLock(Path(directory)):
        for path in tqdm(paths, desc="rescoring trajectories", disable=not progress):
            counts["rescored" if rescore_trajectory(path) else "failed"] += 1
    return counts


def check_predictor(directory: Path, indices: Iterable[int], predictor: Any = None) -> None:
    """Raise ``ValueError`` if a trajectory of ``indices`` that ``directory`` holds asked
    another backend than ``predictor`` (a trajectory without the record asked the world
    model)."""
    want = trajectory_predictor(predictor)
    for i in indices:
        path = trajectory_path(directory, i)
        if not path.exists():
            continue
        got = load_trajectory(path)[2].get("predictor", trajectory_predictor())
        if got != want:
            raise ValueError(
                f"{path} was run with predictor {got}, not {want}; use another --dir for each"
                " predictor"
            )


def _generate(
    directory, indices, seed0, workers, policy, calibration, progress, predictor=None
) -> list[dict]:
    from tqdm import tqdm

    check_closed_loop(directory, indices, TrajectorySpec(0, seed0, policy, calibration))
    check_predictor(directory, indices, predictor)
    pending = [i for i in indices if not trajectory_path(directory, i).exists()]
    # The trajectories of one (seed, scenario) run in one task: their cases are made once.
    groups: dict[tuple[int, int], list[int]] = {}
    for i in sorted(pending):
        groups.setdefault((i // BLOCK, i % len(SCENARIOS)), []).append(i)
    metas: list[dict] = []
    bar = tqdm(total=len(pending), desc="calibration trajectories", disable=not progress)
    if runs_in_process(workers, len(pending), IN_PROCESS_TRAJECTORIES):
        for group in groups.values():
            metas.extend(
                _run_and_save(str(directory), group, seed0, policy, calibration, predictor)
            )
            bar.update(len(group))
        bar.close()
        return metas
    # A fresh process per group: each episode leaves ~100 MB behind (runs_in_process).
    with process_pool(max(workers, 1), max_tasks_per_child=1) as pool:
        futures = {
            pool.submit(_run_and_save, str(directory), g, seed0, policy, calibration, predictor): g
            for g in groups.values()
        }
        for future in as_completed(futures):
            metas.extend(future.result())
            bar.update(len(futures[future]))
    bar.close()
    return metas


def _coverage_dict(c) -> dict:
    return {
        "n": c.n,
        "covered": c.covered,
        "rate": c.rate,
        "interval": [c.lower, c.upper],
        "confidence": c.confidence,
    }


def _file_figures(made, path: Path, latencies: dict) -> dict:
    """What ``calibrate`` reports of a calibration file ``made`` saved at ``path``."""
    figures = {
        "calibration": str(path),
        "predictor": made.settings.get("predictor", "unknown"),
        "data_policy": made.settings.get("data_policy", DATA_POLICY),
        "q_hat": made.q_hat,
        "quantile": made.quantile,
        "q_hat_per_scenario": {k: made.part_q_hat(k) for k in made.parts},
        "n_cal": made.n_cal,
        "n_train": dict(made.n_train),
        "delta": made.delta,
        "scores_per_part": {
            k: {
                "n": int(np.size(v)),
                "median": float(np.median(v)) if np.size(v) else None,
                "infinite": int(np.count_nonzero(np.isinf(v))),
            }
            for k, v in made.scores.items()
        },
        **latencies,
    }
    if "fixed_point" in made.settings:
        figures["fixed_point"] = made.settings["fixed_point"]
    if latencies.get("latency"):
        # The declared latency must cover the compute time measured here (its p99).
        slowest = max(v["p99_ms"] for v in latencies["latency"].values())
        figures["declared_latency_s"] = DECLARED_LATENCY
        figures["p99_within_declared_latency"] = slowest <= 1e3 * DECLARED_LATENCY
    return figures


def _coverage_figures(
    made,
    folder: Path,
    test: range,
    policy: str,
    predictor: Any,
    resplits: int,
    by_seed: tuple[range, int] | None,
) -> dict:
    """Held-out coverage of ``made`` over trajectories ``test`` saved in ``folder`` (run by
    ``policy``), its re-splits with the calibration's own scores (``resplits`` K > 0), and,
    with ``by_seed`` ``(indices of the calibration's scores, seed0)``, coverage per case seed
    of the calibration's scores and the held-out ones."""
    from pss_drake.calibration.conformal import resplit_coverage

    held_out = held_out_scores(folder, made, test)
    report = coverage_of_held_out(made, held_out)
    figures = {
        "coverage_policy": policy,
        "coverage_predictor": trajectory_predictor(predictor),
        "held_out": latency_figures(folder, test),
        "held_out_left_workspace": left_workspace_figures(folder, test),
        "coverage": {
            "overall": _coverage_dict(report.overall),
            **{k: _coverage_dict(v) for k, v in report.per_scenario.items()},
        },
        # The q_hat the held-out scores would give on the calibration's sigma: at a fixed
        # point of the in-loop calibration, close to the calibration's own.
        "held_out_q_hat": {
            k: float(q_hat(v, made.delta)) for k, v in held_out.items() if np.size(v)
        },
    }
    if by_seed is not None:
        # The calibration's own scores (in-sample: q_hat was chosen from them) and the
        # held-out ones, per case seed; the scores' trajectories precede the held-out ones.
        score_indices, seed0 = by_seed
        pooled = {k: np.concatenate([made.scores[k], held_out.get(k, [])]) for k in made.parts}
        seeds = coverage_by_seed(made, pooled, [*score_indices, *test], seed0)
        figures["coverage_by_seed"] = {
            str(seed): {"covered": c, "n": n} for seed, (c, n) in seeds.items()
        }
    if resplits:
        resplit = resplit_coverage(
            made.scores,
            held_out,
            delta=made.delta,
            n_resplits=resplits,
            per_part=made.quantile == PER_SCENARIO,
        )
        lo, hi = resplit.quantiles()
        figures["resplit_coverage"] = {
            "resplits": resplits,
            "n_cal": resplit.n_cal,
            "n_test": resplit.n_test,
            "mean": resplit.mean,
            "p05": lo,
            "p95": hi,
            "below_target": resplit.below_target,
            # Split conformal's mean coverage lies in [1 - delta, 1 - delta + 1/(n + 1)],
            # n the scores each q_hat is ranked among (per scenario: the smallest part's).
            "theory": theory_band(made),
        }
    return figures


def theory_band(made) -> list[float]:
    """The mean coverage split conformal gives exchangeable scores: at least ``1 - delta``,
    at most ``1 - delta + 1 / (n + 1)``, n the calibration scores each q_hat is ranked among
    (per scenario: the smallest part's count, the widest band)."""
    n = (
        min(int(np.size(v)) for v in made.scores.values())
        if made.quantile == PER_SCENARIO
        else sum(int(np.size(v)) for v in made.scores.values())
    )
    return [1.0 - made.delta, min(1.0, 1.0 - made.delta + 1.0 / (n + 1))]


def calibrate(
    directory: Path,
    *,
    n_train: int = N_TRAIN,
    n_cal: int = N_CAL,
    n_test: int = N_TEST,
    seed0: int = CALIBRATION_SEED,
    delta: float = DELTA,
    workers: int = 2,
    out: Path | None = None,
    calibration: Path | None = None,
    coverage: bool = False,
    resplits: int = 0,
    policy: str = DATA_POLICY,
    progress: bool = True,
    predictor: Any = None,
    quantile: str = PER_SCENARIO,
) -> dict:
    """Make a calibration in the data policy's loop, or check one, and return its figures
    (``pss-drake calibrate --loop data_policy``; the deployed loop is
    :func:`calibrate_in_loop`).

    Without ``calibration``: run (or reuse) trajectories ``0 … n_train + n_cal - 1`` of the
    data policy in ``directory`` and save the calibration they make to ``out`` (default
    ``directory/calibration.json``). With ``calibration`` (a file), check that file instead.
    ``coverage`` also runs the ``n_test`` held-out trajectories after them, by ``policy``
    (``pss`` runs them with ``calibration`` in the loop), and reports joint coverage per
    scenario and over all; ``resplits`` K > 0 adds the spread of coverage over K random
    re-splits of the calibration and held-out scores (data-policy trajectories only).
    ``predictor``: the backend every trajectory asks (a spec such as
    :class:`~pss_drake.diagrams.methods.Vlm`; None: the policies' world model).
    ``quantile``: q_hat per scenario (default) or one joint q_hat
    (:mod:`~pss_drake.calibration.files`). Raises ``ValueError`` for settings that do not fit
    together."""
    from pss_drake.calibration import load_calibration, save_calibration

    if resplits and not coverage:
        raise ValueError("re-splits need the held-out coverage")
    if policy != DATA_POLICY and (calibration is None or not coverage or resplits):
        raise ValueError(
            f"policy {policy} runs held-out trajectories with a calibration in the loop: it needs"
            " a calibration file and the coverage, and takes no re-splits (the calibration's own"
            " scores come from the data policy)"
        )
    n_fit = n_train + n_cal
    test = range(n_fit, n_fit + n_test)
    if calibration is None:
        generate(
            directory,
            range(n_fit),
            seed0=seed0,
            workers=workers,
            progress=progress,
            predictor=predictor,
        )
        made = calibration_from_runs(
            directory,
            n_train=n_train,
            n_cal=n_cal,
            seed0=seed0,
            delta=delta,
            predictor=trajectory_predictor(predictor),
            quantile=quantile,
        )
        path = save_calibration(out or Path(directory) / "calibration.json", made)
        latencies = latency_figures(directory, range(n_fit))
    else:
        made, path = load_calibration(calibration), Path(calibration)
        latencies = {}
    figures = _file_figures(made, path, latencies)
    if not coverage:
        return figures
    in_loop = None if policy == DATA_POLICY else calibration
    generate(
        directory,
        test,
        seed0=seed0,
        workers=workers,
        policy=policy,
        calibration=in_loop,
        progress=progress,
        predictor=predictor,
    )
    by_seed = (range(n_train, n_fit), seed0) if policy == DATA_POLICY else None
    figures.update(_coverage_figures(made, directory, test, policy, predictor, resplits, by_seed))
    return figures


def _json_number(x: float) -> float | str:
    """``x`` as a calibration file's settings hold it (+inf as ``"inf"``)."""
    return "inf" if math.isinf(x) else float(x)


def margins(made) -> dict[str, float]:
    """Per scenario, the conformal margin ``ρ = q_hat·sigma`` of its median index-set row [m]
    (sigma is one value per row): what the disks grow by. A score is an error over sigma, so a
    loop that errs twice as much everywhere trains twice the sigma and gives the same q_hat;
    this shows it."""
    out = {}
    for k in made.parts:
        sigma = np.asarray(made.sigma[k], dtype=float)
        out[k] = made.part_q_hat(k) * float(np.median(sigma.reshape(sigma.shape[0], -1)[:, 0]))
    return out


def q_hat_change(before, after) -> float:
    """The largest relative change of a scenario's q_hat from calibration ``before`` to
    ``after`` (0 for two infinite ones, +inf when one of them is)."""
    changes = []
    for k in after.parts:
        a, b = before.part_q_hat(k), after.part_q_hat(k)
        if math.isinf(a) or math.isinf(b):
            changes.append(0.0 if a == b else math.inf)
        else:
            changes.append(abs(b - a) / a if a > 0 else (0.0 if b == a else math.inf))
    return max(changes)


def _check_round(made, path, n_train, n_cal, seed0, first, delta, quantile, rule) -> None:
    """Raise ``ValueError`` if the round file ``made`` (at ``path``) was made with other
    settings than this run's: resuming would mix two calibrations."""
    settings = made.settings
    want = {
        "n_train": n_train,
        "n_cal": n_cal,
        "first_seed": seed0,
        "first_index": first,
        "quantile": quantile,
    }
    got = {k: settings.get(k) for k in want}
    fixed_point = settings.get("fixed_point", {})
    for k in ("rounds_max", "tolerance"):
        want[k], got[k] = rule[k], fixed_point.get(k)
    want["delta"], got["delta"] = delta, made.delta
    if got != want:
        wrong = ", ".join(f"{k} {got[k]}, not {want[k]}" for k in want if got[k] != want[k])
        raise ValueError(
            f"{path} was made with other settings ({wrong}); use another --dir, or the"
            " settings it was made with"
        )


def calibrate_in_loop(
    directory: Path,
    *,
    n_train: int = N_TRAIN_IN_LOOP,
    n_cal: int = N_CAL_IN_LOOP,
    n_test: int = N_TEST_IN_LOOP,
    seed0: int = CALIBRATION_SEED,
    delta: float = DELTA,
    workers: int = 2,
    out: Path | None = None,
    rounds: int = FIXED_POINT_ROUNDS,
    tolerance: float = FIXED_POINT_TOLERANCE,
    coverage: bool = True,
    resplits: int = 0,
    progress: bool = True,
    predictor: Any = None,
    quantile: str = PER_SCENARIO,
) -> dict:
    """Calibrate ``pss`` in its own closed loop, to a fixed point (``pss-drake calibrate``,
    the default ``--loop deployed``), and return the figures.

    Round 0 starts it: the data policy's trajectories (no conformal margin in the loop) make
    file 1. Round r ≥ 1 runs ``pss`` with file r in the loop and makes file r + 1 from those
    trajectories. The rounds stop, by a rule fixed before any runs, after the first in-loop
    round whose file changed every scenario's q_hat by less than ``tolerance`` (relative), or
    after ``rounds`` in-loop rounds (the file then says it did not converge). Each round's
    file also records its median margin (:func:`margins`), what the disks grow by. Each round
    runs ``n_train + n_cal`` fresh trajectories of the stream from ``seed0`` (round r:
    indices ``r (n_train + n_cal)`` on), in ``directory/round<r>``, and saves its file as
    ``directory/calibration<r + 1>.json``; the last one is copied to ``out`` (default
    ``directory/calibration.json``) byte for byte. ``coverage``: then ``n_test`` held-out
    trajectories, the indices after the last round's, run by ``pss`` with that file in the
    loop (``directory/held_out``), give its coverage, its re-splits with the last round's
    scores (``resplits`` K > 0; exchangeable with the held-out ones to the extent that the
    last two files are alike, which the rule bounds) and the q_hat they would give
    themselves.

    Resumable: a round whose file exists is not made again (its trajectories, and the next
    round's, were run with that file), and every folder keeps the trajectories it has.
    Raises ``ValueError`` for settings that do not fit together."""
    from pss_drake.calibration import load_calibration, save_calibration

    if rounds < 1:
        raise ValueError("the in-loop calibration needs at least one round in pss's loop")
    if not 0.0 < tolerance < 1.0:
        raise ValueError(f"tolerance must lie strictly between 0 and 1, got {tolerance}")
    if resplits and not coverage:
        raise ValueError("re-splits need the held-out coverage")
    directory = Path(directory)
    n_fit = n_train + n_cal
    rule = {
        "start": f"round 0: the data policy {DATA_POLICY} (no conformal margin in the loop)",
        "rounds_max": rounds,
        "tolerance": tolerance,
        "rule": "stop after the first in-loop round whose file changes every scenario's q_hat"
        " by less than the tolerance (relative), or after rounds_max in-loop rounds",
    }
    history: list[dict] = []
    previous = in_loop = None
    latencies: dict = {}
    for r in range(rounds + 1):
        folder, made_path = directory / f"round{r}", directory / f"calibration{r + 1}.json"
        policy = DATA_POLICY if r == 0 else "pss"
        fit = range(r * n_fit, (r + 1) * n_fit)
        if made_path.is_file():
            made = load_calibration(made_path)
            _check_round(made, made_path, n_train, n_cal, seed0, fit.start, delta, quantile, rule)
        else:
            generate(
                folder,
                fit,
                seed0=seed0,
                workers=workers,
                policy=policy,
                calibration=in_loop,
                progress=progress,
                predictor=predictor,
            )
            made = calibration_from_runs(
                folder,
                n_train=n_train,
                n_cal=n_cal,
                seed0=seed0,
                delta=delta,
                predictor=trajectory_predictor(predictor),
                quantile=quantile,
                first=fit.start,
                policy=policy,
                calibration=in_loop,
                more_settings={
                    # Named within the folder (the folder may move; the digest names the file).
                    "in_loop_calibration": None
                    if in_loop is None
                    else f"{in_loop.name}@{calibration_label(in_loop).rsplit('@', 1)[1]}",
                    "command": f"pss-drake calibrate --loop deployed --n-train {n_train}"
                    f" --n-cal {n_cal} --seed {seed0} --rounds {rounds} --tolerance"
                    f" {tolerance} --quantile {quantile}",
                },
            )
            change = None if previous is None else q_hat_change(previous, made)
            converged = change is not None and change < tolerance
            entry = {
                "round": r,
                "policy": policy,
                "in_loop_calibration": made.settings["in_loop_calibration"],
                "q_hat": {k: _json_number(made.part_q_hat(k)) for k in made.parts},
                "median_margin": {k: _json_number(v) for k, v in margins(made).items()},
                "change": None if change is None else _json_number(change),
            }
            fixed_point = {
                **rule,
                "round": r,
                "history": [*history, entry],
                "converged": converged,
                "stopped": r >= 1 and (converged or r == rounds),
            }
            made = replace(made, settings={**made.settings, "fixed_point": fixed_point})
            save_calibration(made_path, made)
        history = list(made.settings["fixed_point"]["history"])
        latencies = latency_figures(folder, fit)
        if made.settings["fixed_point"]["stopped"]:
            break
        previous, in_loop = made, made_path
    # How each file covered the round it was in the loop of (out of sample: file r was made
    # from round r - 1): what a file made elsewhere is worth where it is used.
    in_own_loop = {}
    episodes = {
        f"round{k}": episode_figures(directory / f"round{k}", range(k * n_fit, (k + 1) * n_fit))
        for k in range(r + 1)
    }
    for k in range(1, r + 1):
        used = load_calibration(directory / f"calibration{k}.json")
        scores_k = held_out_scores(directory / f"round{k}", used, range(k * n_fit, (k + 1) * n_fit))
        report = coverage_of_held_out(used, scores_k)
        in_own_loop[f"calibration{k}"] = {
            "round": k,
            "overall": _coverage_dict(report.overall),
            **{s: _coverage_dict(c) for s, c in report.per_scenario.items()},
        }
    final = directory / f"calibration{r + 1}.json"
    path = Path(out) if out is not None else directory / "calibration.json"
    if path.resolve() != final.resolve():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        shutil.copyfile(final, tmp)
        tmp.replace(path)
    figures = _file_figures(made, path, latencies)
    figures["rounds_coverage"] = in_own_loop
    figures["rounds_episodes"] = episodes
    if not coverage:
        return figures
    test = range((r + 1) * n_fit, (r + 1) * n_fit + n_test)
    held_out = directory / "held_out"
    generate(
        held_out,
        test,
        seed0=seed0,
        workers=workers,
        policy="pss",
        calibration=final,
        progress=progress,
        predictor=predictor,
    )
    by_seed = (range(r * n_fit + n_train, (r + 1) * n_fit), seed0)
    figures.update(_coverage_figures(made, held_out, test, "pss", predictor, resplits, by_seed))
    figures["held_out_episodes"] = episode_figures(held_out, test)
    return figures
