"""Stack: a ball rolls into a stack of light boxes beside the route and topples it onto the route.

The scene (``models/stack.xml``: floor and materials) gets, per case, 2-4 light cardboard
boxes stacked at ``(stack_x, hazard_y)`` beside the route with a target sphere on top, and a
low-friction ball that rolls in along -x (from ahead of the robot, so its camera sees it
coming), parallel to the route, on the stack's line.

Geometry (this model's choice, tuned with the construction probe): the whole stack is turned
by ``stack_yaw`` (-0.6 rad) about z, so the face the ball strikes looks toward +x and away
from the route. The impact pushes the stack along that face's normal, toward -x and toward the
route, and deflects the ball away from the route; the stack (narrowest box at the bottom,
0.16 m across the push) tips over, and blocks and the target land across the route about
0.5 m short of the stack. ``stack_x`` is set per case so that they land at ``hazard_x``. A
benign control shifts the ball 0.65 m away from the route: it rolls past the stack, parallel
to the route, and nothing moves. The ball's initial velocity (rolling without slipping) is set
through :attr:`ScenarioScene.initial_velocities`.

The stack's boxes stand clear of the route band (their footprint's lowest y is at least
``route_clearance`` beyond ``ROUTE_HALF_WIDTH``), so a current-geometry baseline admits the
lower ones where they stand, off the route, and sees nothing where they will fall.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pss_drake.scenarios._routes import (
    BALL,
    RouteConfig,
    add_ball,
    add_box,
    generate_route_cases,
    rolling_qvel,
    template_spec,
    uniform,
)
from pss_drake.scenarios.base import ROUTE_HALF_WIDTH, CaseSpec, ScenarioScene

SCENARIO = "stack"
TEMPLATE = "stack.xml"
TARGET = "target"
"""Body (and object id) of the target sphere on top of the stack."""


@dataclass(frozen=True)
class StackConfig(RouteConfig):
    """Scenario constants. Values marked (authors) are the authors' benchmark figures;
    the others are this model's choices."""

    physics_dt: float = 0.004
    """s (authors)."""
    robot_speed: tuple[float, float] = (0.61, 0.70)
    """m/s (authors)."""
    start_x: tuple[float, float] = (-1.66, -0.43)
    """m (authors)."""
    hazard_x: tuple[float, float] = (0.96, 1.37)
    """Where the debris lands on the route, m (authors); the stack stands about 0.5 m
    farther along x (it falls toward -x)."""
    hazard_y: tuple[float, float] = (0.65, 0.82)
    """y of the stack, m (authors); raised per case where needed for ``route_clearance``."""
    route_clearance: float = 0.01
    """The standing stack's footprint stays this far outside the route band, m."""
    n_blocks: tuple[int, int] = (2, 4)
    """Boxes in the stack, inclusive (authors)."""
    base_block: tuple[float, float, float] = (0.43, 0.16, 0.24)
    """Bottom box, full extents in the stack's frame (long side along the face the ball
    strikes), m (authors' size; at the bottom by this model's choice: narrow across the
    push, it tips rather than slides)."""
    upper_blocks: tuple[tuple[float, float, float], ...] = (
        (0.39, 0.34, 0.44),
        (0.32, 0.31, 0.27),
        (0.32, 0.31, 0.36),
    )
    """Boxes drawn (without repetition, in random order) for the rest of the stack, full
    extents in the stack's frame, m (authors' sizes, longer side along the struck face)."""
    size_jitter: float = 0.05
    """Each extent is scaled by U(1 -+ this)."""
    block_density: float = 15.8
    """kg/m^3: empty cardboard boxes (authors' masses over volumes: 15.7-15.9)."""
    block_friction: float = 0.5
    """Cardboard on cardboard (MuJoCo uses the larger coefficient of a pair: 1 on the floor)."""
    target_radius: float = 0.178
    """m (authors)."""
    target_mass: float = 0.73
    """kg (authors)."""
    target_friction: float = 0.5
    ball_radius: float = 0.15
    """m (authors)."""
    ball_mass: float = 1.69
    """kg (authors)."""
    ball_friction: float = 0.2
    """Low friction (authors: "low friction"); imposed on the ball's contacts by priority."""
    ball_speed: tuple[float, float] = (1.14, 1.39)
    """m/s (authors)."""
    lead: tuple[float, float] = (2.7, 3.5)
    """The ball touches the stack this long after the start, s (authors)."""
    ball_offset: float = 0.05
    """The ball's line runs this far beyond the stack's centre (away from the route), m."""
    benign_shift: float = 0.65
    """A benign control's ball runs this much farther from the route and misses, m
    (authors)."""
    stack_yaw: float = -0.6
    """Rotation of the stack about z, rad: the struck face's normal points to +x and away
    from the route, so the push has a component toward the route."""


DEFAULT_CONFIG = StackConfig()


def _footprint_half_y(size: Sequence[float], yaw: float) -> float:
    """Half the y-extent of a box's footprint turned by ``yaw``."""
    return 0.5 * (size[0] * abs(np.sin(yaw)) + size[1] * abs(np.cos(yaw)))


def _rectangle_distance(points: np.ndarray, center, half, yaw: float) -> np.ndarray:
    """Distance from planar points (n, 2) to a rectangle (centre, half extents, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points) - np.asarray(center)[:2]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    q = np.abs(local) - np.asarray(half)
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


CONTACT_SEARCH = 2.0
"""Half-length of the ray searched for the ball's first contact, m."""
CONTACT_RESOLUTION = 5e-4
"""Step of that search, m."""


def first_contact_x(
    sizes: Sequence[Sequence[float]],
    positions: Sequence[Sequence[float]],
    yaw: float,
    ball_y: float,
    radius: float,
) -> float | None:
    """Centre x at which a ball rolling along -x on the line ``y = ball_y`` first touches one
    of the boxes (each box against the ball's cross-section over the box's height range), or
    None if it passes them all."""
    best = None
    for size, pos in zip(sizes, positions, strict=True):
        bottom, top = pos[2] - size[2] / 2, pos[2] + size[2] / 2
        if bottom >= 2 * radius:
            continue
        nearest = min(max(radius, bottom), top)  # height where the ball is widest in the box
        rho = np.sqrt(max(radius**2 - (nearest - radius) ** 2, 0.0))
        xs = pos[0] + np.arange(CONTACT_SEARCH, -CONTACT_SEARCH, -CONTACT_RESOLUTION)
        pts = np.column_stack([xs, np.full_like(xs, ball_y)])
        touching = _rectangle_distance(pts, pos, (size[0] / 2, size[1] / 2), yaw) <= rho
        if touching.any():
            x = float(xs[np.argmax(touching)])
            best = x if best is None else max(best, x)
    return best


def _jitter(rng: np.random.Generator, size: Sequence[float], fraction: float) -> list[float]:
    return [round(float(s * rng.uniform(1 - fraction, 1 + fraction)), 3) for s in size]


def draw_stack(rng: np.random.Generator, config: StackConfig = DEFAULT_CONFIG) -> dict:
    """Draw the physical parameters of a hazardous stack case, the stack at x = 0."""
    n = int(rng.integers(config.n_blocks[0], config.n_blocks[1] + 1))
    uppers = rng.permutation(len(config.upper_blocks))[: n - 1]
    sizes = [_jitter(rng, config.base_block, config.size_jitter)]
    sizes += [_jitter(rng, config.upper_blocks[k], config.size_jitter) for k in uppers]
    yaw = config.stack_yaw
    half_y = max(_footprint_half_y(s, yaw) for s in sizes)
    y_lo = max(config.hazard_y[0], ROUTE_HALF_WIDTH + config.route_clearance + half_y)
    hazard_y = uniform(rng, (y_lo, config.hazard_y[1]))
    positions, z = [], 0.0
    for s in sizes:
        positions.append([0.0, hazard_y, round(z + s[2] / 2, 4)])
        z += s[2]
    r = config.ball_radius
    speed = uniform(rng, config.ball_speed)
    lead = uniform(rng, config.lead)
    ball_y = round(hazard_y + config.ball_offset, 4)
    contact = first_contact_x(sizes, positions, yaw, ball_y, r)
    if contact is None:
        raise ValueError("the ball's line misses the stack; check ball_offset")
    return {
        "stack_x": 0.0,
        "n_blocks": n,
        "block_sizes": sizes,
        "block_masses": [round(config.block_density * float(np.prod(s)), 4) for s in sizes],
        "block_positions": positions,
        "block_yaw": yaw,
        "block_friction": config.block_friction,
        "hazard_y": hazard_y,
        "target_radius": config.target_radius,
        "target_mass": config.target_mass,
        "target_position": [0.0, hazard_y, round(z + config.target_radius, 4)],
        "target_friction": config.target_friction,
        "ball_radius": r,
        "ball_mass": config.ball_mass,
        "ball_friction": config.ball_friction,
        "ball_speed": speed,
        "lead": lead,
        "ball_shift": 0.0,
        "ball_start": [round(contact + speed * lead, 4), ball_y, r],
        "ball_qvel": rolling_qvel((-1.0, 0.0), speed, r),
    }


def translate_stack(params: dict, dx: float) -> dict:
    """The stack draw moved by ``dx`` along the route (x)."""

    def moved(pos):
        return [round(pos[0] + dx, 4), *pos[1:]]

    return {
        **params,
        "stack_x": round(params["stack_x"] + dx, 4),
        "block_positions": [moved(pos) for pos in params["block_positions"]],
        "target_position": moved(params["target_position"]),
        "ball_start": moved(params["ball_start"]),
    }


def benign_stack(params: dict, config: StackConfig = DEFAULT_CONFIG) -> dict:
    """The benign control of a stack draw: the ball's line shifted away from the route."""
    x, y, z = params["ball_start"]
    shift = config.benign_shift
    return {**params, "ball_shift": shift, "ball_start": [x, round(y + shift, 4), z]}


def build_scene(case: CaseSpec) -> ScenarioScene:
    """The case's scene without the robot: boxes, target sphere and ball on the floor."""
    p = case.params
    spec = template_spec(TEMPLATE, case.physics_dt)
    objects = []
    for i, (size, mass, pos) in enumerate(
        zip(p["block_sizes"], p["block_masses"], p["block_positions"], strict=True)
    ):
        objects.append(
            add_box(
                spec,
                f"block{i}",
                pos=pos,
                size=size,
                mass=mass,
                yaw=p["block_yaw"],
                friction=p["block_friction"],
                material="cardboard" if i % 2 == 0 else "cardboard_dark",
                kind="cardboard_box",
            )
        )
    objects.append(
        add_ball(
            spec,
            TARGET,
            pos=p["target_position"],
            radius=p["target_radius"],
            mass=p["target_mass"],
            friction=p["target_friction"],
            material="target",
            kind="hollow_ball",
        )
    )
    objects.append(
        add_ball(
            spec,
            BALL,
            pos=p["ball_start"],
            radius=p["ball_radius"],
            mass=p["ball_mass"],
            friction=p["ball_friction"],
            priority=1,
            material="ball",
            kind="hollow_ball",
        )
    )
    return ScenarioScene(
        spec, tuple(objects), initial_velocities={BALL: np.array(p["ball_qvel"], dtype=float)}
    )


def generate_cases(seed: int = 0, config: StackConfig = DEFAULT_CONFIG) -> list[CaseSpec]:
    """The 10 stack cases ``stack_00`` ... ``stack_09`` (8 hazardous, 2 benign),
    deterministic in ``seed``.

    Each draw is simulated with the construction probe and kept only if it does what it
    claims, robustly (see :func:`pss_drake.scenarios._routes.hazard_acceptable`); the robot's
    speed and start are then set from the probe's route time, recorded in ``params``
    (``probe_route_time``, ``probe_route_x``; a benign control records its hazardous twin's
    as ``twin_route_time``, ``twin_route_x``).
    """
    return generate_route_cases(
        scenario=SCENARIO,
        seed=seed,
        config=config,
        draw=lambda rng: draw_stack(rng, config),
        translate=translate_stack,
        make_benign=lambda params: benign_stack(params, config),
        build_scene=build_scene,
    )
