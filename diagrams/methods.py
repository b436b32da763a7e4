"""Methods as typed specs: what perceives, what predicts, which calibration, which filter.

A :class:`MethodSpec` names a method (its result rows carry the name) and says what its episode
is made of: the occupancy source the filter reads (:class:`CurrentGeometryOccupancy` for the
baselines, :class:`PredictedOccupancy` for PSS with a predictor backend and a calibration),
the safety filter (:class:`BackupCbf`, :class:`PlainCbf`, or a user's :class:`FilterSpec`),
and the controller around it (:class:`NavigatorController`, or :class:`OmniVla`, which
commands the body with no filter). :func:`~pss_drake.diagrams.episode.add_episode` builds an
episode from one. The benchmark's methods are the registry :data:`METHODS`; a spec of the
user's own runs under the user's name::

    spec = MethodSpec("wide_disks", CurrentGeometryOccupancy(), MyFilterSpec())
    row = run_episode(build_episode(case, spec))

Each part adds itself to the episode being built (its ``add`` or ``make``), so no string
decides behaviour. Parts are frozen dataclasses: a spec pickles into a worker process as long
as its classes can be imported there (define a user's parts in a module, not in a notebook
cell, to run them with more than one worker).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pss_drake.prediction_updates import DECLARED_LATENCY, TIME_LIMIT
from pss_drake.predictors.vlm import DEFAULT_MAX_NEW_TOKENS

if TYPE_CHECKING:
    from pydrake.systems.framework import LeafSystem, System

    from pss_drake.calibration import Calibration, CalibrationSet
    from pss_drake.cbf import FilterConfig
    from pss_drake.predictors.base import Predictor
    from pss_drake.scenarios.base import CaseSpec

    from .episode import EpisodeParts

SHIPPED = "shipped"
"""``PredictedOccupancy.calibration``: the calibration shipped with the package."""
BACKUP_HORIZON = {"ceiling": 8.0, "stack": 2.5, "dominoes": 2.5}
"""Backup / current-geometry horizon per scenario, s (the authors' 8 s ceiling, 2.5 s
routes)."""
DEFAULT_BACKUP_HORIZON = 2.5
"""Backup horizon of a user scenario, s (the authors' route scenes)."""


def backup_horizon(case: CaseSpec) -> float:
    """The backup and current-geometry horizon of ``case``'s scenario, s."""
    return BACKUP_HORIZON.get(case.scenario, DEFAULT_BACKUP_HORIZON)


def paper_filter_config(case: CaseSpec) -> FilterConfig:
    """The paper's Backup CBF settings for ``case``: the defaults with the scenario's backup
    horizon (:func:`backup_horizon`)."""
    from pss_drake.cbf import FilterConfig

    return FilterConfig(backup_horizon=backup_horizon(case))


# ------------------------------------------------------------------------ predictor backends


@dataclass(frozen=True)
class WorldModel:
    """The default backend: an executable MuJoCo world rebuilt from what is observed
    (:class:`~pss_drake.predictors.world_model.WorldModelPredictor`)."""

    privileged = False
    """Whether it reads the simulator (only the oracle does)."""

    def make(self, parts: EpisodeParts) -> Predictor:
        from pss_drake.predictors.world_model import WorldModelPredictor

        return WorldModelPredictor()


@dataclass(frozen=True)
class Oracle:
    """Privileged future positions from a robot-absent simulation of the scene, with exact
    tracks instead of the camera: an upper bound for ablations, never a PSS result
    (:class:`~pss_drake.predictors.oracle.OraclePredictor`)."""

    privileged = True

    def make(self, parts: EpisodeParts) -> Predictor:
        from pss_drake.predictors.oracle import OraclePredictor

        return OraclePredictor.from_scene(parts.scene, parts.case.horizon, parts.case.scenario)


@dataclass(frozen=True)
class Recorded:
    """``inner``'s backend, wrapped so that every answer is kept with the tracks it was made
    from (:class:`~pss_drake.calibration.records.RecordingPredictor`): what a calibration
    trajectory records."""

    inner: Any = WorldModel()

    @property
    def privileged(self) -> bool:
        return self.inner.privileged

    def make(self, parts: EpisodeParts) -> Predictor:
        from pss_drake.calibration.records import RecordingPredictor

        return RecordingPredictor(self.inner.make(parts))


@dataclass(frozen=True)
class Vlm:
    """The paper's backend: Code-as-World-VL (or another image-text-to-text model) from a
    local checkpoint folder, offline, asked the paper's queries
    (:class:`~pss_drake.predictors.vlm.VlmPredictor`).

    - ``checkpoint``: the checkpoint folder (e.g. where ``hf download
      MirroS-Lab/Code-as-World-VL-9B --local-dir DIR`` put it); safetensors weights only.
    - ``max_new_tokens``: per model call.
    - ``log``: a JSON-lines file every raw response is appended to, tagged with its episode
      and method, which :class:`Replay` replays (None: not logged).
    - ``device``: a torch device, or ``auto`` (the GPU when there is one).

    The model is loaded when the episode is built (a checkpoint that cannot be loaded raises
    :class:`~pss_drake.predictors.vlm.CheckpointError` then, never a run of invalid answers),
    once per process: the episodes a process runs share it
    (:func:`~pss_drake.predictors.vlm.loaded_predictor`). On the command line:
    ``pss-drake benchmark --methods pss --predictor vlm --checkpoint DIR --out OUT``.
    """

    checkpoint: str
    max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS
    log: str | None = None
    device: str = "auto"

    privileged = False

    @property
    def label(self) -> str:
        """What a result row records of it (:func:`predictor_label`)."""
        return f"vlm:{self.checkpoint}"

    def make(self, parts: EpisodeParts) -> Predictor:
        from pss_drake.predictors.base import ResponseLog
        from pss_drake.predictors.vlm import loaded_predictor

        loaded = loaded_predictor(str(self.checkpoint), self.device, int(self.max_new_tokens))
        log = None if self.log is None else ResponseLog(self.log)
        return loaded.with_log(log, Vlm.episode_tags(parts))

    @staticmethod
    def episode_tags(parts: EpisodeParts) -> dict[str, Any]:
        """The items a response log's records carry to say which episode asked them: the
        case (``CASE_pN``), its seed and the method's name."""
        case = parts.case
        return {
            "episode": f"{case.case_id}_p{parts.pose.index}",
            "seed": case.seed,
            "method": parts.method.name,
        }


@dataclass(frozen=True)
class Replay:
    """Recorded VLM answers fed back through the same parser
    (:class:`~pss_drake.predictors.replay.ReplayPredictor`): ``log`` is a response log that
    :class:`Vlm` wrote (its records of this episode and method are replayed, in order) or
    one episode's log (replayed whole). No model, no GPU."""

    log: str

    privileged = False

    @property
    def label(self) -> str:
        """What a result row records of it (:func:`predictor_label`)."""
        return f"replay:{self.log}"

    def make(self, parts: EpisodeParts) -> Predictor:
        from pss_drake.predictors.replay import ReplayPredictor

        return ReplayPredictor(self.log, select=Vlm.episode_tags(parts))


def predictor_label(predictor: Any) -> str | None:
    """What a result row's ``predictor`` says of a backend spec (an occupancy's
    ``predictor``): ``world_model``, ``oracle``, ``vlm:CHECKPOINT``, ``replay:LOG``, or a
    user's spec's ``label`` (its class name without one); None for no backend."""
    if predictor is None:
        return None
    label = getattr(predictor, "label", None)
    if isinstance(label, str):
        return label
    if isinstance(predictor, Recorded):
        return predictor_label(predictor.inner)
    known = {WorldModel: "world_model", Oracle: "oracle"}
    return known.get(type(predictor), type(predictor).__name__)


# ------------------------------------------------------------------------ occupancy sources


@dataclass(frozen=True)
class CurrentGeometryOccupancy:
    """What the baselines see: the simulator-measured geometry of every object that has come
    low (lowest point ≤ 0.55 m), held constant over the scenario's backup horizon
    (:class:`~pss_drake.systems.episode.CurrentGeometry`, the episode's ``object_geometry``)."""

    calibration = None
    """No conformal calibration."""

    def add(self, builder, parts: EpisodeParts) -> System:
        return parts.object_geometry


@dataclass(frozen=True)
class PredictedOccupancy:
    """PSS: the head camera, the object tracker, a predictor backend asked at 1 Hz and the
    conformal occupancy (:class:`~pss_drake.diagrams.perception.PssPerception`).

    - ``predictor``: the backend spec (:class:`WorldModel`, :class:`Oracle`, ...).
    - ``calibration``: :data:`SHIPPED`, a calibration file's path, a
      :class:`~pss_drake.calibration.CalibrationSet`, or None for no conformal margin.
    - ``latency``: how long after its request an answer comes into force, s (default
      :data:`~pss_drake.prediction_updates.DECLARED_LATENCY`, the world model's measured
      p99 compute time rounded up).
    - ``time_limit``: wall time the backend may take for one answer, s (a slower answer is
      invalid and counted).
    """

    predictor: Any = WorldModel()
    calibration: str | Path | CalibrationSet | None = SHIPPED
    latency: float = DECLARED_LATENCY
    time_limit: float = TIME_LIMIT

    def calibration_set(self) -> CalibrationSet | None:
        """The calibration this occupancy uses (None: no margin)."""
        from pss_drake.calibration import CalibrationSet, calibration_file, shipped_calibration

        if self.calibration is None or isinstance(self.calibration, CalibrationSet):
            return self.calibration
        if self.calibration == SHIPPED:
            return shipped_calibration()
        return calibration_file(self.calibration)

    def calibration_name(self) -> str:
        """How messages name the calibration: the file, ``shipped`` or ``in memory``."""
        if self.calibration is None or isinstance(self.calibration, str | Path):
            return str(self.calibration)
        return "in memory"

    def add(self, builder, parts: EpisodeParts) -> System:
        from pss_drake.calibration import part_for_scene, workspace

        from .perception import PssPerception

        calibration = self.calibration_set()
        part: Calibration | None = None
        if calibration is not None:
            ids = [o.object_id for o in parts.scene.objects]
            part = part_for_scene(calibration, parts.case.scenario, ids, self.calibration_name())
        model = parts.station.world.model
        perception = builder.AddNamedSystem(
            "pss_perception",
            PssPerception(
                model=model,
                # The camera labels these bodies; the predictor is told only the information
                # contract of them (pss_drake.knowledge.SceneKnowledge).
                inventory=parts.scene.objects,
                scenario=parts.case.scenario,
                predictor=self.predictor.make(parts),
                calibration=part,
                region=workspace(parts.case),
                filter_config=parts.filter_config,
                latency=self.latency,
                privileged_tracks=self.predictor.privileged,
                time_limit=self.time_limit,
            ),
        )
        builder.Connect(parts.station.GetOutputPort("state"), perception.GetInputPort("state"))
        return perception


# ------------------------------------------------------------------------ safety filters


@dataclass(frozen=True)
class FilterSpec:
    """A safety filter of an episode. Subclass it for a filter of your own: ``make`` returns a
    system with ``planar_state``, ``u_nom`` and ``occupancy`` inputs and a ``u`` output (a
    ``diagnostics`` output of :class:`~pss_drake.filters.FilterResult` is read by the monitor
    and the trace when there is one)."""

    def config(self, case: CaseSpec) -> FilterConfig:
        """The filter settings of ``case``'s episode (the perception's recoverability check
        uses them too): the paper's."""
        return paper_filter_config(case)

    def make(self, parts: EpisodeParts) -> LeafSystem:
        raise NotImplementedError(f"{type(self).__name__}.make(parts) returns the filter system")


@dataclass(frozen=True)
class BackupCbf(FilterSpec):
    """The Backup CBF filter (:class:`~pss_drake.systems.filters.BackupCbfFilter`) with the
    paper's settings and the scenario's backup horizon; ``hold_violated``:
    :attr:`~pss_drake.cbf.FilterConfig.hold_violated` (the PSS methods hold violated rows of
    still disks)."""

    hold_violated: bool = False

    def config(self, case: CaseSpec) -> FilterConfig:
        return dataclasses.replace(paper_filter_config(case), hold_violated=self.hold_violated)

    def make(self, parts: EpisodeParts) -> LeafSystem:
        from pss_drake.systems.filters import BackupCbfFilter

        return BackupCbfFilter(config=parts.filter_config, static_obstacles=parts.static_obstacles)


@dataclass(frozen=True)
class PlainCbf(FilterSpec):
    """The Plain CBF baseline (:class:`~pss_drake.systems.filters.PlainCbfFilter`): HOCBF rows
    on the current disks and the fixed obstacles, no backup."""

    def make(self, parts: EpisodeParts) -> LeafSystem:
        from pss_drake.systems.filters import PlainCbfFilter

        return PlainCbfFilter(config=parts.filter_config, static_obstacles=parts.static_obstacles)


# ------------------------------------------------------------------------ controllers


@dataclass(frozen=True)
class NavigatorController:
    """Waypoints, the nominal controller and the acceleration integrator
    (:class:`~pss_drake.diagrams.navigator.Navigator`), with the method's filter between its
    ``u_nom`` and ``u``."""

    body_command = False
    """Whether the controller commands the body directly (the station then has no velocity
    command)."""

    def unavailable(self) -> str | None:
        return None


@dataclass(frozen=True)
class OmniVla:
    """The learned navigation baseline: the head camera and OmniVLA command the Go1's body
    velocity directly, with no safety filter. It needs a local checkpoint
    (:func:`~pss_drake.omnivla.load_omnivla`); without one the method is unavailable and a
    benchmark records it so, never a stand-in policy under its name."""

    checkpoint: str | None = None
    """The checkpoint folder (None: ``$PSS_DRAKE_OMNIVLA``)."""
    body_command = True

    def unavailable(self) -> str | None:
        from pss_drake.omnivla import OmniVlaUnavailable, load_omnivla

        try:
            load_omnivla(self.checkpoint)
        except OmniVlaUnavailable as error:
            return str(error)
        return None

    def add(self, builder, parts: EpisodeParts) -> System:
        from pss_drake.omnivla import load_omnivla
        from pss_drake.scenarios.base import WARMUP
        from pss_drake.systems.omnivla import OmniVlaController
        from pss_drake.systems.perception import RgbdCamera

        station = parts.station
        camera = builder.AddNamedSystem(
            "rgbd_camera", RgbdCamera(model=station.world.model, objects=parts.scene.objects)
        )
        controller = builder.AddNamedSystem(
            "omnivla",
            OmniVlaController(
                model=load_omnivla(self.checkpoint), goal_xy=parts.case.goal, start=WARMUP
            ),
        )
        builder.Connect(station.GetOutputPort("state"), camera.GetInputPort("state"))
        builder.Connect(camera.GetOutputPort("rgbd"), controller.GetInputPort("rgbd"))
        builder.Connect(station.GetOutputPort("base_pose"), controller.GetInputPort("base_pose"))
        builder.Connect(
            controller.GetOutputPort("body_velocity_command"),
            station.GetInputPort("body_velocity_command"),
        )
        return controller


# ------------------------------------------------------------------------ methods


@dataclass(frozen=True)
class MethodSpec:
    """A method: its name (the result rows' ``method``) and the parts of its episode.

    - ``occupancy``: what the filter reads (None for a controller without a filter).
    - ``safety_filter``: a :class:`FilterSpec` (None for a controller without a filter).
    - ``controller``: :class:`NavigatorController` (default) or :class:`OmniVla`.
    - ``description``: one line for listings.
    """

    name: str
    occupancy: Any = None
    safety_filter: FilterSpec | None = None
    controller: Any = NavigatorController()
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"a method needs a name, got {self.name!r}")
        if self.controller.body_command != (self.safety_filter is None):
            raise ValueError(
                f"method {self.name!r}: a navigator needs a safety filter and an occupancy, a"
                " body-command controller takes neither"
            )
        if (self.occupancy is None) != (self.safety_filter is None):
            raise ValueError(f"method {self.name!r}: a filter needs an occupancy source")

    @property
    def calibrated(self) -> bool:
        """Whether the method's occupancy has a conformal calibration."""
        return getattr(self.occupancy, "calibration", None) is not None

    def with_calibration(self, calibration: str | Path | CalibrationSet) -> MethodSpec:
        """This method with ``calibration`` in place of its own; ``ValueError`` for a method
        without one."""
        if not self.calibrated:
            raise ValueError(f"method {self.name!r} uses no conformal calibration")
        occupancy = dataclasses.replace(self.occupancy, calibration=calibration)
        return dataclasses.replace(self, occupancy=occupancy)

    def filter_config(self, case: CaseSpec) -> FilterConfig:
        """The filter settings of ``case``'s episode (the paper's for a method without one)."""
        if self.safety_filter is None:
            return paper_filter_config(case)
        return self.safety_filter.config(case)

    def unavailable(self) -> str | None:
        """Why this method cannot run on this machine (None: it can)."""
        return self.controller.unavailable()

    def calibration_label(self) -> str | None:
        """What a result row records of the calibration (None: the method has none): the
        file's path and the start of its sha256
        (:func:`~pss_drake.calibration.files.calibration_label`)."""
        if not self.calibrated:
            return None
        from pss_drake.calibration import CalibrationSet, calibration_label
        from pss_drake.calibration.files import calibration_to_dict

        calibration = self.occupancy.calibration
        if isinstance(calibration, CalibrationSet):
            text = json.dumps(calibration_to_dict(calibration), sort_keys=True)
            return f"in-memory@{hashlib.sha256(text.encode()).hexdigest()[:12]}"
        return calibration_label(None if calibration == SHIPPED else calibration)


PSS_FILTER = BackupCbf(hold_violated=True)
"""The PSS methods' filter: the Backup CBF with violated rows of still disks held, so that a
prediction update that leaves the robot inside the disk of debris at rest does not pin it
there to the horizon (:attr:`~pss_drake.cbf.FilterConfig.hold_violated`)."""

METHODS: dict[str, MethodSpec] = {
    spec.name: spec
    for spec in (
        MethodSpec(
            "plain_cbf",
            CurrentGeometryOccupancy(),
            PlainCbf(),
            description="Plain CBF on the current geometry (baseline)",
        ),
        MethodSpec(
            "backup_cbf",
            CurrentGeometryOccupancy(),
            BackupCbf(),
            description="Backup CBF on the current geometry held constant (baseline)",
        ),
        MethodSpec(
            "pss",
            PredictedOccupancy(WorldModel(), calibration=SHIPPED),
            PSS_FILTER,
            description="PSS: world-model predictions, shipped conformal calibration",
        ),
        MethodSpec(
            "pss_no_conformal",
            PredictedOccupancy(WorldModel(), calibration=None),
            PSS_FILTER,
            description="PSS without the conformal margin (ablation)",
        ),
        MethodSpec(
            "pss_oracle",
            PredictedOccupancy(Oracle(), calibration=None),
            PSS_FILTER,
            description="PSS with privileged future positions (upper bound, not a result)",
        ),
        MethodSpec(
            "omnivla",
            controller=OmniVla(),
            description="OmniVLA navigation, no filter (needs a local checkpoint)",
        ),
    )
}
"""The benchmark's methods, by name."""


def method(name_or_spec: str | MethodSpec) -> MethodSpec:
    """The spec of a registered method (a spec is returned as it is); ``ValueError`` listing
    the known names for an unknown one."""
    if isinstance(name_or_spec, MethodSpec):
        return name_or_spec
    if name_or_spec not in METHODS:
        raise ValueError(f"unknown method {name_or_spec!r}; known: {', '.join(METHODS)}")
    return METHODS[name_or_spec]
