"""How well the tracker follows the objects on perceived masks, next to the simulator's labels.

Per committed case the robot's head camera rides a scripted path: the Go1 stands in its
default pose and is carried along the route (y = 0, heading +x) at the case's speed after the
warm-up, stopping :data:`STOP_SHORT` before a hazardous case's hazard (where the PSS filter
stops it) and walking on to the goal in a benign one. Its geoms collide with nothing, so the
objects move as they would without the robot; the scene's hidden process (the ceiling
fixture's supports) runs as in an episode. The camera renders at 20 Hz and every frame is
tracked twice, from the renderer's labels (:func:`pss_drake.tracking.track`) and from the
masks perceived from RGB-D (:func:`pss_drake.segmentation.perceive`). Per scenario and
labels:

* ``error``: distance from a track's centroid to its object's true centre (the body's
  origin) in each frame whose detection updated the track, m (median, 95th percentile);
* ``seen``: the fraction of object-frames with at least ``min_pixels`` true pixels in view
  whose track that frame updated;
* ``switches``: how often the true object under a track's mask (the majority of its pixels)
  changes to another object from one frame where it has one to the next, summed over
  tracks and cases; ``wrong``: the fraction of the frames with a mask where that majority
  is not the track's object (another one, or nothing of the inventory).
  Objects of one class with one size (the dominoes' slabs) cannot be told apart from the
  inventory: which is which is a guess at first sight, and a wrong guess counts here;
* ``iou``: per object-frame with a mask in either image, the perceived mask's intersection
  over union with the true one (median, 10th percentile); ``segment_ms``: the time per frame
  of the perceived tracker's step (segmentation and tracking; median, 95th percentile), one
  thread.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from tqdm import tqdm

from pss_drake.camera import CAMERA_PERIOD, MujocoRgbdRenderer, RgbdFrame
from pss_drake.mujoco_world import INTEGRATION
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import WARMUP, CaseSpec, SceneObject
from pss_drake.segmentation import Appearance, StaticMap, object_models, perceive
from pss_drake.tracking import TrackerConfig, initial_tracks, shape_priors, track

from .episode import episode_scene

STOP_SHORT = 1.2
"""A hazardous case's path stops this far before the hazard, m (about where PSS brakes to
a stop)."""
LABELS = ("perceived", "simulator")
"""The two segmentations compared."""


@dataclass(frozen=True)
class View:
    """One rendered frame with the objects' true centres (n, 3) at its time."""

    frame: RgbdFrame
    centres: np.ndarray


def scripted_views(
    case: CaseSpec, *, duration: float | None = None, stop_short: float = STOP_SHORT
) -> Iterator[View]:
    """The camera's frames along the case's scripted path (module docstring), over
    ``duration`` s (None: the case's horizon)."""
    scene, go1 = episode_scene(case)
    model = go1.model
    layout = go1.layout
    model.geom_contype[layout.robot_geoms] = 0
    model.geom_conaffinity[layout.robot_geoms] = 0
    data = mujoco.MjData(model)
    pose = go1.standing_qpos((case.start_x, 0.0))
    data.qpos[:] = pose
    data.qvel[:] = scene.initial_qvel(model, np.zeros(model.nv))
    mujoco.mj_forward(model, data)
    process = scene.process
    process_state = process.initial_state() if process is not None else None
    bodies = [model.body(o.body).id for o in scene.objects]
    renderer = MujocoRgbdRenderer(model, scene.objects)
    end_x = case.hazard_x - stop_short if case.hazardous else float(case.goal[0])
    base, joints = layout.base_qpos, layout.qpos_indices
    steps = round(CAMERA_PERIOD / model.opt.timestep)
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    try:
        horizon = case.horizon if duration is None else duration
        for _ in range(int(round(horizon / CAMERA_PERIOD))):
            mujoco.mj_getState(model, data, state, INTEGRATION)
            yield View(renderer.render(state), data.xpos[bodies].copy())
            for _ in range(steps):
                x = min(case.start_x + case.robot_speed * max(data.time - WARMUP, 0.0), end_x)
                data.qpos[base : base + 7] = pose[base : base + 7]
                data.qpos[base] = x
                data.qpos[joints] = pose[joints]
                data.qvel[layout.base_dof : layout.base_dof + 6] = 0.0
                data.qvel[layout.dof_indices] = 0.0
                if process is not None:
                    mujoco.mj_forward(model, data)
                    process_state = process.before_step(
                        model, data, process_state, model.opt.timestep
                    )
                mujoco.mj_step(model, data)
    finally:
        renderer.close()


@dataclass
class Figures:
    """Raw figures of one segmentation over some cases (see the module docstring)."""

    errors: list[float] = field(default_factory=list)
    visible: int = 0
    updated: int = 0
    switches: int = 0
    followed: int = 0
    wrong: int = 0
    ious: list[float] = field(default_factory=list)
    segment_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        def pct(values, q):
            return float(np.percentile(values, q)) if values else float("nan")

        return {
            "error_median_m": pct(self.errors, 50),
            "error_p95_m": pct(self.errors, 95),
            "samples": len(self.errors),
            "seen": self.updated / self.visible if self.visible else float("nan"),
            "switches": self.switches,
            "wrong": self.wrong / self.followed if self.followed else float("nan"),
            "iou_median": pct(self.ious, 50),
            "iou_p10": pct(self.ious, 10),
            "segment_ms_median": pct(self.segment_ms, 50),
            "segment_ms_p95": pct(self.segment_ms, 95),
        }


def _identity(labels: np.ndarray, truth: np.ndarray, n: int, min_pixels: int) -> np.ndarray:
    """Per object (n,) the true object under most of its pixels in ``labels`` (-1: none,
    -2: fewer than ``min_pixels`` pixels)."""
    out = np.full(n, -2)
    for i in range(n):
        under = truth[labels == i]
        if under.size >= min_pixels:
            out[i] = int(np.bincount(under + 1, minlength=n + 1).argmax()) - 1
    return out


def evaluate(
    objects: Sequence[SceneObject],
    views: Iterator[View],
    static_map: StaticMap | None,
    figures: dict[str, Figures],
    config: TrackerConfig | None = None,
) -> None:
    """Track ``views`` with both segmentations and add to ``figures`` (by :data:`LABELS`)."""
    config = config or TrackerConfig()
    n = len(objects)
    priors, models = shape_priors(objects), object_models(objects)
    ids = [o.object_id for o in objects]
    tracks = {label: initial_tracks(ids) for label in LABELS}
    appearance = Appearance.initial(n)
    previous = {label: np.full(n, -2) for label in LABELS}
    for view in views:
        frame, truth = view.frame, np.asarray(view.frame.segmentation)
        start = time.perf_counter()
        tracks["perceived"], appearance, perceived = perceive(
            tracks["perceived"], appearance, frame, models, priors, static_map, None, config
        )
        figures["perceived"].segment_ms.append(1e3 * (time.perf_counter() - start))
        tracks["simulator"] = track(tracks["simulator"], frame, priors, config)
        visible = np.bincount(truth[truth >= 0], minlength=n)[:n] >= config.min_pixels
        for label, labels in (("perceived", perceived), ("simulator", truth)):
            out = figures[label]
            for i, object_track in enumerate(tracks[label].tracks):
                fresh = object_track.seen and object_track.last_seen == frame.time
                if fresh:
                    out.errors.append(
                        float(np.linalg.norm(object_track.centroid - view.centres[i]))
                    )
                if visible[i]:
                    out.visible += 1
                    out.updated += fresh
                mine, truths = labels == i, truth == i
                if mine.sum() >= config.min_pixels or truths.sum() >= config.min_pixels:
                    out.ious.append(float((mine & truths).sum() / (mine | truths).sum()))
            identity = _identity(labels, truth, n, config.min_pixels)
            shown = identity >= -1
            out.followed += int(shown.sum())
            out.wrong += int(np.sum(shown & (identity != np.arange(n))))
            before, objects_now = previous[label], identity >= 0
            out.switches += int(np.sum(objects_now & (before >= 0) & (identity != before)))
            previous[label] = np.where(objects_now, identity, before)


def select_cases(per_scenario: int) -> list[CaseSpec]:
    """The first ``per_scenario`` committed cases of each scenario."""
    cases = registry.load_cases()
    chosen = []
    for scenario in registry.SCENARIOS:
        chosen.extend([c for c in cases if c.scenario == scenario][:per_scenario])
    return chosen


def run(per_scenario: int = 10, *, progress: bool = False) -> dict:
    """The figures (module docstring) per scenario and segmentation over the first
    ``per_scenario`` committed cases of each scenario:
    ``{"cases": [...], "scenarios": {scenario: {label: summary}}}``."""
    cases = select_cases(per_scenario)
    figures = {s: {label: Figures() for label in LABELS} for s in registry.SCENARIOS}
    for case in tqdm(cases, desc="tracking", disable=not progress):
        scene, go1 = episode_scene(case)
        static_map = StaticMap.from_model(go1.model, scene.objects)
        evaluate(scene.objects, scripted_views(case), static_map, figures[case.scenario])
    return {
        "cases": [c.case_id for c in cases],
        "scenarios": {
            s: {label: f.summary() for label, f in by_label.items()}
            for s, by_label in figures.items()
            if any(c.scenario == s for c in cases)
        },
    }
