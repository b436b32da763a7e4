"""Calibration trajectories as files: the stream of cases, a saved trajectory, the calibration
set they make, and held-out coverage.

Trajectory ``i`` is a fixed function of ``i`` and the first seed (:class:`TrajectorySpec`):
block ``b = i // 30`` uses seed ``seed + b``; inside the block the ten cases of each scenario
interleave (``ceiling_k, stack_k, dominoes_k``), each with a seeded pose variation, so every
prefix of the stream is a draw from the benchmark's case distribution (a third per scenario,
20 % benign). The first ``n_train`` trajectories give sigma, the next ``n_cal`` the scores and
q_hat, the rest are held out for coverage: the split is by whole trajectory.

A trajectory is one closed-loop episode run by a *policy*, the method whose loop it is: the
data policy (:data:`DATA_POLICY`, the PSS chain without a conformal margin) for the
calibration, or ``pss`` with a calibration in the loop for held-out coverage where that
calibration is used. Each is saved as ``DIR/trajectories/NNNNN.npz`` (errors, the event class
of each answer, a JSON metadata string, the answers with the tracks they were made from, and
the true object states they were scored against, so that :func:`rescore_trajectory` can score
it again without running it);
a folder is never mixed across closed loops (:func:`check_closed_loop`). A trajectory whose
episode raised is saved with its traceback and scores +inf (it is never silently dropped).
Running the episodes is :mod:`pss_drake.diagrams.calibration`'s.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pss_drake.calibration.classes import CLASS_RULES, split_by_class
from pss_drake.calibration.conformal import (
    DELTA,
    Coverage,
    coverage_of_counts,
    coverage_of_scores,
    scores,
)
from pss_drake.calibration.files import (
    PER_SCENARIO,
    CalibrationSet,
    calibrate_set,
    calibration_label,
    same_calibration,
)
from pss_drake.calibration.index_set import (
    WORKSPACE_HALF_WIDTH,
    IndexSet,
    left_workspace,
    object_index_set,
    scenario_index_set,
)
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import N_POSES, CaseSpec
from pss_drake.scenarios.registry import SCENARIOS

if TYPE_CHECKING:
    from pss_drake.calibration.records import ObjectTruth

CALIBRATION_SEED = 100
"""First seed of the calibration cases (the benchmark's committed cases use
:data:`~pss_drake.scenarios.registry.CASE_SEED`)."""
CALIBRATION_SEED_SPAN = 100
"""Calibration trajectories draw their cases from seeds ``CALIBRATION_SEED`` onwards, one
seed per 30 trajectories: a stream of up to 3000 stays within this many seeds, which a
benchmark of fresh cases must avoid."""
BLOCK = 30
"""Trajectories per seed: ten cases of each of the three scenarios."""
CASES_PER_SCENARIO = 10
DATA_POLICY = "pss_no_conformal"
"""The closed loop of the trajectories sigma and the scores come from."""
POLICIES = (DATA_POLICY, "pss")
"""Closed loops a trajectory can be run with: the data policy, or the deployed method ``pss``
with the calibration under test in the loop (its disks make the robot stop where the data
policy walks on, so it sees other things)."""
N_TRAIN = 180
"""Training trajectories (sigma) by default: 60 per scenario (how many: docs/experiments.md)."""
N_TEST = 300
"""Held-out trajectories for coverage by default."""
DEPLOYED = "deployed"
LOOPS = (DEPLOYED, DATA_POLICY)
"""The closed loops ``pss-drake calibrate`` calibrates in: the deployed method's own
(:func:`~pss_drake.diagrams.calibration.calibrate_in_loop`), or one pass of the data policy's
(:func:`~pss_drake.diagrams.calibration.calibrate`)."""
N_TRAIN_IN_LOOP = 180
"""Sigma trajectories of each round of the in-loop calibration: 60 per scenario, as in the data
policy's calibration (sigma is a row's largest training error, so fewer training trajectories
make it smaller and the scores heavier-tailed)."""
N_CAL_IN_LOOP = 420
"""Score trajectories of each round: 140 per scenario (q_hat is the 134th of 140 at
delta 0.05)."""
N_TEST_IN_LOOP = 600
"""Held-out trajectories of the in-loop calibration, run with the shipped file in the loop."""
FIXED_POINT_ROUNDS = 2
"""Most in-loop rounds after the start (round 0, the data policy's loop)."""
FIXED_POINT_TOLERANCE = 0.25
"""The rounds stop when every scenario's q_hat changed by less than this fraction of the
previous round's. Two independent draws of one loop (the data policy's, 180 + 560
trajectories each, docs/experiments.md) gave q_hat 7 % (ceiling) and 5 % (stack) apart, the
dominoes' 3x: the sampling noise of a round bounds how still a fixed point can look."""


TRAJECTORY_FORMAT = 14
"""Layout of a saved trajectory; files of other formats are refused with a message."""


@dataclass(frozen=True)
class TrajectorySpec:
    """Trajectory ``index`` of the stream that starts at ``seed0``, run by ``policy``
    (:data:`POLICIES`); ``calibration`` is the file the ``pss`` policy runs with."""

    index: int
    seed0: int = CALIBRATION_SEED
    policy: str = DATA_POLICY
    calibration: str | None = None

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; choose from {POLICIES}")
        if (self.policy == "pss") != (self.calibration is not None):
            raise ValueError("the pss policy runs with a calibration file, the data policy without")

    @property
    def seed(self) -> int:
        return self.seed0 + self.index // BLOCK

    @property
    def scenario(self) -> str:
        return SCENARIOS[self.index % len(SCENARIOS)]

    @property
    def case_number(self) -> int:
        return (self.index % BLOCK) // len(SCENARIOS)

    @property
    def pose_index(self) -> int:
        rng = np.random.default_rng([self.seed, self.case_number, self.index % len(SCENARIOS)])
        return int(rng.integers(N_POSES))

    def closed_loop(self) -> dict:
        """What a trajectory file records of its closed loop: the policy and the calibration's
        :func:`~pss_drake.calibration.files.calibration_label`."""
        label = None if self.calibration is None else calibration_label(self.calibration)
        return {"policy": self.policy, "calibration": label}


@lru_cache(maxsize=4)
def _cases(scenario: str, seed: int) -> tuple[CaseSpec, ...]:
    return tuple(registry.scenario(scenario).generate_cases(seed))


def trajectory_case(spec: TrajectorySpec) -> CaseSpec:
    """The case trajectory ``spec`` runs."""
    cases = _cases(spec.scenario, spec.seed)
    if len(cases) != CASES_PER_SCENARIO:
        raise RuntimeError(f"{spec.scenario} seed {spec.seed} gave {len(cases)} cases")
    return cases[spec.case_number]


def trajectory_path(directory: Path, index: int) -> Path:
    return Path(directory) / "trajectories" / f"{index:05d}.npz"


def save_trajectory(
    directory: Path,
    errors: np.ndarray | None,
    meta: dict,
    classes: np.ndarray | None = None,
    answers: str | None = None,
    truth: ObjectTruth | None = None,
) -> Path:
    """Save one trajectory in one step (``errors``, ``classes``, ``answers`` and ``truth``
    None for a failed one); ``answers`` is
    :func:`~pss_drake.calibration.records.answers_to_json` of its run and ``truth`` the true
    object states it was scored against, so that :func:`rescore_trajectory` can score it
    again after a change to the scoring or the class rules without running the episode."""
    path = trajectory_path(directory, meta["index"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    array = np.zeros(0) if errors is None else errors.astype(np.float32)
    labels = np.zeros(0, dtype=np.int8) if classes is None else classes.astype(np.int8)
    meta = {**meta, "format": TRAJECTORY_FORMAT, "class_rules": CLASS_RULES}
    states = {}
    if truth is not None:
        meta["truth_ids"] = list(truth.object_ids)
        states = {"truth_times": truth.times, "truth_xy": truth.xy, "truth_lowest": truth.lowest}
    np.savez_compressed(
        tmp, errors=array, classes=labels, meta=json.dumps(meta), answers=answers or "", **states
    )
    tmp.replace(path)
    return path


@dataclass(frozen=True, eq=False)
class RecordedRun:
    """What a saved trajectory recorded of its run (:func:`load_recorded_run`): ``meta``,
    the answers (``records``, with the tracks each was made from), the ``inventory`` and
    ``region`` they were scored with, the ``truth``, and the JSON the answers were saved as."""

    meta: dict
    records: tuple
    inventory: tuple
    region: tuple | None
    truth: ObjectTruth
    answers_json: str


def load_recorded_run(path: Path) -> RecordedRun | None:
    """The answers and truth a saved trajectory recorded (:func:`save_trajectory`); None for a
    failed trajectory. Raises ``ValueError`` for a file that recorded no truth (made before
    truth was kept: run it again)."""
    from pss_drake.calibration.records import (  # records needs MuJoCo; only this does
        ObjectTruth,
        answers_from_json,
    )

    with np.load(path) as f:
        meta = json.loads(str(f["meta"]))
        if meta.get("error"):
            return None
        if "truth_xy" not in f.files or not str(f["answers"]):
            raise ValueError(
                f"{path} did not record its answers and truth, so it cannot be scored again;"
                " delete the trajectory folder and run `pss-drake calibrate` again"
            )
        truth = ObjectTruth(
            tuple(meta["truth_ids"]),
            np.asarray(f["truth_times"], dtype=float),
            np.asarray(f["truth_xy"], dtype=float),
            np.asarray(f["truth_lowest"], dtype=float),
        )
        answers = str(f["answers"])
    records, inventory, region = answers_from_json(answers)
    return RecordedRun(meta, records, inventory, region, truth, answers)


def rescore_trajectory(path: Path) -> bool:
    """Score a saved trajectory again with this code's scoring and class rules from the
    answers and truth it recorded (:func:`load_recorded_run`), and save it in this code's
    format; False (and nothing written) for a failed trajectory. Raises ``ValueError`` for a
    file that recorded no truth."""
    from pss_drake.calibration.records import (
        answers_to_json,
        trajectory_classes,
        trajectory_errors,
    )

    run = load_recorded_run(path)
    if run is None:
        return False
    index_set = object_index_set(run.meta["scenario"])
    # The workspace's width is this code's index set (its length is the case's route).
    region = run.region
    if region is not None:
        region = (region[0], region[1], WORKSPACE_HALF_WIDTH)
    errors = trajectory_errors(run.records, run.truth, run.inventory, index_set, region=region)
    classes = trajectory_classes(run.records, run.inventory, index_set, region=region)
    answers = answers_to_json(run.records, run.inventory, region)
    save_trajectory(path.parent.parent, errors, run.meta, classes, answers, run.truth)
    return True


def load_trajectory(path: Path) -> tuple[np.ndarray | None, np.ndarray | None, dict]:
    """``(errors, classes, meta)`` of a saved trajectory (arrays None for a failed one).
    Raises ``ValueError`` for a file of another format (:data:`TRAJECTORY_FORMAT`), or one
    whose classes were filed by other class rules than this code's
    (:data:`~pss_drake.calibration.classes.CLASS_RULES`)."""
    with np.load(path) as f:
        meta = json.loads(str(f["meta"]))
        if meta.get("format") != TRAJECTORY_FORMAT:
            raise ValueError(
                f"{path} is a calibration trajectory of format {meta.get('format', 1)}, this "
                f"code reads format {TRAJECTORY_FORMAT}; delete the trajectory folder and run "
                "`pss-drake calibrate` again"
            )
        if meta.get("error"):
            return None, None, meta
        if meta.get("class_rules") != CLASS_RULES:
            raise ValueError(
                f"{path} was classified by class rules {meta.get('class_rules')}, this code "
                f"files answers by rules {CLASS_RULES}; delete the trajectory folder and run "
                "`pss-drake calibrate` again"
            )
        return np.asarray(f["errors"], dtype=float), np.asarray(f["classes"]), meta


def check_closed_loop(directory: Path, indices: Iterable[int], spec: TrajectorySpec) -> None:
    """Raise ``ValueError`` if a trajectory of ``indices`` that ``directory`` holds was run
    with another closed loop than ``spec``'s (policy, and for ``pss`` the calibration's
    contents)."""
    want = spec.closed_loop()
    for i in indices:
        path = trajectory_path(directory, i)
        if not path.exists():
            continue
        meta = load_trajectory(path)[2]
        got = {"policy": meta.get("policy", DATA_POLICY), "calibration": meta.get("calibration")}
        if got["policy"] != want["policy"] or not same_calibration(
            got["calibration"], want["calibration"]
        ):
            raise ValueError(
                f"{path} was run with policy {got['policy']}"
                + (f" and calibration {got['calibration']}" if got["calibration"] else "")
                + f", not {want['policy']}"
                + (f" and calibration {want['calibration']}" if want["calibration"] else "")
                + "; use another --dir for each closed loop"
            )


def censor_after_contact(
    errors: np.ndarray, index_set: IndexSet, contact_time: float | None
) -> np.ndarray:
    """``errors`` (object, observation, future) of one trajectory with every entry whose
    future time ``t_k + s`` lies after ``contact_time`` (the robot's first contact with a
    hazard; None: the run was safe) made NaN, no entry.

    The world model has no robot in it, so it cannot foresee what the robot's touch does to
    what it touches. The occupancy is there so that the first contact does not happen; after
    it the episode counts as unsafe whatever the forecast. With the entries after it left
    out, the coverage a calibration states is that every object was inside its disk at every
    entry until the robot first touched a hazard."""
    errors = np.array(errors, dtype=float, copy=True)
    if contact_time is None:
        return errors
    contact = float(contact_time)
    if not np.isfinite(contact):
        raise ValueError(f"the first contact time must be finite or None, got {contact_time!r}")
    at = index_set.observation_times[:, None] + index_set.future_times[None, :]
    errors[:, at > contact + 1e-9] = np.nan
    return errors


def gather(directory: Path, indices: Iterable[int]) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Class-split errors per scenario of the trajectories ``indices``
    (:func:`~pss_drake.calibration.classes.split_by_class`; a failed trajectory: all +inf),
    with the entries after the robot's first hazard contact left out
    (:func:`censor_after_contact`), and their metadata."""
    out: dict[str, list[np.ndarray]] = {s: [] for s in SCENARIOS}
    metas = []
    for i in indices:
        path = trajectory_path(directory, i)
        errors, classes, meta = load_trajectory(path)
        layout = object_index_set(meta["scenario"])
        if errors is None:
            errors = np.full(layout.shape, np.inf)
            classes = np.zeros(errors.shape[:2], dtype=np.int8)
        else:
            if "first_hazard_contact_time" not in meta:
                raise ValueError(f"{path} does not record the robot's first hazard contact")
            errors = censor_after_contact(errors, layout, meta["first_hazard_contact_time"])
        out[meta["scenario"]].append(split_by_class(errors[None], classes[None])[0])
        metas.append(meta)
    arrays = {
        s: np.stack(v) if v else np.zeros((0, *scenario_index_set(s).shape)) for s, v in out.items()
    }
    return arrays, metas


def calibration_from_runs(
    directory: Path,
    *,
    n_train: int,
    n_cal: int,
    seed0: int = CALIBRATION_SEED,
    delta: float = DELTA,
    predictor: str = "world_model",
    quantile: str = PER_SCENARIO,
    first: int = 0,
    policy: str = DATA_POLICY,
    calibration: str | Path | None = None,
    more_settings: Mapping | None = None,
) -> CalibrationSet:
    """The calibration set of trajectories ``first … first + n_train - 1`` (sigma) and the
    ``n_cal`` after them (scores, q_hat) saved in ``directory``: sigma per object and event
    class, each row's largest training error over all its times, q_hat as ``quantile`` says
    (:mod:`~pss_drake.calibration.files`), the entries
    after the robot's first hazard contact left out of both; ``predictor``: the backend the
    trajectories asked, as its settings record it; ``policy`` and ``calibration``: the closed
    loop they were run in (the data policy, or ``pss`` with that file in the loop), recorded
    in the settings with ``more_settings``. Raises ``ValueError`` for a trajectory run with
    another closed loop."""
    calibration = None if calibration is None else str(calibration)
    fit = range(first, first + n_train + n_cal)
    check_closed_loop(directory, fit, TrajectorySpec(first, seed0, policy, calibration))
    train, train_meta = gather(directory, fit[:n_train])
    cal, cal_meta = gather(directory, fit[n_train:])
    failed = sum(m.get("error") is not None for m in (*train_meta, *cal_meta))
    settings = {
        "predictor": predictor,
        "data_policy": policy,
        "in_loop_calibration": None if calibration is None else calibration_label(calibration),
        "first_seed": seed0,
        "first_index": first,
        "n_train": n_train,
        "n_cal": n_cal,
        "failed_trajectories": failed,
        "sigma": "per object and event class, its largest training error over all its times",
        "after_contact": "censored",
        "split": "by whole trajectory: the first n_train of the stream train sigma, the next "
        "n_cal give the scores",
        "quantile": quantile,
        "workspace_half_width": WORKSPACE_HALF_WIDTH,
        "command": f"pss-drake calibrate --n-train {n_train} --n-cal {n_cal} --seed {seed0}"
        f" --quantile {quantile}",
        **(more_settings or {}),
    }
    index_sets = {s: scenario_index_set(s) for s in SCENARIOS}
    return calibrate_set(train, cal, index_sets, delta=delta, settings=settings, quantile=quantile)


@dataclass(frozen=True)
class CoverageReport:
    """Empirical joint coverage, over all held-out trajectories and per scenario."""

    overall: Coverage
    per_scenario: dict[str, Coverage]


def held_out_scores(
    directory: Path, calibration: CalibrationSet, indices: Iterable[int]
) -> dict[str, np.ndarray]:
    """The scores of held-out trajectories ``indices`` per scenario, each on its part's sigma
    (scenarios without any left out), scored as the calibration was."""
    test, _ = gather(directory, indices)
    out = {}
    for s, errors in test.items():
        if errors.shape[0]:
            part = calibration.part(s)
            out[s] = scores(errors, part.sigma, part.index_set.mask)
    return out


def coverage_by_seed(
    calibration: CalibrationSet,
    by_part: Mapping[str, np.ndarray],
    indices: Iterable[int],
    seed0: int,
) -> dict[int, tuple[int, int]]:
    """Per case seed, ``(covered, n)`` of the trajectories ``indices`` under the
    calibration's q_hat of their part; ``by_part[scenario]`` are the scores of the
    trajectories of ``indices`` of that scenario, in index order (as :func:`gather` and
    :func:`held_out_scores` give them). Trajectories of one seed share its cases' draw;
    coverage that drifts across seeds says the seeds' trajectories are not alike, which
    split-level re-splits cannot show."""
    taken = dict.fromkeys(by_part, 0)
    out: dict[int, tuple[int, int]] = {}
    for i in indices:
        spec = TrajectorySpec(i, seed0)
        r = float(np.asarray(by_part[spec.scenario])[taken[spec.scenario]])
        taken[spec.scenario] += 1
        covered, n = out.get(spec.seed, (0, 0))
        out[spec.seed] = (covered + int(r <= calibration.part_q_hat(spec.scenario)), n + 1)
    return dict(sorted(out.items()))


def coverage_of_held_out(
    calibration: CalibrationSet, held_out: Mapping[str, np.ndarray]
) -> CoverageReport:
    """Empirical joint coverage of held-out scores (:func:`held_out_scores`): a score within
    the calibration's q_hat, per scenario and over all."""
    per = {s: coverage_of_scores(r, calibration.part_q_hat(s)) for s, r in held_out.items()}
    overall = coverage_of_counts(
        sum(c.covered for c in per.values()), sum(c.n for c in per.values())
    )
    return CoverageReport(overall, per)


def latency_figures(directory: Path, indices: Iterable[int]) -> dict:
    """The predictor's compute time per answer (median and p95 per scenario, ms), and the
    invalid answers, over the saved trajectories ``indices``."""
    by_scenario: dict[str, list[float]] = {}
    invalid = answers = failed = 0
    for i in indices:
        _, _, meta = load_trajectory(trajectory_path(directory, i))
        if meta.get("error"):
            failed += 1
            continue
        by_scenario.setdefault(meta["scenario"], []).extend(meta["latencies"])
        invalid += meta["invalid"]
        answers += len(meta["latencies"])
    latency = {
        s: {
            "median_ms": 1e3 * float(np.median(v)),
            "p95_ms": 1e3 * float(np.percentile(v, 95)),
            "p99_ms": 1e3 * float(np.percentile(v, 99)),
            "n": len(v),
        }
        for s, v in by_scenario.items()
    }
    return {"latency": latency, "invalid_answers": invalid, "answers": answers, "failed": failed}


def left_workspace_figures(directory: Path, indices: Iterable[int]) -> dict:
    """Of the saved trajectories ``indices`` that record the robot's largest offset from the
    route line (format 14 files made before did not), how many took its body out of the
    workspace's band (:func:`~pss_drake.calibration.index_set.left_workspace`)."""
    offsets = []
    for i in indices:
        _, _, meta = load_trajectory(trajectory_path(directory, i))
        offset = (meta.get("episode") or {}).get("max_route_offset")
        if offset is not None:
            offsets.append(offset)
    left = int(np.count_nonzero(left_workspace(offsets))) if offsets else 0
    return {"n": len(offsets), "left": left}


def episode_figures(directory: Path, indices: Iterable[int]) -> dict:
    """Per scenario, how the episodes of the saved trajectories ``indices`` went: ``n``, how
    many were safe and how many reached the goal (failed runs left out). A loop whose robot
    is struck has its entries after the contact left out of the scores (:func:`gather`), so
    these say how much of each loop's aftermath the calibration sees."""
    out: dict[str, dict[str, int]] = {}
    for i in indices:
        _, _, meta = load_trajectory(trajectory_path(directory, i))
        episode = meta.get("episode")
        if meta.get("error") or not episode:
            continue
        row = out.setdefault(meta["scenario"], {"n": 0, "safe": 0, "goal": 0})
        row["n"] += 1
        row["safe"] += int(bool(episode["safe"]))
        row["goal"] += int(bool(episode["goal_reached"]))
    return out
