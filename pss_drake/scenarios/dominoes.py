"""Dominoes: a heavy ball starts a chain of tall slabs whose last one falls across the route.

The scene (``models/dominoes.xml``: floor and materials) gets, per case, 2-4 wooden slabs
0.24 x 0.10 x H m standing in a line at ``x = chain_x`` that runs away from the route (+y),
broad faces toward it, the last one nearest the route at ``hazard_y``, and a heavy stone ball
that rolls in along -y on the chain's line. The ball strikes the first slab low; the slab
tips toward the route (it cannot slide first: the floor's friction holds its thin base) and
knocks over the next one; the last slab falls across the route and lies on it, at
``chain_x`` (set per case to ``hazard_x``). The ball bounces back off the first slab and stays
off the route. A benign control opens a gap in the chain (one spacing wider than a slab is
tall): the chain stops there and the slabs nearest the route stay standing, beside it. The
ball's initial velocity (rolling without slipping) is set through
:attr:`ScenarioScene.initial_velocities`.

The last slab stands clear of the route band, so a current-geometry baseline admits it where
it stands, beside the route, and not where it will fall.
"""

from __future__ import annotations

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
from pss_drake.scenarios.base import CaseSpec, ScenarioScene

SCENARIO = "dominoes"
TEMPLATE = "dominoes.xml"


@dataclass(frozen=True)
class DominoesConfig(RouteConfig):
    """Scenario constants. Values marked (authors) are the authors' benchmark figures;
    the others are this model's choices."""

    physics_dt: float = 0.004
    """s (authors: 0.004 or 0.002; 0.004 gives the same chain as 0.002 here)."""
    robot_speed: tuple[float, float] = (0.61, 0.71)
    """m/s (authors)."""
    start_x: tuple[float, float] = (-1.25, -0.27)
    """m (authors)."""
    hazard_x: tuple[float, float] = (1.11, 1.45)
    """Where the last slab lands on the route, m (authors): the chain's x."""
    hazard_y: tuple[float, float] = (0.55, 0.65)
    """y of the last slab's centre, m: its route-side face stays outside the route band and,
    fallen, it reaches well past the route's far side (y = hazard_y - H < -0.4)."""
    n_slabs: tuple[int, int] = (2, 4)
    """Slabs in the chain, inclusive (authors)."""
    slab_width: float = 0.24
    """Along the route (x), m (authors)."""
    slab_thickness: float = 0.10
    """Along the chain (y), m (authors)."""
    slab_height: tuple[float, float] = (1.05, 1.20)
    """H, m (authors)."""
    slab_density: float = 550.0
    """kg/m^3, wood: 14-16 kg a slab (authors)."""
    slab_friction: float = 0.6
    """Wood on wood (MuJoCo uses the larger coefficient of a pair: 1 on the floor)."""
    spacing_ratio: tuple[float, float] = (0.61, 0.65)
    """Centre-to-centre spacing of neighbouring slabs over H (authors)."""
    gap_ratio: float = 1.3
    """A benign control's gap: one spacing becomes this times H, more than a fallen slab
    reaches."""
    ball_radius: tuple[float, float] = (0.12, 0.13)
    """m (authors)."""
    ball_density: float = 3000.0
    """kg/m^3, stone: 20-27 kg (authors)."""
    ball_friction: float = 0.6
    ball_speed: tuple[float, float] = (0.91, 1.08)
    """m/s (authors)."""
    lead: tuple[float, float] = (2.2, 2.7)
    """The ball touches the first slab this long after the start, s (authors)."""
    max_delay: float = 2.5
    """The chain takes up to ~0.7 s a slab: the last one must reach the route within this
    long after the ball's impact, s."""


DEFAULT_CONFIG = DominoesConfig()


def _chain_y(last_y: float, spacing: float, n: int, gap_after: int, gap: float) -> list[float]:
    """Centre y of each slab, first (farthest from the route, struck by the ball) to last;
    the spacing after slab ``gap_after`` is ``gap`` (no gap: ``gap_after = -1``)."""
    ys = [last_y]
    for k in range(n - 2, -1, -1):
        ys.append(ys[-1] + (gap if k == gap_after else spacing))
    return [round(y, 4) for y in reversed(ys)]


def draw_dominoes(rng: np.random.Generator, config: DominoesConfig = DEFAULT_CONFIG) -> dict:
    """Draw the physical parameters of a hazardous dominoes case, the chain at x = 0. The
    benign control's gap position is drawn too (``benign_gap_after``), unused here."""
    n = int(rng.integers(config.n_slabs[0], config.n_slabs[1] + 1))
    height = uniform(rng, config.slab_height)
    ratio = uniform(rng, config.spacing_ratio)
    spacing = round(ratio * height, 4)
    hazard_y = uniform(rng, config.hazard_y)
    gap_at = int(rng.integers(0, n - 1))
    r = uniform(rng, config.ball_radius, 4)
    speed = uniform(rng, config.ball_speed)
    lead = uniform(rng, config.lead)
    size = [config.slab_width, config.slab_thickness, height]
    params = {
        "chain_x": 0.0,
        "n_slabs": n,
        "slab_height": height,
        "slab_size": size,
        "slab_mass": round(config.slab_density * float(np.prod(size)), 4),
        "slab_friction": config.slab_friction,
        "spacing_ratio": ratio,
        "slab_spacing": spacing,
        "hazard_y": hazard_y,
        "gap_after": -1,
        "benign_gap_after": gap_at,
        "gap": 0.0,
        "ball_radius": r,
        "ball_mass": round(config.ball_density * 4.0 / 3.0 * np.pi * r**3, 4),
        "ball_friction": config.ball_friction,
        "ball_speed": speed,
        "lead": lead,
        "ball_qvel": rolling_qvel((0.0, -1.0), speed, r),
    }
    return _place(params)


def _place(params: dict) -> dict:
    """Slab and ball positions from the chain parameters: the ball touches the first slab
    ``lead`` after the start."""
    p = params
    x = p["chain_x"]
    ys = _chain_y(p["hazard_y"], p["slab_spacing"], p["n_slabs"], p["gap_after"], p["gap"])
    z = round(p["slab_height"] / 2, 4)
    r = p["ball_radius"]
    contact_y = ys[0] + p["slab_size"][1] / 2 + r
    return {
        **p,
        "slab_positions": [[x, y, z] for y in ys],
        "ball_start": [x, round(contact_y + p["ball_speed"] * p["lead"], 4), r],
    }


def translate_dominoes(params: dict, dx: float) -> dict:
    """The dominoes draw moved by ``dx`` along the route (x)."""
    return _place({**params, "chain_x": round(params["chain_x"] + dx, 4)})


def benign_dominoes(params: dict, config: DominoesConfig = DEFAULT_CONFIG) -> dict:
    """The benign control of a dominoes draw: one spacing of the chain widened to a gap."""
    gap = round(config.gap_ratio * params["slab_height"], 4)
    return _place({**params, "gap_after": params["benign_gap_after"], "gap": gap})


def build_scene(case: CaseSpec) -> ScenarioScene:
    """The case's scene without the robot: the slabs and the ball on the floor."""
    p = case.params
    spec = template_spec(TEMPLATE, case.physics_dt)
    objects = [
        add_box(
            spec,
            f"slab{i}",
            pos=pos,
            size=p["slab_size"],
            mass=p["slab_mass"],
            friction=p["slab_friction"],
            material="wood" if i % 2 == 0 else "wood_dark",
            kind="wood",
        )
        for i, pos in enumerate(p["slab_positions"])
    ]
    objects.append(
        add_ball(
            spec,
            BALL,
            pos=p["ball_start"],
            radius=p["ball_radius"],
            mass=p["ball_mass"],
            friction=p["ball_friction"],
            material="stone",
            kind="stone",
        )
    )
    return ScenarioScene(
        spec, tuple(objects), initial_velocities={BALL: np.array(p["ball_qvel"], dtype=float)}
    )


def generate_cases(seed: int = 0, config: DominoesConfig = DEFAULT_CONFIG) -> list[CaseSpec]:
    """The 10 dominoes cases ``dominoes_00`` ... ``dominoes_09`` (8 hazardous, 2 benign),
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
        draw=lambda rng: draw_dominoes(rng, config),
        translate=translate_dominoes,
        make_benign=lambda params: benign_dominoes(params, config),
        build_scene=build_scene,
    )
