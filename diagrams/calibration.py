"""Conformal calibration runs: calibration trajectories as episodes, and the calibration set.

A calibration trajectory (see :mod:`pss_drake.calibration_runs`) is an episode of the
``pss_no_conformal`` chain (camera, tracker, world-model predictor, no margin: the same
predictions the calibrated method makes; filtered by the paper's Backup CBF, without the PSS
methods' held rows, :func:`~pss_drake.diagrams.pss.pss_filter_config`) on a case drawn
with a fresh seed, run over the whole horizon (it does not stop at the goal), with the
backend's answers recorded and the plant state logged every 0.1 s. Held-out trajectories
can also be run by ``pss`` itself with a calibration in the loop (:data:`POLICIES`), to
measure coverage where the calibration is used; each file records its closed loop, and a
folder is never mixed (:func:`check_closed_loop`).

Trajectory ``i`` is a fixed function of ``i`` and the first seed: block ``b = i // 30`` uses
seed ``seed + b``; inside the block the ten cases of each scenario interleave
(``ceiling_k, stack_k, dominoes_k``), each with a seeded pose variation, so every prefix of
the stream is a draw from the benchmark's case distribution (a third per scenario, 20 %
benign). The first ``n_train`` trajectories give sigma, the next ``n_cal`` the scores and
q_hat, the rest are held out for coverage: the split is by whole trajectory.

Each trajectory is saved as ``DIR/trajectories/NNNNN.npz`` (errors, the event class of each
answer, a JSON metadata string, and the answers with the tracks they were made from, so the
classes can be filed anew when the class rules change: :func:`reclassify`); a rerun reuses
them. A trajectory whose episode raised is
saved with its traceback and scores +inf (it is never silently dropped).
"""

from __future__ import annotations

import json
import traceback
from collections.abc import Iterable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from pydrake.systems.primitives import LogVectorOutput

from pss_drake.calibration_runs import (
    CALIBRATION_SEED,
    TRUTH_PERIOD,
    RecordingPredictor,
    answers_from_json,
    answers_to_json,
    object_truth,
    scenario_index_set,
    trajectory_classes,
    trajectory_errors,
    workspace,
)
from pss_drake.conformal import (
    CLASS_RULES,
    DELTA,
    CalibrationSet,
    IndexSet,
    calibrate_set,
    coverage_of_counts,
    coverage_of_scores,
    q_hat,
    scores,
    split_by_class,
)
from pss_drake.predictors.world_model import WorldModelPredictor
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import N_POSES, CaseSpec, placed_inventory
from pss_drake.scenarios.registry import SCENARIOS

from .batch import runs_in_process
from .episode import build_episode, run_episode
from .methods import calibration_file, calibration_label
from .pss import pss_filter_config, pss_perception

BLOCK = 30
"""Trajectories per seed: ten cases of each of the three scenarios."""
DATA_POLICY = "pss_no_conformal"
"""The closed loop of the trajectories sigma, the scores and held-out coverage come from."""
POLICIES = (DATA_POLICY, "pss")
"""Closed loops a trajectory can be run with: the data policy, or the deployed method ``pss``
with the calibration under test in the loop, for held-out coverage where it is used (its
disks make the robot stop where the data policy walks on, so it sees other things)."""
TRAJECTORY_FORMAT = 12
"""Layout of a saved trajectory: 2 adds the event class of every answer, 3 the class
``unseen`` (an answer for an object not measured yet), 5 the class ``doubtful``, 6 the class
``grounded``, 7 the class ``lost``, 8 the class ``away``
(:func:`~pss_drake.conformal.answer_class`); 9 the world model's landing rule
(:attr:`~pss_drake.predictors.world_model.RolloutConfig.landing`: the same layout, other
answers); 10 a still mechanism answer of an object whose velocity its track does not measure
is doubtful; 11 the answers themselves with the tracks they were made from
(:func:`~pss_drake.calibration_runs.answers_to_json`), so that the classes follow the class
rules (:data:`~pss_drake.conformal.CLASS_RULES`) by :func:`reclassify`, not by a rerun;
12 the time of the robot's first contact with a hazard (``first_hazard_contact_time``, None
for a safe run; :func:`censor_after_contact`). Earlier formats are refused."""
CASES_PER_SCENARIO = 10
IN_PROCESS_TRAJECTORIES = 20
"""With one worker, up to this many pending trajectories run in this process; more run in a
fresh subprocess per group (:func:`~pss_drake.diagrams.batch.runs_in_process`)."""
AFTER_CONTACT = ("scored", "censored")
"""What the scores do with the entries after the robot's first contact with a hazard
(:func:`censor_after_contact`): ``"scored"`` keeps every entry of the index set;
``"censored"`` leaves out those whose future time lies after the contact."""
AFTER_CONTACT_DEFAULT = "censored"
"""How ``pss-drake calibrate`` treats them unless told."""
MIN_SUPPORT = 0
"""By default only a sigma row without any training entry takes its event class's sigma: the
shipped calibration was made so. ``--min-support 10`` (a row with entries from fewer than 10
of a scenario's 60 training trajectories also takes it where larger) was measured on the
recalibration of 2026-12-21 with the tracker's settling rule (not shipped): q_hat 1.56 -> 1.41,
but the stack's sparse lost block rows took the target's lost sigma (3.6 m), the class's
largest (:func:`calibration_from_runs`)."""


@dataclass(frozen=True)
class TrajectorySpec:
    """Trajectory ``index`` of the stream that starts at ``seed0``."""

    index: int
    seed0: int = CALIBRATION_SEED
    policy: str = DATA_POLICY
    calibration: str | None = None
    """The calibration file ``pss`` runs with (the ``pss`` policy only)."""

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


@lru_cache(maxsize=4)
def _cases(scenario: str, seed: int) -> tuple[CaseSpec, ...]:
    return tuple(registry.scenario(scenario).generate_cases(seed))


def trajectory_case(spec: TrajectorySpec) -> CaseSpec:
    cases = _cases(spec.scenario, spec.seed)
    if len(cases) != CASES_PER_SCENARIO:
        raise RuntimeError(f"{spec.scenario} seed {spec.seed} gave {len(cases)} cases")
    return cases[spec.case_number]


def run_trajectory(spec: TrajectorySpec) -> tuple[np.ndarray, np.ndarray, dict, str]:
    """Run one calibration trajectory: its error entries (``trajectory_errors``), the event
    class of each answer (``trajectory_classes``), metadata, and the answers with what they
    were made from (``answers_to_json``, for :func:`reclassify`). The ``pss`` policy runs the
    method as the benchmark does (its calibration's margin and the PSS filter's held rows);
    the answers and errors are recorded the same way."""
    case = trajectory_case(spec)
    recorder: dict = {}

    def make_predictor(ctx):
        recorder["predictor"] = RecordingPredictor(WorldModelPredictor())
        return recorder["predictor"]

    if spec.policy == "pss":
        part = calibration_file(spec.calibration).part(case.scenario)
        chain = pss_perception(make_predictor, calibration=part)
        filter_config = pss_filter_config(case)
    else:
        chain = pss_perception(make_predictor)
        filter_config = None  # the paper's Backup CBF

    def perception(ctx):
        occupancy = chain(ctx)
        recorder["log"] = LogVectorOutput(
            ctx.plant.GetOutputPort("state"), ctx.builder, publish_period=TRUTH_PERIOD
        )
        recorder["ctx"] = ctx
        return occupancy

    episode = build_episode(
        case,
        spec.policy,
        pose_index=spec.pose_index,
        perception=perception,
        filter_config=filter_config,
    )
    logged = {}

    def read_log(root) -> None:
        sink = recorder["log"].FindLog(root)  # FindLog takes the root context
        logged["times"] = np.array(sink.sample_times())
        logged["states"] = np.array(sink.data()).T

    # Simulate a little past the horizon so the state at the horizon is logged too.
    row = run_episode(
        episode,
        horizon=case.horizon + 0.5 * TRUTH_PERIOD,
        stop_at_goal=False,
        on_finish=read_log,
    )
    ctx, times, states = recorder["ctx"], logged["times"], logged["states"]
    if times.size == 0 or times[-1] < case.horizon - 1e-6:
        raise RuntimeError(f"the episode ended at {times[-1] if times.size else 0} s")
    objects = ctx.scene.objects
    truth = object_truth(ctx.model, objects, times, states)
    index_set = scenario_index_set(case.scenario)
    predictor: RecordingPredictor = recorder["predictor"]
    # Scored with the inventory the episode's occupancy uses (placed centres included).
    inventory = placed_inventory(ctx.model, objects)
    region = workspace(case)
    errors = trajectory_errors(predictor.records, truth, inventory, index_set, region=region)
    classes = trajectory_classes(predictor.records, inventory, index_set, region=region)
    answers = answers_to_json(predictor.records, inventory, region)
    meta = {
        "index": spec.index,
        "seed": spec.seed,
        "scenario": case.scenario,
        "case_id": case.case_id,
        "hazardous": case.hazardous,
        "pose_index": spec.pose_index,
        **_policy_meta(spec),
        "episode": {k: row[k] for k in ("safe", "goal_reached", "wall_time", "sim_time")},
        "first_hazard_contact_time": row["first_hazard_contact_time"],
        "latencies": [r.latency for r in predictor.records],
        "invalid": sum(not r.prediction.valid for r in predictor.records),
        "error": None,
    }
    return errors, classes, meta, answers


def _policy_meta(spec: TrajectorySpec) -> dict:
    """What a trajectory file records of its closed loop."""
    label = calibration_label(spec.calibration) if spec.calibration is not None else None
    return {"policy": spec.policy, "calibration": label}


def _closed_loop(meta: dict) -> tuple[str, str | None]:
    """``(policy, calibration label)`` a trajectory was run with (files without them: the
    data policy)."""
    return meta.get("policy", DATA_POLICY), meta.get("calibration")


def trajectory_path(directory: Path, index: int) -> Path:
    return Path(directory) / "trajectories" / f"{index:05d}.npz"


def save_trajectory(
    directory: Path,
    errors: np.ndarray | None,
    meta: dict,
    classes: np.ndarray | None = None,
    answers: str | None = None,
) -> Path:
    """Save one trajectory (``errors``, ``classes`` and ``answers`` None for a failed one);
    ``answers`` is :func:`~pss_drake.calibration_runs.answers_to_json` of its run, which
    :func:`reclassify` reads."""
    path = trajectory_path(directory, meta["index"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    array = np.zeros(0) if errors is None else errors.astype(np.float32)
    labels = np.zeros(0, dtype=np.int8) if classes is None else classes.astype(np.int8)
    meta = {**meta, "format": TRAJECTORY_FORMAT, "class_rules": CLASS_RULES}
    np.savez_compressed(
        tmp, errors=array, classes=labels, meta=json.dumps(meta), answers=answers or ""
    )
    tmp.replace(path)
    return path


def load_trajectory(path: Path) -> tuple[np.ndarray | None, np.ndarray | None, dict]:
    """``(errors, classes, meta)`` of a saved trajectory (arrays None for a failed one).
    Raises ``ValueError`` for a file of another format (:data:`TRAJECTORY_FORMAT`), or one
    whose classes were filed by other class rules than this code's
    (:data:`~pss_drake.conformal.CLASS_RULES`; :func:`reclassify` mends that)."""
    with np.load(path) as f:
        meta = _readable_meta(path, f)
        if meta.get("error"):
            return None, None, meta
        if meta.get("class_rules") != CLASS_RULES:
            raise ValueError(
                f"{path} was classified by class rules {meta.get('class_rules')}, this code "
                f"files answers by rules {CLASS_RULES}; run `pss-drake calibrate --dir DIR "
                "--reclassify` to file its saved answers anew"
            )
        return np.asarray(f["errors"], dtype=float), np.asarray(f["classes"]), meta


def _readable_meta(path: Path, archive) -> dict:
    """The metadata of the open trajectory file ``archive`` at ``path``; ``ValueError`` for a
    file of another format than :data:`TRAJECTORY_FORMAT`."""
    meta = json.loads(str(archive["meta"]))
    if meta.get("format") != TRAJECTORY_FORMAT:
        raise ValueError(
            f"{path} is a calibration trajectory of format {meta.get('format', 1)}, this "
            f"code reads format {TRAJECTORY_FORMAT} (with its event classes and the answers "
            "they were filed from); delete the trajectory folder and run `pss-drake "
            "calibrate` again"
        )
    return meta


def reclassify(directory: Path, indices: Iterable[int] | None = None) -> int:
    """File the saved answers of the trajectories ``indices`` (default: every saved one) of
    ``directory`` by this code's class rules
    (:func:`~pss_drake.calibration_runs.trajectory_classes`, as :func:`run_trajectory`
    does) and rewrite their classes; errors and metadata stay, but for the class rules
    recorded. Returns how many files were rewritten (failed trajectories have no classes and
    are left as they are). Raises ``ValueError`` for a file of another format."""
    folder = Path(directory) / "trajectories"
    if indices is None:
        paths = sorted(p for p in folder.glob("[0-9]*.npz") if ".tmp" not in p.name)
    else:
        paths = [trajectory_path(directory, i) for i in indices]
    rewritten = 0
    for path in paths:
        with np.load(path) as f:
            meta = _readable_meta(path, f)
            if meta.get("error"):
                continue
            errors = np.asarray(f["errors"])
            answers = str(f["answers"]) if "answers" in f.files else ""
        if not answers:
            raise ValueError(f"{path} keeps no answers to reclassify")
        records, inventory, region = answers_from_json(answers)
        index_set = scenario_index_set(meta["scenario"])
        classes = trajectory_classes(records, inventory, index_set, region=region)
        save_trajectory(Path(directory), errors, meta, classes, answers)
        rewritten += 1
    return rewritten


def _run_and_save(
    directory: str,
    indices: list[int],
    seed0: int,
    policy: str = DATA_POLICY,
    calibration: str | None = None,
) -> list[dict]:
    metas = []
    for index in indices:
        spec = TrajectorySpec(index, seed0, policy, calibration)
        try:
            errors, classes, meta, answers = run_trajectory(spec)
        except Exception as error:  # noqa: BLE001 - a failed trajectory is recorded, not dropped
            errors = classes = answers = None
            meta = {
                "index": index,
                "seed": spec.seed,
                "scenario": spec.scenario,
                **_policy_meta(spec),
                "error": "".join(traceback.format_exception(error))[-4000:],
            }
        save_trajectory(Path(directory), errors, meta, classes, answers)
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
) -> list[dict]:
    """Run the trajectories of ``indices`` that ``directory`` does not hold yet, with
    ``policy`` (:data:`POLICIES`; ``pss`` with the ``calibration`` file). Raises
    ``ValueError`` before running any if one it holds was run with another closed loop."""
    from tqdm import tqdm

    calibration = None if calibration is None else str(calibration)
    TrajectorySpec(0, seed0, policy, calibration)  # refuses a bad policy now
    indices = list(indices)
    check_closed_loop(directory, indices, policy, calibration)
    pending = [i for i in indices if not trajectory_path(directory, i).exists()]
    # The trajectories of one (seed, scenario) run in one task: their cases are made once.
    groups: dict[tuple[int, int], list[int]] = {}
    for i in sorted(pending):
        groups.setdefault((i // BLOCK, i % len(SCENARIOS)), []).append(i)
    metas: list[dict] = []
    progress = tqdm(total=len(pending), desc="calibration trajectories")
    if runs_in_process(workers, len(pending), IN_PROCESS_TRAJECTORIES):
        for group in groups.values():
            metas.extend(_run_and_save(str(directory), group, seed0, policy, calibration))
            progress.update(len(group))
        progress.close()
        return metas
    # A fresh process per group: each episode leaves ~100 MB behind (runs_in_process).
    with ProcessPoolExecutor(
        max_workers=max(workers, 1), mp_context=get_context("spawn"), max_tasks_per_child=1
    ) as pool:
        futures = {
            pool.submit(_run_and_save, str(directory), g, seed0, policy, calibration): g
            for g in groups.values()
        }
        for future in as_completed(futures):
            metas.extend(future.result())
            progress.update(len(futures[future]))
    progress.close()
    return metas


def check_closed_loop(
    directory: Path, indices: Iterable[int], policy: str, calibration: Path | str | None = None
) -> None:
    """Raise ``ValueError`` if a trajectory of ``indices`` that ``directory`` holds was run
    with another policy, or (``pss``) with another calibration than the file ``calibration``
    now is."""
    want = (policy, None if calibration is None else calibration_label(calibration))
    for i in indices:
        path = trajectory_path(directory, i)
        if not path.exists():
            continue
        got = _closed_loop(load_trajectory(path)[2])
        # The same file under another path is the same calibration: compare the hashes.
        if (got[0], _digest(got[1])) != (want[0], _digest(want[1])):
            raise ValueError(
                f"{path} was run with policy {got[0]}"
                + (f" and calibration {got[1]}" if got[1] else "")
                + f", not {want[0]}"
                + (f" and calibration {want[1]}" if want[1] else "")
                + "; use another --dir for each closed loop"
            )


def _digest(label: str | None) -> str | None:
    """The sha256 prefix of a :func:`~pss_drake.diagrams.methods.calibration_label`."""
    return None if label is None else label.rsplit("@", 1)[-1]


def censor_after_contact(
    errors: np.ndarray, index_set: IndexSet, contact_time: float | None
) -> np.ndarray:
    """``errors`` (object, observation, future) of one trajectory with every entry whose
    future time ``t_k + s`` lies after ``contact_time`` (the robot's first contact with a
    hazard; None: the run was safe) made NaN, no entry, as one without a prediction is.

    The world model has no robot in it, so it cannot foresee what the robot's touch does to
    what it touches, and a run the data policy let strike the stack erred by metres after the
    strike (the ball stopped against the robot, a block shoved). The occupancy is there so
    that the first contact does not happen; after it the episode counts as unsafe whatever
    the forecast. With the entries after it left out, the coverage a calibration states is
    that every object was inside its disk at every entry until the robot first touched a
    hazard."""
    errors = np.array(errors, dtype=float, copy=True)
    if contact_time is None:
        return errors
    contact = float(contact_time)
    if not np.isfinite(contact):
        raise ValueError(f"the first contact time must be finite or None, got {contact_time!r}")
    at = index_set.observation_times[:, None] + index_set.future_times[None, :]
    errors[:, at > contact + 1e-9] = np.nan
    return errors


def _contact_time(meta: dict, path: Path) -> float | None:
    if "first_hazard_contact_time" not in meta:
        raise ValueError(f"{path} does not record the robot's first hazard contact")
    return meta["first_hazard_contact_time"]


def after_contact_of(calibration: CalibrationSet) -> str:
    """What ``calibration`` did with the entries after the robot's first hazard contact
    (:data:`AFTER_CONTACT`; a file without the setting scored every entry)."""
    rule = calibration.settings.get("after_contact", "scored")
    if rule not in AFTER_CONTACT:
        raise ValueError(f"unknown after_contact setting {rule!r}; expected one of {AFTER_CONTACT}")
    return rule


def _gather(
    directory: Path,
    indices: Iterable[int],
    class_split: bool = True,
    after_contact: str = "scored",
):
    """Errors per scenario of the trajectories ``indices`` (a failed one: all +inf), on the
    class-split index set (``split_by_class``) or the plain one; ``after_contact``
    (:data:`AFTER_CONTACT`) ``"censored"`` leaves out the entries after the robot's first
    hazard contact (:func:`censor_after_contact`)."""
    if after_contact not in AFTER_CONTACT:
        raise ValueError(f"after_contact must be one of {AFTER_CONTACT}, got {after_contact!r}")
    out: dict[str, list[np.ndarray]] = {s: [] for s in SCENARIOS}
    metas = []
    for i in indices:
        path = trajectory_path(directory, i)
        errors, classes, meta = load_trajectory(path)
        if errors is None:
            errors = np.full(scenario_index_set(meta["scenario"]).shape, np.inf)
            classes = np.zeros(errors.shape[:2], dtype=np.int8)
        elif after_contact == "censored":
            errors = censor_after_contact(
                errors, scenario_index_set(meta["scenario"]), _contact_time(meta, path)
            )
        if class_split:
            errors = split_by_class(errors[None], classes[None])[0]
        out[meta["scenario"]].append(errors)
        metas.append(meta)
    arrays = {
        s: np.stack(v)
        if v
        else np.zeros((0, *scenario_index_set(s, class_split=class_split).shape))
        for s, v in out.items()
    }
    return arrays, metas


def calibration_from_runs(
    directory: Path,
    *,
    n_train: int,
    n_cal: int,
    seed0: int = CALIBRATION_SEED,
    delta: float = DELTA,
    class_split: bool = True,
    pooling: str = "row",
    quantile: str = "joint",
    min_support: int = MIN_SUPPORT,
    after_contact: str = "scored",
) -> CalibrationSet:
    """The calibration set of trajectories ``0 … n_train - 1`` (sigma) and ``n_train …
    n_train + n_cal - 1`` (scores, q_hat) saved in ``directory``.

    The normaliser: with ``class_split`` one sigma row per object and event class
    (:func:`~pss_drake.conformal.answer_class`), else per object; ``pooling`` (see
    :func:`~pss_drake.conformal.sigma_table`) ``"row"`` takes each row's largest training
    error over all its times, ``"index"`` (the paper) the largest at each entry. The
    default, split rows pooled, is what the shipped calibration uses: with 30 training
    trajectories per scenario the largest of 30 errors at one entry is a noisy normaliser,
    and a later trajectory that errs where the 30 happened not to sets q_hat (on the
    shipped calibration's trajectories: q_hat 2.87 per object entry, 5.29 per object-and-
    class entry, 1.16 per object row, 1.30 per object-and-class row). ``quantile``: one
    joint q_hat, or one per scenario (:class:`~pss_drake.conformal.CalibrationSet`).
    ``min_support`` (:data:`MIN_SUPPORT`): a row fewer training trajectories than that have an
    entry of also takes its class's sigma where larger (see
    :func:`~pss_drake.conformal.sigma_table`). ``after_contact`` (:data:`AFTER_CONTACT`):
    whether the entries after the robot's first hazard contact are scored, or left out of
    sigma and the scores alike (:func:`censor_after_contact`). Raises ``ValueError`` for a
    trajectory run with another closed loop than the data policy (:func:`check_closed_loop`)."""
    check_closed_loop(directory, range(n_train + n_cal), DATA_POLICY)
    train, train_meta = _gather(directory, range(n_train), class_split, after_contact)
    cal, cal_meta = _gather(directory, range(n_train, n_train + n_cal), class_split, after_contact)
    index_sets = {s: scenario_index_set(s, class_split=class_split) for s in SCENARIOS}
    failed = sum(m.get("error") is not None for m in (*train_meta, *cal_meta))
    settings = {
        "predictor": "world_model",
        "data_policy": DATA_POLICY,
        "first_seed": seed0,
        "n_train": n_train,
        "n_cal": n_cal,
        "failed_trajectories": failed,
        "class_split": class_split,
        "after_contact": after_contact,
        "split": "by whole trajectory: the first n_train of the stream train sigma, the next "
        "n_cal give the scores",
        "command": f"pss-drake calibrate --n-train {n_train} --n-cal {n_cal} --seed {seed0} "
        f"--sigma {pooling} --min-support {min_support} --quantile {quantile} "
        + ("--class-split" if class_split else "--no-class-split")
        + f" --after-contact {after_contact}",
    }
    return calibrate_set(
        train,
        cal,
        index_sets,
        delta=delta,
        settings=settings,
        pooling=pooling,
        quantile=quantile,
        min_support=min_support,
    )


@dataclass(frozen=True)
class CoverageReport:
    overall: object
    per_scenario: dict


def held_out_scores(
    directory: Path,
    calibration: CalibrationSet,
    indices: Iterable[int],
    after_contact: str | None = None,
) -> dict[str, np.ndarray]:
    """The scores of held-out trajectories ``indices`` per scenario, each on its part's sigma
    (scenarios without any left out), with the entries after the robot's first hazard contact
    treated as ``after_contact`` says (:data:`AFTER_CONTACT`; None: as the calibration treated
    them, :func:`after_contact_of`, which is what its guarantee is about)."""
    split = {calibration.part(s).index_set.class_split for s in calibration.parts}
    if len(split) != 1:
        raise ValueError("a calibration set with both class-split and plain parts")
    rule = after_contact_of(calibration) if after_contact is None else after_contact
    test, _ = _gather(directory, indices, split.pop(), rule)
    out = {}
    for s, errors in test.items():
        if errors.shape[0]:
            part = calibration.part(s)
            out[s] = scores(errors, part.sigma, part.index_set.mask)
    return out


def coverage_of_held_out(
    calibration: CalibrationSet, held_out: Mapping[str, np.ndarray], confidence=0.95
) -> CoverageReport:
    """Empirical joint coverage of held-out scores (:func:`held_out_scores`): a score within
    its part's q_hat (the joint one for a joint calibration), per scenario and over all."""
    per = {
        s: coverage_of_scores(r, calibration.part(s).q_hat, confidence) for s, r in held_out.items()
    }
    overall = coverage_of_counts(
        sum(c.covered for c in per.values()), sum(c.n for c in per.values()), confidence
    )
    return CoverageReport(overall, per)


def held_out_coverage(
    directory: Path, calibration: CalibrationSet, indices: Iterable[int], confidence=0.95
) -> CoverageReport:
    """Empirical joint coverage of held-out trajectories ``indices`` (score ≤ its part's
    q_hat), per scenario and over all of them."""
    return coverage_of_held_out(
        calibration, held_out_scores(directory, calibration, indices), confidence
    )


@dataclass(frozen=True)
class ResplitReport:
    """Held-out joint coverage over random re-splits of the same trajectories."""

    rates: np.ndarray
    """Coverage of each re-split's held-out trajectories (n_resplits,)."""
    n_cal: int
    n_test: int
    target: float
    """1 − δ."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.rates))

    def quantiles(self, q=(0.05, 0.95)) -> tuple[float, ...]:
        return tuple(float(v) for v in np.quantile(self.rates, q))

    @property
    def below_target(self) -> float:
        """Fraction of the re-splits whose held-out coverage is below 1 − δ."""
        return float(np.mean(self.rates < self.target - 1e-12))


def resplit_coverage(
    calibration: CalibrationSet,
    held_out: Mapping[str, np.ndarray],
    n_resplits: int = 1000,
    seed: int = 0,
) -> ResplitReport:
    """Split conformal's coverage is a statement about the draw of the calibration set:
    one fixed held-out split is one sample of it. This pools the calibration's own scores
    with the ``held_out`` ones (:func:`held_out_scores`; sigma, from the training
    trajectories, stays fixed), shuffles the pool ``n_resplits`` times, takes the first
    ``calibration.n_cal`` of each shuffle as the calibration set (q_hat joint or per part, as
    ``calibration`` does, same delta) and reports the joint coverage of the others."""
    names = sorted(set(calibration.scores) | set(held_out))
    pools = [
        (np.asarray(source.get(name, ()), dtype=float), name)
        for source in (calibration.scores, held_out)
        for name in names
    ]
    score = np.concatenate([r for r, _ in pools])
    part = np.concatenate([np.full(r.size, n) for r, n in pools])
    n_cal = calibration.n_cal
    if not 0 < n_cal < score.size:
        raise ValueError(f"{score.size} scores cannot be re-split into {n_cal} + rest")
    code = np.searchsorted(names, part)  # part name -> index into names (sorted)
    rng = np.random.default_rng(seed)
    rates = np.empty(n_resplits)
    for k in range(n_resplits):
        order = rng.permutation(score.size)
        cal, test = order[:n_cal], order[n_cal:]
        if calibration.quantile == "joint":
            limit = q_hat(score[cal], calibration.delta)
        else:
            q = np.array(
                [q_hat(score[cal][code[cal] == i], calibration.delta) for i in range(len(names))]
            )
            limit = q[code[test]]
        rates[k] = float(np.mean(score[test] <= limit))
    return ResplitReport(rates, n_cal, score.size - n_cal, 1.0 - calibration.delta)
