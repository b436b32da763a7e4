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
from pss_drake.calibration.conformal import DELTA, N_CAL
from pss_drake.calibration.files import PER_SCENARIO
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
    N_TEST,
    N_TRAIN,
    TrajectorySpec,
    calibration_from_runs,
    check_closed_loop,
    coverage_by_seed,
    coverage_of_held_out,
    held_out_scores,
    latency_figures,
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
        "episode": {k: row[k] for k in ("safe", "goal_reached", "wall_time", "sim_time")},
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
    """Make a calibration, or check one, and return its figures (``pss-drake calibrate``).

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
    from pss_drake.calibration.conformal import resplit_coverage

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
    figures = {
        "calibration": str(path),
        "predictor": made.settings.get("predictor", "unknown"),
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
    if latencies.get("latency"):
        # The declared latency must cover the compute time measured here (its p99).
        slowest = max(v["p99_ms"] for v in latencies["latency"].values())
        figures["declared_latency_s"] = DECLARED_LATENCY
        figures["p99_within_declared_latency"] = slowest <= 1e3 * DECLARED_LATENCY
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
    held_out = held_out_scores(directory, made, test)
    report = coverage_of_held_out(made, held_out)
    figures["coverage_policy"] = policy
    figures["coverage_predictor"] = trajectory_predictor(predictor)
    figures["held_out"] = latency_figures(directory, test)
    figures["coverage"] = {
        "overall": _coverage_dict(report.overall),
        **{k: _coverage_dict(v) for k, v in report.per_scenario.items()},
    }
    if policy == DATA_POLICY:
        # The calibration scores and the held-out ones, per case seed (in-sample for the
        # former: q_hat was chosen from them).
        pooled = {k: np.concatenate([made.scores[k], held_out.get(k, [])]) for k in made.parts}
        by_seed = coverage_by_seed(made, pooled, range(n_train, n_fit + n_test), seed0)
        figures["coverage_by_seed"] = {
            str(seed): {"covered": c, "n": n} for seed, (c, n) in by_seed.items()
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
        }
    return figures
