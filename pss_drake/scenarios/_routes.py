"""What the two ball-driven route scenarios (stack, dominoes) share.

Both put free bodies beside the route and roll a ball into them so that something falls onto
the route. This module holds the common parts: adding boxes and balls to a template spec, the
initial velocity of a ball that rolls without slipping, bounding radii, and the seeded case
generator. The generator draws a case's physical parameters, simulates them with the
construction probe (:mod:`pss_drake.scenarios.probe`), keeps only draws whose event is robust
and reaches the route where and when it should, and then places the robot: at its nominal
speed, after the warm-up, it arrives at ``hazard_x`` about when the hazard reaches the route.
A benign control is the same draw with the miss applied (ball shifted, gap in the chain); its
robot timing comes from its hazardous twin.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from pss_drake.scenarios.base import (
    ADMIT_HEIGHT,
    ROUTE_HALF_WIDTH,
    WARMUP,
    CaseSpec,
    ScenarioScene,
    SceneObject,
)
from pss_drake.scenarios.probe import ProbeResult, probe
from pss_drake.scenes import template_text

BALL = "ball"
"""Body (and object id) of the rolling ball in both scenarios."""
SPIN_FRICTION = (0.005, 0.0001)
"""Torsional and rolling friction of every object: MuJoCo's defaults (inactive at the default
contact dimension 3, so the balls roll freely)."""


@dataclass(frozen=True)
class RouteConfig:
    """Case-generation rules shared by the route scenarios.

    Horizon, case counts and speed ranges are the authors' benchmark; the acceptance and
    timing rules are this generator's choices.
    """

    n_cases: int = 10
    """Base cases per scenario (authors)."""
    n_benign: int = 2
    """Benign controls among them (authors)."""
    horizon: float = 14.0
    """Episode length, s (authors)."""
    physics_dt: float = 0.004
    """Physics step, s; a divisor of the 0.02 s control period."""
    robot_speed: tuple[float, float] = (0.61, 0.70)
    """Range of the robot's nominal speed, m/s."""
    start_x: tuple[float, float] = (-1.66, -0.43)
    """Range of the robot's start x, m; speed and start are chosen together to fit it."""
    hazard_x: tuple[float, float] = (0.96, 1.37)
    """Range of ``hazard_x``, m: where the debris lands on the route."""
    arrival_offset: tuple[float, float] = (-0.3, 0.0)
    """At its nominal speed from the end of the warm-up, the robot's centre would reach
    ``hazard_x`` this long after the debris lands there, s (drawn per case). Slightly early:
    the robot takes ~0.3 s to reach its speed, so it actually arrives about as the debris
    lands, under it."""
    max_delay: float = 1.5
    """The hazard must reach the route band within this long after the ball arrives, s: the
    event follows the ball's impact, it is not a slow creep."""
    core_half_width: float = 0.25
    """Debris *lands on the route* when an object's centre comes within this distance of the
    route's centre line, low (at most ``ADMIT_HEIGHT``), m: where a walking Go1 (about
    0.3 m wide) is, not only at the edge of the probe's band."""
    core_delay: float = 1.0
    """Debris must land on the route within this long after the probe's route time, s."""
    landing_tolerance: float = 0.15
    """After placement, the landing point lies within this distance of ``hazard_x``, m."""
    route_x_tolerance: float = 0.4
    """The probe's route point (first touch of the band) lies within this distance of
    ``hazard_x`` along x, m."""
    speed_perturbation: float = 0.01
    """Robustness check: the outcome must not change when the ball's speed is scaled by
    1 -+ this (the robot's contacts perturb the solver in an episode)."""
    route_time_tolerance: float = 0.3
    """... and the route and landing times must move by at most this, s."""
    max_attempts: int = 60
    """Draws tried per case before giving up."""


# -- scene construction -----------------------------------------------------------------
def template_spec(name: str, physics_dt: float) -> mujoco.MjSpec:
    """A template of :mod:`pss_drake.models` as a spec, timestep set, shadows off."""
    spec = mujoco.MjSpec.from_string(template_text(name))
    spec.option.timestep = physics_dt
    spec.visual.quality.shadowsize = 0
    for light in spec.lights:
        light.castshadow = False
    return spec


def yaw_quat(yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def box_radius(size: Sequence[float]) -> float:
    """Planar bounding radius of a box about its centre in any orientation: half its space
    diagonal (the farthest a corner can be from the centre), m."""
    return 0.5 * float(np.linalg.norm(size))


def add_box(
    spec: mujoco.MjSpec,
    name: str,
    *,
    pos: Sequence[float],
    size: Sequence[float],
    mass: float,
    yaw: float = 0.0,
    friction: float = 1.0,
    material: str = "",
    kind: str = "",
) -> SceneObject:
    """Add a free box body ``name`` (full extents ``size``, its MJCF ``material`` for the
    renderer) and return its inventory entry, of material class ``kind``
    (:data:`pss_drake.knowledge.MATERIALS`)."""
    body = spec.worldbody.add_body(name=name, pos=list(pos), quat=yaw_quat(yaw))
    body.add_freejoint(name=name)
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * s for s in size],
        mass=mass,
        friction=[friction, *SPIN_FRICTION],
        material=material,
    )
    size = tuple(map(float, size))
    return SceneObject(name, name, box_radius(size), shape="box", size=size, material=kind)


def add_ball(
    spec: mujoco.MjSpec,
    name: str,
    *,
    pos: Sequence[float],
    radius: float,
    mass: float,
    friction: float = 1.0,
    priority: int = 0,
    material: str = "",
    kind: str = "",
) -> SceneObject:
    """Add a free solid sphere ``name`` and return its inventory entry. A geom with a higher
    ``priority`` imposes its own friction on its contacts (MuJoCo otherwise takes the larger
    of the two), which is how a low-friction ball stays low-friction on the floor."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=name)
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[radius, 0.0, 0.0],
        mass=mass,
        friction=[friction, *SPIN_FRICTION],
        priority=priority,
        material=material,
    )
    return SceneObject(
        name, name, float(radius), shape="sphere", size=(float(radius),), material=kind
    )


def rolling_qvel(direction: Sequence[float], speed: float, radius: float) -> list[float]:
    """Free-joint velocity (6,) of a ball on the floor rolling without slipping at ``speed``
    along the planar ``direction``: linear ``v`` (world), angular ``z x v / radius`` (the
    body frame equals the world frame at the unrotated start)."""
    d = np.asarray(direction, dtype=float)
    v = speed * d / np.linalg.norm(d)
    return [float(v[0]), float(v[1]), 0.0, float(-v[1] / radius), float(v[0] / radius), 0.0]


def uniform(rng: np.random.Generator, bounds: tuple[float, float], digits: int = 3) -> float:
    """A uniform draw from ``bounds``, rounded (cases are stored and read back as JSON)."""
    return round(float(rng.uniform(*bounds)), digits)


# -- acceptance -------------------------------------------------------------------------
@dataclass(frozen=True)
class Landing:
    """When and where debris first lands on the route's centre: ``time`` (s), ``x`` (m) of
    the object ``object_id``."""

    time: float
    x: float
    object_id: str


def landing(result: ProbeResult, config: RouteConfig) -> Landing | None:
    """The first time, within ``core_delay`` of the probe's route time, that an object other
    than the ball has its centre within ``core_half_width`` of the route's centre line and at
    most ``ADMIT_HEIGHT`` high; None if none does."""
    if result.route_time is None:
        return None
    soon = result.times <= result.route_time + config.core_delay
    best = None
    for name, track in result.positions.items():
        if name == BALL:
            continue
        low_on_route = (
            soon & (np.abs(track[:, 1]) <= config.core_half_width) & (track[:, 2] <= ADMIT_HEIGHT)
        )
        if low_on_route.any():
            k = int(np.argmax(low_on_route))
            if best is None or result.times[k] < best.time:
                best = Landing(float(result.times[k]), float(track[k, 0]), name)
    return best


def ball_stays_off_route(case: CaseSpec, result: ProbeResult) -> bool:
    """Whether the ball never enters the route band (it starts the event, it is not it)."""
    ball = result.positions[BALL]
    return bool(np.all(np.abs(ball[:, 1]) - case.params["ball_radius"] > ROUTE_HALF_WIDTH))


def hazard_acceptable(case: CaseSpec, result: ProbeResult, config: RouteConfig) -> bool:
    """A hazardous case is kept when its hazard reaches the route band after the ball arrives
    and soon after, the ball staying off the route, and debris lands on the route's centre at
    ``hazard_x``."""
    t = result.route_time
    if t is None or not case.params["lead"] <= t <= case.params["lead"] + config.max_delay:
        return False
    if abs(result.route_xy[0] - case.hazard_x) > config.route_x_tolerance:
        return False
    land = landing(result, config)
    if land is None or abs(land.x - case.hazard_x) > config.landing_tolerance:
        return False
    return ball_stays_off_route(case, result)


def with_ball_speed(case: CaseSpec, factor: float) -> CaseSpec:
    """The case with its ball's initial velocity scaled by ``factor``."""
    params = dict(case.params)
    params["ball_qvel"] = [factor * v for v in case.params["ball_qvel"]]
    return replace(case, params=params)


def _claims_hold(case: CaseSpec, result: ProbeResult, config: RouteConfig) -> bool:
    if case.hazardous:
        return hazard_acceptable(case, result, config)
    return result.route_time is None


SCREEN_MARGIN = 0.5
"""Extra time simulated past the latest acceptable landing when only the event matters, s."""


def event_horizon(case: CaseSpec, config: RouteConfig) -> float:
    """Simulated time that covers every acceptable event of ``case`` (the ball's arrival,
    the route band, the landing): enough for screening draws and perturbed copies."""
    latest = case.params["lead"] + config.max_delay + config.core_delay + SCREEN_MARGIN
    return min(case.horizon, latest)


def robust_probe(
    case: CaseSpec, build_scene: Callable[[CaseSpec], ScenarioScene], config: RouteConfig
) -> ProbeResult | None:
    """Probe ``case``; return the result if the case does what it claims (hazard accepted, or
    benign: nothing reaches the route) also with the ball's speed perturbed, else None. The
    case itself is simulated over its horizon; a hazardous case's perturbed copies only over
    its :func:`event_horizon`."""
    result = probe(build_scene(case), case.horizon)
    if not _claims_hold(case, result, config):
        return None
    horizon = event_horizon(case, config) if case.hazardous else case.horizon
    for factor in (1.0 - config.speed_perturbation, 1.0 + config.speed_perturbation):
        other = probe(build_scene(with_ball_speed(case, factor)), horizon)
        if not _claims_hold(case, other, config):
            return None
        if case.hazardous:
            a, b = landing(result, config), landing(other, config)
            moved = max(abs(other.route_time - result.route_time), abs(a.time - b.time))
            if moved > config.route_time_tolerance:
                return None
    return result


# -- the generator ----------------------------------------------------------------------
def speed_and_start(
    rng: np.random.Generator,
    land_time: float,
    arrival: float,
    hazard_x: float,
    config: RouteConfig,
) -> tuple[float, float] | None:
    """The robot's nominal speed and start x so that, walking at that speed from the end of
    the warm-up, it reaches ``hazard_x`` at ``land_time + arrival``; the speed is drawn from
    the part of its range that keeps start x in its range (None if there is none)."""
    walking = land_time + arrival - WARMUP
    if walking <= 0.0:
        return None
    lo = max(config.robot_speed[0], (hazard_x - config.start_x[1]) / walking)
    hi = min(config.robot_speed[1], (hazard_x - config.start_x[0]) / walking)
    if lo > hi:
        return None
    speed = round(float(rng.uniform(lo, hi)), 3)
    speed = min(max(speed, lo), hi)
    return speed, round(hazard_x - speed * walking, 4)


def generate_route_cases(
    *,
    scenario: str,
    seed: int,
    config: RouteConfig,
    draw: Callable[[np.random.Generator], dict],
    translate: Callable[[dict, float], dict],
    make_benign: Callable[[dict], dict],
    build_scene: Callable[[CaseSpec], ScenarioScene],
) -> list[CaseSpec]:
    """The scenario's ``config.n_cases`` cases, deterministic in ``seed``.

    ``draw(rng) -> params`` draws a hazardous configuration near x = 0 (params include
    ``lead``, ``ball_radius`` and ``ball_qvel``); ``translate(params, dx)`` moves all of it
    by ``dx`` along the route; ``make_benign(params)`` turns it into its benign control.
    Case ``i`` uses its own stream ``(seed, scenario, i)``: it draws ``hazard_x``, a
    configuration, probes it, moves it so that its debris lands on the route at
    ``hazard_x``, checks it again (robustly) and keeps the first draw that passes.
    """
    tag = zlib.crc32(scenario.encode())
    choose = np.random.default_rng([seed, tag])
    benign_ids = set(choose.choice(config.n_cases, config.n_benign, replace=False).tolist())
    cases = []
    for i in range(config.n_cases):
        rng = np.random.default_rng([seed, tag, i])
        hazardous = i not in benign_ids
        for attempt in range(config.max_attempts):
            hazard_x = uniform(rng, config.hazard_x)
            params = draw(rng)
            arrival = uniform(rng, config.arrival_offset)
            twin = CaseSpec(
                case_id=f"{scenario}_{i:02d}",
                scenario=scenario,
                seed=seed,
                hazardous=True,
                horizon=config.horizon,
                physics_dt=config.physics_dt,
                robot_speed=0.0,
                start_x=0.0,
                hazard_x=hazard_x,
                params=params,
            )
            land = landing(probe(build_scene(twin), event_horizon(twin, config)), config)
            if land is None:
                continue
            twin = replace(twin, params=translate(params, round(hazard_x - land.x, 4)))
            result = robust_probe(twin, build_scene, config)
            if result is None:
                continue
            land = landing(result, config)
            timing = speed_and_start(rng, land.time, arrival, hazard_x, config)
            if timing is None:
                continue
            figures = {
                "probe_route_time": round(float(result.route_time), 4),
                "probe_route_x": round(float(result.route_xy[0]), 4),
                "probe_route_y": round(float(result.route_xy[1]), 4),
                "probe_land_time": round(land.time, 4),
                "probe_land_x": round(land.x, 4),
            }
            case = twin
            if not hazardous:
                case = replace(twin, hazardous=False, params=make_benign(twin.params))
                if robust_probe(case, build_scene, config) is None:
                    continue
                figures = {
                    **{k: None for k in figures},
                    **{k.replace("probe_", "twin_"): v for k, v in figures.items()},
                }
            speed, start_x = timing
            params = {**case.params, "arrival_offset": arrival, "attempt": attempt, **figures}
            cases.append(replace(case, robot_speed=speed, start_x=start_x, params=params))
            break
        else:
            raise RuntimeError(
                f"{scenario} case {i}: no acceptable draw in {config.max_attempts} attempts"
                f" (seed {seed}); widen the ranges or raise max_attempts in the config"
            )
    return cases
