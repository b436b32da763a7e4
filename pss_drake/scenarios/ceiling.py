"""Ceiling fixture: a panel hung across the route by two supports that wear out and let go.

The scene (``models/ceiling_room.xml``) is a room along the route (back wall at y = 1.9 m with
skirting, a far wall, a cabinet near (3.7, 1.3), a side table) and a ceiling panel
1.16 x 0.46 x 0.076 m, 3.2 kg, about 2 m up, its long axis across the route (the authors'
fixture). It hangs from two steel hanger rods 0.6 m long, each on a universal joint at its
ceiling mount (bending stiffness and damping), and bolted to a support point of the panel's
top face (+-0.49 m along its length) through an equality ``weld``.

Hidden physics (:class:`SupportDamage`, a :class:`~pss_drake.mujoco_world.WorldProcess`):
each support accumulates load-driven damage (the authors' benchmark)::

    damage += dt * (load / (m g / 2))**2 / lifetime

where ``load`` is the magnitude of that support's constraint force (the translational rows
of ``data.efc_force`` with ``efc_type == mjCNSTR_EQUALITY`` and ``efc_id`` = the support's
weld). Above ``soften_damage`` (0.3) a support *softens*: its stiff weld is switched off and
a soft one (``soft_solref``) that holds the panel ``sag`` lower along the rod is switched
on, so that side drops a little and the support sheds part of its load to the other one.
At ``damage >= 1`` it releases (both of its welds off). While both supports hold, a small
periodic torque about the panel's long axis makes it sway.

Timeline: the right support (-y, lifetime ~3 s) lets go first; the panel then hangs
cantilevered from the left rod, drooping ~20 deg and swinging (the rod bends at its mount);
the left support now carries the whole weight, so its damage rate roughly quadruples and it
lets go ~2.8 s later; the panel falls nearly flat from ~1.5-1.9 m, crosses the route band
~0.45 s after, lands and stays on the route as debris. With the authors' lifetimes this
gives their windows (first release 3.0-3.6 s, second 5.8-6.8 s, route 6.3-7.3 s); the case
generator redraws the few cases whose draws fall outside them.

Everything hidden (lifetimes, damage, sway phase) lives in the case's ``params`` and in the
process state; the scene's spec and its public inventory (the panel's body, shape, size and
radius) are the same for any lifetimes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from pss_drake.mujoco_world import WorldProcess
from pss_drake.scenarios.base import WARMUP, CaseSpec, ScenarioScene, SceneObject
from pss_drake.scenarios.probe import probe
from pss_drake.scenes import template_text

SCENARIO = "ceiling"
TEMPLATE = "ceiling_room.xml"
SIDES = ("left", "right")
"""Support order of every per-support vector: left (+y) then right (-y)."""
NOT_RELEASED = -1.0
"""Release-time entry of the process state for a support that still holds."""
EQUALITY = mujoco.mjtConstraint.mjCNSTR_EQUALITY
ACROSS_ROUTE_YAW = np.pi / 2
"""Yaw that lays the panel's long axis (local x) along world y, across the route, rad."""


@dataclass(frozen=True)
class CeilingConfig:
    """Scenario constants. Values marked (authors) are the authors' benchmark figures;
    the others are this model's choices."""

    # -- the fixture ------------------------------------------------------------------
    panel_size: tuple[float, float, float] = (1.16, 0.46, 0.076)
    """Full extents (length, width, thickness), m (authors)."""
    panel_mass: float = 3.2
    """kg (authors)."""
    panel_height: tuple[float, float] = (1.95, 2.05)
    """Range of the panel centre's height, m (authors: ~2 m up, 1.95-2.05)."""
    support_offset: float = 0.49
    """Support points at +- this along the panel's length, m (authors)."""
    mount_height: float = 0.6
    """Ceiling mounts this far above the support points (hanger rod length), m (authors)."""
    panel_y: float = 0.0
    """Lateral position of the panel centre, m (across the route)."""
    yaw_jitter: float = np.radians(3.0)
    """Yaw about 'across the route' (long axis along y) ~ U(+-this), rad."""

    # -- damage (authors) ----------------------------------------------------------------
    lifetime: tuple[float, float] = (15.0, 3.0)
    """Support lifetimes (left, right), s (authors: about 15 s and 3 s)."""
    lifetime_jitter: tuple[float, float] = (0.97, 1.03)
    """Per-support factor ~ U(range) (authors)."""
    case_scale: tuple[float, float] = (0.94, 1.12)
    """Per-case factor on both lifetimes ~ U(range) (authors)."""
    benign_factor: float = 1000.0
    """Lifetime factor of benign cases (authors): the fixture stays secure."""
    soften_damage: float = 0.3
    """A support softens above this damage (authors)."""
    release_damage: float = 1.0
    """A support releases at this damage (authors)."""
    sway_torque: float = 0.1
    """Amplitude of the periodic torque about the panel's long axis while both supports
    hold, N m (authors)."""
    sway_frequency: float = 3.1
    """Hz (authors)."""

    # -- support mechanics (this model) -------------------------------------------------
    mount_stiffness: float = 100.0
    """Bending stiffness of a hanger rod about its mount (each of the two hinge axes),
    N m / rad: a 6-8 mm steel rod 0.6 m long (3 E I / L ~ 60-200). After the first release
    the panel hangs cantilevered from the other rod, drooping ~20 deg and swinging."""
    mount_damping: float = 3.0
    """Damping of a hanger rod about its mount, N m s / rad: the swing decays over a few
    periods."""
    sag: float = 0.005
    """A softened support holds the panel this much lower along its rod, m (it also sheds
    ~10 % of its load to the other support, which delays the first release by ~10 %, as
    in the reference timeline)."""
    soft_solref: tuple[float, float] = (0.06, 0.7)
    """``solref`` (time constant s, damping ratio) of a softened support (stiff: MuJoCo's
    default 0.02, 1)."""

    # -- cases ------------------------------------------------------------------------
    n_cases: int = 10
    n_benign: int = 2
    """(authors: 8 hazardous and 2 benign of 10)."""
    horizon: float = 20.0
    """Episode length, s (authors)."""
    physics_dt: float = 0.002
    """s (authors)."""
    robot_speed: tuple[float, float] = (0.41, 0.47)
    """Nominal robot speed range, m/s (authors)."""
    hazard_x: tuple[float, float] = (0.95, 1.36)
    """Range of the panel centre's x, m (authors)."""
    start_x: tuple[float, float] = (-1.47, -0.90)
    """Range of the robot's start x, m (authors); start_x and speed are chosen together
    so the robot arrives under the panel when it reaches the route."""
    nominal_lag: float = 0.4
    """Distance lag of the nominal start, s: the nominal controller approaches v_ref with
    time constant 1 / 2.5 s, so after t s of walking it has covered
    ~v_ref (t - 0.4) m."""
    first_release_window: tuple[float, float] = (3.0, 3.6)
    second_release_window: tuple[float, float] = (5.8, 6.8)
    route_window: tuple[float, float] = (6.3, 7.3)
    """Timeline windows of hazardous cases, s (authors); a drawn case outside them, or
    whose panel does not end on the route, is redrawn."""
    debris_half_width: float = 0.8
    """A hazardous case's panel must come to rest with its centre within |y| <= this, m,"""
    debris_x_tolerance: float = 0.45
    """... within this of hazard_x, m,"""
    debris_max_height: float = 0.2
    """... lying (its highest corner below this, m),"""
    hit_half_width: float = 0.3
    """... and, when it reaches the route band, its footprint centre must be within this of
    the route's centre line, m, so that the falling panel spans the robot's path."""
    max_draws: int = 20
    """Draws per case before the generator gives up."""


DEFAULT_CONFIG = CeilingConfig()


# -- the hidden process -----------------------------------------------------------------
@dataclass(frozen=True)
class _Ids:
    model: mujoco.MjModel
    panel: int
    stiff: np.ndarray  # (2,) stiff welds, SIDES order
    soft: np.ndarray  # (2,) softened welds
    load_ref: float  # the load of one support holding half the panel's weight, N


class SupportDamage(WorldProcess):
    """Load-driven damage, softening and release of the two supports, and the sway torque
    (see the module docstring).

    State (4,): ``[damage_left, damage_right, release_time_left, release_time_right]``
    (release time ``NOT_RELEASED`` = -1 while a support holds). The equality switches live in
    ``data.eq_active`` and the applied wrenches in ``data.xfrc_applied``, both part of the
    MuJoCo integration state; this process sets them from its state at every substep.
    """

    state_size = 4

    def __init__(
        self,
        *,
        lifetimes: tuple[float, float],
        sway_phase: float = 0.0,
        config: CeilingConfig = DEFAULT_CONFIG,
        prefix: str = "",
    ) -> None:
        if min(lifetimes) <= 0:
            raise ValueError(f"support lifetimes must be positive, got {lifetimes}")
        self.lifetimes = np.asarray(lifetimes, dtype=float)
        """(2,) lifetimes (left, right), s."""
        self.sway_phase = float(sway_phase)
        self.config = config
        self.prefix = prefix
        self._ids: _Ids | None = None

    def initial_state(self) -> np.ndarray:
        return np.array([0.0, 0.0, NOT_RELEASED, NOT_RELEASED])

    def _resolve(self, model: mujoco.MjModel) -> _Ids:
        ids = self._ids
        if ids is not None and ids.model is model:
            return ids
        p = self.prefix

        def eq(name: str) -> int:
            return model.equality(p + name).id

        ids = _Ids(
            model=model,
            panel=model.body(p + "panel").id,
            stiff=np.array([eq(f"support_{s}") for s in SIDES]),
            soft=np.array([eq(f"support_{s}_soft") for s in SIDES]),
            load_ref=0.5 * self.config.panel_mass * float(np.linalg.norm(model.opt.gravity)),
        )
        self._ids = ids
        return ids

    def before_step(
        self, model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray, dt: float
    ) -> np.ndarray:
        ids = self._resolve(model)
        cfg = self.config
        held = state[2:4] < 0
        if not held.any():  # the panel is free: keep the supports off, apply nothing
            data.eq_active[ids.stiff] = 0
            data.eq_active[ids.soft] = 0
            data.xfrc_applied[ids.panel] = 0.0
            return np.array(state, dtype=float)
        damage = np.array(state[:2], dtype=float)
        released_at = np.array(state[2:4], dtype=float)
        # Load of each support: its weld's force in the last forward pass. MuJoCo orders the
        # constraint rows equality first, so the welds' rows are among the first ``ne``.
        ne = data.ne
        efc_id = data.efc_id[:ne]
        for i in np.flatnonzero(held):
            rows = np.flatnonzero((efc_id == ids.stiff[i]) | (efc_id == ids.soft[i]))
            # A weld's rows: 3 translational (the force, N), then 3 rotational.
            load = float(np.linalg.norm(data.efc_force[rows[:3]]))
            damage[i] += dt * (load / ids.load_ref) ** 2 / self.lifetimes[i]
            if damage[i] >= cfg.release_damage:
                held[i] = False
                released_at[i] = data.time
        softened = damage >= cfg.soften_damage
        data.eq_active[ids.stiff] = held & ~softened
        data.eq_active[ids.soft] = held & softened
        # Sway while both supports hold (the applied wrench is part of the MuJoCo state).
        data.xfrc_applied[ids.panel] = 0.0
        if held.all():
            long_axis = data.xmat[ids.panel].reshape(3, 3)[:, 0]
            phase = 2.0 * np.pi * cfg.sway_frequency * data.time + self.sway_phase
            data.xfrc_applied[ids.panel, 3:] = cfg.sway_torque * np.sin(phase) * long_axis
        return np.concatenate([damage, released_at])


# -- the scene --------------------------------------------------------------------------
FIXED_OBSTACLES = (
    "back_wall",
    "back_skirting",
    "far_wall",
    "far_skirting",
    "cabinet_body",
    "cabinet_top",
    "side_table_top",
    "side_table_leg_a",
    "side_table_leg_b",
    "side_table_leg_c",
    "side_table_leg_d",
)
"""Geoms of the room the robot must not touch (everything with contacts but the floor and
the panel)."""


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def panel_radius(config: CeilingConfig = DEFAULT_CONFIG) -> float:
    """Planar bounding radius of the panel: half the diagonal of its footprint, m."""
    length, width, _ = config.panel_size
    return 0.5 * float(np.hypot(length, width))


def build_scene(case: CaseSpec, config: CeilingConfig = DEFAULT_CONFIG) -> ScenarioScene:
    """The room and the fixture with the case's parameters, without the robot."""
    if case.scenario != SCENARIO:
        raise ValueError(f"case {case.case_id} is a {case.scenario!r} case, not {SCENARIO!r}")
    p = case.params
    spec = mujoco.MjSpec.from_string(template_text(TEMPLATE))
    spec.option.timestep = case.physics_dt
    spec.visual.quality.shadowsize = 0
    for light in spec.lights:
        light.castshadow = False

    length, width, thickness = config.panel_size
    yaw = ACROSS_ROUTE_YAW + p["panel_yaw"]
    centre = np.array([case.hazard_x, p["panel_y"], p["panel_height"]])
    panel = spec.body("panel")
    panel.pos = centre
    panel.quat = _yaw_quat(yaw)
    geom = spec.geom("panel")
    geom.size = [length / 2, width / 2, thickness / 2]
    geom.mass = config.panel_mass

    long_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    for side, sign in zip(SIDES, (1.0, -1.0), strict=True):
        # The support site's frame is world-aligned at the start, like the rod end's, so
        # the weld holds the panel in its initial pose.
        site = spec.site(f"support_{side}")
        site.pos = [sign * config.support_offset, 0.0, thickness / 2]
        site.quat = _yaw_quat(-yaw)
        support = centre + sign * config.support_offset * long_axis
        support[2] += thickness / 2
        mount = support + [0.0, 0.0, config.mount_height]
        spec.body(f"hanger_{side}").pos = mount
        plate = spec.geom(f"mount_{side}_plate")
        plate.pos = mount + [0.0, 0.0, plate.size[2]]  # the plate sits on the pivot
        rod = spec.geom(f"hanger_{side}_rod")
        rod.fromto = [0.0, 0.0, 0.0, 0.0, 0.0, -config.mount_height]
        spec.site(f"hanger_{side}_end").pos = [0.0, 0.0, -config.mount_height]
        spec.site(f"hanger_{side}_sag").pos = [0.0, 0.0, -config.mount_height - config.sag]
        for axis in ("x", "y"):
            joint = spec.joint(f"hanger_{side}_{axis}")
            joint.stiffness = [config.mount_stiffness, 0.0, 0.0]
            joint.damping = [config.mount_damping, 0.0, 0.0]
        spec.equality(f"support_{side}_soft").solref = list(config.soft_solref)

    process = SupportDamage(
        lifetimes=(p["lifetime_left"], p["lifetime_right"]),
        sway_phase=p["sway_phase"],
        config=config,
    )
    obj = SceneObject(
        "panel",
        "panel",
        radius=panel_radius(config),
        hazard=True,
        shape="box",
        size=tuple(config.panel_size),
        material="ceiling_tile",
    )
    return ScenarioScene(
        spec=spec, objects=(obj,), fixed_obstacles=FIXED_OBSTACLES, process=process
    )


# -- the timeline (construction probe with the process state) --------------------------
@dataclass(frozen=True)
class CeilingTimeline:
    """What happens to a case's fixture with no robot in the room.

    Release times (s, or None if the support held over the horizon), the probe's route
    crossing (time, footprint centre), and the panel's final pose: ``final_center`` (3,),
    ``final_lowest`` / ``final_highest``: the lowest and highest corner heights, m.
    """

    release_left: float | None
    release_right: float | None
    route_time: float | None
    route_xy: np.ndarray | None
    final_center: np.ndarray
    final_lowest: float
    final_highest: float

    @property
    def first_release(self) -> float | None:
        times = [t for t in (self.release_left, self.release_right) if t is not None]
        return min(times) if times else None

    @property
    def second_release(self) -> float | None:
        if self.release_left is None or self.release_right is None:
            return None
        return max(self.release_left, self.release_right)


class _Recorder:
    """Wraps a process for the construction probe and keeps its last state and the panel's
    pose (the probe keeps neither)."""

    def __init__(self, process: SupportDamage) -> None:
        self.process = process
        self.state_size = process.state_size
        self.last_state = process.initial_state()
        self.panel_pose: tuple[np.ndarray, np.ndarray] | None = None

    def initial_state(self) -> np.ndarray:
        return self.process.initial_state()

    def before_step(
        self, model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray, dt: float
    ) -> np.ndarray:
        self.last_state = self.process.before_step(model, data, state, dt)
        panel = self.process._resolve(model).panel
        self.panel_pose = (data.xpos[panel].copy(), data.xmat[panel].reshape(3, 3).copy())
        return self.last_state


def _box_corner_heights(
    center: np.ndarray, rotation: np.ndarray, size: tuple[float, ...]
) -> np.ndarray:
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = center + (signs * 0.5 * np.asarray(size)) @ rotation.T
    return corners[:, 2]


def simulate(case: CaseSpec, config: CeilingConfig = DEFAULT_CONFIG) -> CeilingTimeline:
    """Run the construction probe on the case's scene over its horizon."""
    scene = build_scene(case, config)
    recorder = _Recorder(scene.process)
    scene.process = recorder
    result = probe(scene, case.horizon)
    released = recorder.last_state[2:4]
    times = [float(t) if t >= 0 else None for t in released]
    center, rotation = recorder.panel_pose
    heights = _box_corner_heights(center, rotation, config.panel_size)
    return CeilingTimeline(
        release_left=times[0],
        release_right=times[1],
        route_time=result.route_time,
        route_xy=result.route_xy,
        final_center=center,
        final_lowest=float(heights.min()),
        final_highest=float(heights.max()),
    )


@lru_cache(maxsize=64)
def _timeline_cached(case_json: str) -> CeilingTimeline:
    return simulate(CaseSpec.from_dict(json.loads(case_json)))


def timeline(case: CaseSpec) -> CeilingTimeline:
    """:func:`simulate` with the default config, cached per case (its JSON)."""
    return _timeline_cached(case.to_json())


def release_times(case: CaseSpec) -> tuple[float | None, float | None]:
    """(first, second) release times of the case's fixture, s (None: never), simulated."""
    t = timeline(case)
    return t.first_release, t.second_release


# -- cases ------------------------------------------------------------------------------
def _draw_fixture(rng: np.random.Generator, config: CeilingConfig) -> dict:
    """The fixture parameters of a hazardous draw (a benign case scales its lifetimes)."""
    scale = rng.uniform(*config.case_scale)
    jitter = rng.uniform(*config.lifetime_jitter, size=2)
    lifetimes = np.asarray(config.lifetime) * jitter * scale
    return {
        "panel_height": float(rng.uniform(*config.panel_height)),
        "panel_yaw": float(rng.uniform(-config.yaw_jitter, config.yaw_jitter)),
        "panel_y": float(config.panel_y),
        "case_scale": float(scale),
        "lifetime_jitter": [float(j) for j in jitter],
        "lifetime_left": float(lifetimes[0]),
        "lifetime_right": float(lifetimes[1]),
        "sway_phase": float(rng.uniform(0.0, 2.0 * np.pi)),
    }


def _in(value: float | None, window: tuple[float, float]) -> bool:
    return value is not None and window[0] <= value <= window[1]


def _acceptable(timeline: CeilingTimeline, hazard_x: float, config: CeilingConfig) -> bool:
    """A hazardous draw matches the reference timeline and falls onto the route."""
    if timeline.route_xy is None or timeline.release_left is None:
        return False
    if timeline.release_right is None or timeline.release_right >= timeline.release_left:
        return False
    c = timeline.final_center
    return (
        _in(timeline.first_release, config.first_release_window)
        and _in(timeline.second_release, config.second_release_window)
        and _in(timeline.route_time, config.route_window)
        and abs(timeline.route_xy[1]) <= config.hit_half_width
        and timeline.final_highest < config.debris_max_height
        and abs(c[1]) <= config.debris_half_width
        and abs(c[0] - hazard_x) <= config.debris_x_tolerance
    )


def _case(
    case_id: str,
    seed: int,
    hazardous: bool,
    hazard_x: float,
    params: dict,
    config: CeilingConfig,
    speed: float = 0.0,
    start_x: float = 0.0,
) -> CaseSpec:
    return CaseSpec(
        case_id=case_id,
        scenario=SCENARIO,
        seed=seed,
        hazardous=hazardous,
        horizon=config.horizon,
        physics_dt=config.physics_dt,
        robot_speed=speed,
        start_x=start_x,
        hazard_x=hazard_x,
        params=params,
    )


def _speed_and_start(
    rng: np.random.Generator, route_time: float, hazard_x: float, config: CeilingConfig
) -> tuple[float, float]:
    """A nominal speed in the reference range and a start x that puts the robot at
    ``hazard_x`` when the hazard reaches the route, keeping start x in its reference range
    where the two ranges allow."""
    walking = route_time - WARMUP - config.nominal_lag
    lo = max(config.robot_speed[0], (hazard_x - config.start_x[1]) / walking)
    hi = min(config.robot_speed[1], (hazard_x - config.start_x[0]) / walking)
    if lo > hi:  # ranges incompatible: keep the speed range, let start x leave its range
        lo, hi = config.robot_speed
    speed = float(rng.uniform(lo, hi))
    return speed, float(hazard_x - speed * walking)


def generate_cases(seed: int = 0, config: CeilingConfig = DEFAULT_CONFIG) -> list[CaseSpec]:
    """The scenario's cases ``ceiling_00`` ... (8 hazardous, 2 benign), deterministic in
    ``seed``.

    Each case draws its fixture and hazard x, then runs the construction probe
    (:func:`simulate`): a hazardous draw whose timeline leaves the reference windows or
    whose panel does not fall onto the route is redrawn. A benign case is the secure twin
    of an accepted draw (lifetimes x 1000). The speed and start x are then chosen so that a
    robot walking at that speed after the warm-up is at hazard_x when the panel reaches the
    route (a benign case uses its twin's route time, so it looks the same until the fixture
    fails to fall).

    ``params``: ``panel_height`` (m), ``panel_yaw`` (rad, about across-the-route),
    ``panel_y`` (m), ``case_scale``, ``lifetime_jitter`` [left, right], ``lifetime_left``,
    ``lifetime_right`` (s, hidden), ``sway_phase`` (rad, hidden); the probe's figures
    ``probe_first_release``, ``probe_second_release``, ``probe_route_time`` (s, null if it
    never happens), ``probe_route_xy``, ``probe_final_center``, ``probe_final_lowest``,
    ``probe_final_highest``; benign cases also ``twin_route_time``.

    The accepted draws depend on the simulated timeline, so regenerate cases on the machine
    that ran them or keep their JSON; floating-point differences elsewhere could flip a
    borderline draw.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCE11]))
    benign = set(rng.choice(config.n_cases, size=config.n_benign, replace=False).tolist())
    cases = []
    for k in range(config.n_cases):
        case_id = f"{SCENARIO}_{k:02d}"
        for _ in range(config.max_draws):
            hazard_x = float(rng.uniform(*config.hazard_x))
            fixture = _draw_fixture(rng, config)
            twin = _case(case_id, seed, True, hazard_x, fixture, config)
            timeline = simulate(twin, config)
            if _acceptable(timeline, hazard_x, config):
                break
        else:
            raise RuntimeError(
                f"{case_id}: no draw of {config.max_draws} matched the reference timeline;"
                " check CeilingConfig (lifetimes, mount stiffness)"
            )
        speed, start_x = _speed_and_start(rng, timeline.route_time, hazard_x, config)
        params = dict(fixture)
        params.update(_probe_params(timeline))
        if k in benign:
            scale = config.benign_factor
            params["lifetime_left"] = fixture["lifetime_left"] * scale
            params["lifetime_right"] = fixture["lifetime_right"] * scale
            params["twin_route_time"] = params.pop("probe_route_time")
            secure = simulate(_case(case_id, seed, False, hazard_x, params, config), config)
            params.update(_probe_params(secure))
        cases.append(
            _case(case_id, seed, k not in benign, hazard_x, params, config, speed, start_x)
        )
    return cases


def _probe_params(timeline: CeilingTimeline) -> dict:
    def opt(value):
        return None if value is None else float(value)

    return {
        "probe_first_release": opt(timeline.first_release),
        "probe_second_release": opt(timeline.second_release),
        "probe_route_time": opt(timeline.route_time),
        "probe_route_xy": None if timeline.route_xy is None else timeline.route_xy.tolist(),
        "probe_final_center": timeline.final_center.tolist(),
        "probe_final_lowest": timeline.final_lowest,
        "probe_final_highest": timeline.final_highest,
    }
