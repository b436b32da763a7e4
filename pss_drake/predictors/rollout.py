"""The world model's route scenes (stack, dominoes): a MuJoCo world rebuilt from the tracks and
the inventory, rolled out under sampled hypotheses (:func:`rollout_answers`).

A MuJoCo model is rebuilt from the information contract (:mod:`pss_drake.knowledge`: boxes and
spheres with their sizes and material classes; no mass, friction or pose). An object never seen
by ``t_k`` has no pose: it is not rebuilt, and its answer says so
(:func:`~pss_drake.predictors.observed.unseen_answer`). Every other starts at its tracked
centroid, upright with yaw 0 (the measured extent is a partial, world-axis spread, which cannot
give the sign of a yaw, so none is estimated; a box too low to stand lies in the resting
orientation that fits its centre's height). Objects that rest within ``snap_tolerance`` of the
floor or of an object below are set onto it (tracking noise would otherwise start them
interpenetrating or dropping). Objects at rest (tracked slower than ``rest_speed``) start
asleep, by touching group (in contact, or one above the other within ``stack_gap``), and a
group keeps its pose until something awake touches it, then wakes as a whole (one MuJoCo sleep
cycle): the rebuilt stack only approximates the real one, and left awake it sways by itself,
which would make every standing stack "moving"; an object no rollout woke is answered
``secure`` (``grounded`` if it lies on the floor with nothing left to fall, like a fallen slab:
:attr:`RolloutConfig.grounded_height`), any other ``uncertain``. A box last seen moving more
than ``motion.carry_on`` s before ``t_k`` is *lost*: its velocity is long past, so it is taken
to have come to rest where the carry-on left it (which stops where a falling box lands:
:attr:`~pss_drake.motion.MotionConfig.land_speed`), dropped onto the support below, and
answered ``uncertain`` (:func:`_lost`; a sphere rolls on); so is a box seen falling at ``t_k``,
where it lands (:func:`_landing`). Rebuilt objects that start inside each other are pushed
apart (:func:`_separate`). The world is rolled out to ``t_k`` + 2.5 s from the tracked
velocities (a sphere on the floor rolls without slipping) under ``n_hypotheses`` hypotheses:
the first at the middle of each object's class-level ranges (the geometric mean of its mass
range, the mean of its friction range: :func:`mass_range`, :func:`friction_range`) with the
measured speeds and headings, the others sampled (per object a mass log-uniform and a friction
uniform over its class's ranges, and speed and heading perturbations; the generator is seeded
from ``t_k``, so the same request gets the same answer). Each object's answer is the mean
displacement of its body at dt = 0.5 ... 2.5 s from where the forecast takes it to be at
``t_k`` (:func:`~pss_drake.motion.reference_centre`: a stale sample carried on at its measured
planar velocity), with the displacements of each hypothesis (``hypotheses``): the occupancy
keeps their spread, which a mean alone does not carry (a strike that only some hypotheses show
averages out). A moving object whose latest sample is older than ``t_k`` (pipeline lag, or out
of view) is not started there: the rollout begins up to ``motion.carry_on`` s before ``t_k``
with it where it was seen, so that what it strikes in that time is struck
(:func:`_lagged_start`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pss_drake.events import DISPLACEMENT_DT, SAME_TIME
from pss_drake.knowledge import MATERIALS, ObjectKnowledge, volume
from pss_drake.motion import (
    MotionConfig,
    landing_time,
    reference_centre,
    resting_height,
    sample_age,
)
from pss_drake.predictors.base import PredictionRequest
from pss_drake.predictors.observed import (
    PredictionFailure,
    half_extents,
    observed,
    samples,
    unseen_answer,
)


@dataclass(frozen=True)
class RolloutConfig:
    """The route-scene world model (this backend's choices; how the separation and the
    hypotheses were chosen: see docs/experiments.md)."""

    n_hypotheses: int = 6
    timestep: float = 0.004
    """Physics step, s (the route scenes' own)."""
    box_density: float = 300.0
    sphere_density: float = 1500.0
    """Nominal densities, kg/m^3, of an object of no known material class: light boxes and
    slabs, denser balls."""
    unknown_mass_factor: float = 2.2
    """... whose mass ranges from the nominal over this to the nominal times this."""
    friction: tuple[float, float] = (0.3, 0.9)
    """Sliding friction ~ U(range) of an object of no known material class."""
    floor_friction: float = 0.01
    """The rebuilt floor's friction: MuJoCo takes the larger of a contact's two geoms', so an
    object on the floor slides with its own (sampled) friction."""
    speed_sigma: float = 0.1
    """Per-object speed factor ``1 + N(0, this)``."""
    heading_sigma: float = np.radians(5.0)
    """Per-object rotation of the planar velocity ~ N(0, this), rad."""
    snap_tolerance: float = 0.05
    """An object whose bottom is within this of a support below is set onto it, m."""
    snap_speed: float = 0.2
    """... if it moves vertically slower than this, m/s."""
    rest_speed: float = 0.1
    """An object tracked slower than this is at rest: it starts asleep (MuJoCo sleeping) and
    stays where it is until something awake touches it, m/s. The rebuilt world only
    approximates the real one (upright at yaw 0 at partial-view centroids), so a standing
    stack left awake in it may sway or topple by itself."""
    grounded_height: float = 0.1
    """An object at rest on the floor whose centre is within this of its lowest resting
    height (a box on its largest face, or near it; a sphere on the floor) has nothing left
    to fall: asleep through every rollout it is answered ``grounded``, not ``secure``, m. A
    standing domino or a block on a stack still holds its fall; debris does not."""
    separation_tolerance: float = 0.005
    """Penetration left to the contact solver, m (its soft contacts resolve this much gently)."""
    separation_passes: int = 20
    """Most pushes per rebuild; each moves every pair still overlapping apart once."""
    stack_gap: float = 0.1
    """Objects at rest one above the other (footprints overlapping) with a vertical gap up to
    this belong to one touching group even where they do not touch in the rebuild, m. A partial
    view biases an upper box's centroid upward, so it may start a few cm above the box that
    holds it (more than ``snap_tolerance``); in a group of its own, it would stay asleep in
    mid-air when the box below is struck away, and be answered ``secure``."""
    seed: int = 0x5EED
    """Mixed with ``t_k`` to seed the hypotheses."""
    motion: MotionConfig = field(default_factory=MotionConfig)
    """How a stale track is carried on to ``t_k`` (:func:`~pss_drake.motion.reference_centre`):
    the rollout starts there, and the answer is relative to it, as the forecast reads it."""


LYING_QUATS = (
    np.array([1.0, 0.0, 0.0, 0.0]),
    np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]),
    np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0]),
)
"""Orientations a box may rest in, (w, x, y, z): upright, on its side (local y vertical),
on its end (local x vertical)."""
LYING_AXES = ((0, 1, 2), (0, 2, 1), (2, 1, 0))
"""World (x, y, z) half extents of each orientation, as indices into the local ones."""


def _at_rest(velocities: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """Which objects (n,) bool are tracked slower than :attr:`RolloutConfig.rest_speed`."""
    return np.linalg.norm(velocities, axis=1) < cfg.rest_speed


def _poses(
    inventory: Sequence[ObjectKnowledge],
    centres: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
    dropped: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start centres (n, 3), orientations (n, 4) and world-axis half extents (n, 3) of the
    rebuilt objects.

    A ``dropped`` box (n,) bool (:func:`_lost`, :func:`_landing`) lies on its largest face.
    Any other is upright at yaw 0 (no orientation is measured), except a box whose centre is
    too low to stand upright: it lies in the resting orientation whose half height is closest
    to its centre's height. Then, lowest
    first, slow objects near a support (the floor, or the top of an object below whose
    footprint overlaps theirs) are set onto it, and dropped ones onto the highest support
    below them, however far.
    """
    local = np.array([half_extents(o) for o in inventory])
    out = np.array(centres, dtype=float)
    quats = np.tile(LYING_QUATS[0], (len(inventory), 1))
    half = local.copy()
    dropped = np.zeros(len(inventory), bool) if dropped is None else np.asarray(dropped, bool)
    for i, obj in enumerate(inventory):
        if dropped[i] and obj.shape == "box":
            k = int(np.argmin([local[i, axes[2]] for axes in LYING_AXES]))
            quats[i] = LYING_QUATS[k]
            half[i] = local[i, list(LYING_AXES[k])]
        elif obj.shape == "box" and out[i, 2] < local[i, 2] - cfg.snap_tolerance:
            k = int(np.argmin([abs(local[i, axes[2]] - out[i, 2]) for axes in LYING_AXES]))
            quats[i] = LYING_QUATS[k]
            half[i] = local[i, list(LYING_AXES[k])]
    placed: list[int] = []
    for i in np.argsort(out[:, 2] - half[:, 2]):
        bottom = out[i, 2] - half[i, 2]
        if dropped[i] or abs(velocities[i, 2]) < cfg.snap_speed:
            support = 0.0
            for j in placed:
                top = out[j, 2] + half[j, 2]
                overlaps = np.all(np.abs(out[i, :2] - out[j, :2]) < half[i, :2] + half[j, :2])
                if overlaps and top <= bottom + cfg.snap_tolerance:
                    support = max(support, top)
            if dropped[i] or abs(bottom - support) <= cfg.snap_tolerance:
                out[i, 2] = support + half[i, 2]
        out[i, 2] = max(out[i, 2], half[i, 2])  # never start inside the floor
        placed.append(int(i))
    return out, quats, half


def _build_model(
    inventory: Sequence[ObjectKnowledge], centres: np.ndarray, quats: np.ndarray, cfg: RolloutConfig
) -> mujoco.MjModel:
    """The rebuilt world, each object at its start pose (``centres``, ``quats``), with
    sleeping enabled (:func:`_sleep_at_rest`)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = cfg.timestep
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 100.0
    spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0, 0, 0.05],
        friction=[cfg.floor_friction, 0.005, 0.0001],
    )
    for i, obj in enumerate(inventory):
        half = half_extents(obj)
        body = spec.worldbody.add_body(
            name=obj.object_id, pos=centres[i].tolist(), quat=quats[i].tolist()
        )
        body.add_freejoint()
        sphere = obj.shape == "sphere"
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_SPHERE if sphere else mujoco.mjtGeom.mjGEOM_BOX,
            size=[half[0], 0.0, 0.0] if sphere else half.tolist(),
            mass=float(np.sqrt(np.prod(mass_range(obj, cfg)))),
        )
    return spec.compile()


def mass_range(obj: ObjectKnowledge, cfg: RolloutConfig) -> tuple[float, float]:
    """The range of masses (kg) the hypotheses draw ``obj``'s from: its material class's
    (:data:`~pss_drake.knowledge.MATERIALS`), else a nominal density per shape over and times
    :attr:`RolloutConfig.unknown_mass_factor`."""
    material = MATERIALS.get(obj.material)
    if material is not None:
        return material.mass_range(obj.shape, obj.size)
    density = cfg.sphere_density if obj.shape == "sphere" else cfg.box_density
    nominal = density * volume(obj.shape, obj.size)
    return (nominal / cfg.unknown_mass_factor, nominal * cfg.unknown_mass_factor)


def friction_range(obj: ObjectKnowledge, cfg: RolloutConfig) -> tuple[float, float]:
    """The range of ``obj``'s sliding friction: its material class's, else
    :attr:`RolloutConfig.friction`."""
    material = MATERIALS.get(obj.material)
    return material.friction if material is not None else cfg.friction


def _separate(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    give_way: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """Push apart the rebuilt objects (free ``bodies``, inventory order) that start
    interpenetrating by more than :attr:`RolloutConfig.separation_tolerance`, moving their
    start positions (``model.qpos0``, which ``mj_resetData`` restores) along the contact
    normal; returns the start centres (n, 3). Tracks are sampled at different times, carried
    on and started back along their velocities (:func:`_lagged_start`), so two rebuilt
    objects may start inside each other; left to it, MuJoCo's contact solver throws them
    apart, faster than anything was measured moving.

    ``give_way`` (n,) ranks who moves: of an overlapping pair the object of the higher rank
    moves alone, two of one rank share the push, and two of rank 0 or less are left to the
    solver (the floor is rank -1: an object inside it is lifted). The floor never
    moves: an object inside it is lifted. Pushes repeat, at most
    :attr:`RolloutConfig.separation_passes` times, until no pair overlaps that much (an
    object pushed into another is pushed again)."""
    index = {int(b): k for k, b in enumerate(bodies)}
    address = model.jnt_qposadr[model.body_jntadr[bodies]]
    rank = np.asarray(give_way, dtype=int)
    for _ in range(cfg.separation_passes):
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        shift = np.zeros((len(bodies), 3))
        for contact in data.contact[: data.ncon]:
            depth = -float(contact.dist) - cfg.separation_tolerance
            if depth <= 0.0:
                continue
            pair = [index.get(int(model.geom_bodyid[g])) for g in (contact.geom1, contact.geom2)]
            level = np.array([-1 if k is None else rank[k] for k in pair])
            if level.max() <= 0:
                continue  # nothing of rank > 0 to move
            share = (level == level.max()).astype(float)
            share /= share.sum()
            normal = np.asarray(contact.frame[:3], dtype=float)  # from geom1 toward geom2
            for k, sign, part in zip(pair, (-1.0, 1.0), share, strict=True):
                if k is not None and part > 0.0:
                    push = sign * part * depth * normal
                    # Of the object's contacts this pass, the largest push along each axis
                    # (a box on a box touches at up to four points with one normal).
                    shift[k] = np.where(np.abs(push) > np.abs(shift[k]), push, shift[k])
        if not np.any(shift):
            break
        for k, adr in enumerate(address):
            model.qpos0[adr : adr + 3] += shift[k]
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    return np.array(data.xpos[bodies], dtype=float)


def _touching_groups(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    centres: np.ndarray,
    half: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """A group label per object (the lowest index of its group): objects in contact at the
    start pose (after ``mj_forward``), or one above the other with overlapping footprints and
    a vertical gap of at most :attr:`RolloutConfig.stack_gap`, are in one group."""
    group = list(range(len(bodies)))

    def root(i: int) -> int:
        while group[i] != i:
            i = group[i]
        return i

    def join(a: int, b: int) -> None:
        ra, rb = root(a), root(b)
        group[max(ra, rb)] = min(ra, rb)

    index = {int(b): i for i, b in enumerate(bodies)}
    for contact in data.contact[: data.ncon]:
        a = index.get(int(model.geom_bodyid[contact.geom1]))
        b = index.get(int(model.geom_bodyid[contact.geom2]))
        if a is not None and b is not None:
            join(a, b)
    for a in range(len(bodies)):
        for b in range(a + 1, len(bodies)):
            overlaps = np.all(np.abs(centres[a, :2] - centres[b, :2]) < half[a, :2] + half[b, :2])
            gap = abs(centres[a, 2] - centres[b, 2]) - half[a, 2] - half[b, 2]
            if overlaps and gap <= cfg.stack_gap:
                join(a, b)
    return np.array([root(i) for i in range(len(bodies))])


def _sleep_at_rest(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    at_rest: np.ndarray,
    centres: np.ndarray,
    half: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Start asleep every touching group (:func:`_touching_groups`, at the start pose) whose
    objects are all ``at_rest``. Returns which objects sleep, and each object's group label.
    A sleeping object keeps its pose until an awake body touches its group
    (:func:`_link_sleeping_groups`). A group that holds a moving object stays awake: MuJoCo
    would refuse to put it to sleep."""
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    groups = _touching_groups(model, data, bodies, centres, half, cfg)
    asleep = ~np.isin(groups, groups[~at_rest])  # no member of its group is moving
    model.tree_sleep_policy[model.body_treeid[bodies[asleep]]] = mujoco.mjtSleepPolicy.mjSLEEP_INIT
    return asleep, groups


def _link_sleeping_groups(
    data: mujoco.MjData, trees: np.ndarray, groups: np.ndarray, asleep: np.ndarray
) -> None:
    """Make each sleeping group one MuJoCo sleep cycle (``tree_asleep`` holds, per sleeping
    tree, the next tree of its cycle), so that a touch anywhere wakes the whole group, as it
    would wake a sleeping island. ``mj_resetData`` builds the cycles from contacts alone, and
    a box that starts a few cm above the box holding it is not in contact with it. Call after
    every ``mj_resetData``."""
    for label in np.unique(groups[asleep]):
        members = trees[asleep & (groups == label)]
        data.tree_asleep[members] = np.roll(members, -1)


def _ages(request: PredictionRequest, inventory: Sequence[ObjectKnowledge]) -> np.ndarray:
    """How much older than ``t_k`` each object's latest sample is (n,) s
    (:func:`~pss_drake.motion.sample_age`)."""
    return np.array([sample_age(request.tracks.get(o.object_id), request.t_k) for o in inventory])


def _lost(
    inventory: Sequence[ObjectKnowledge],
    ages: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """Which objects (n,) bool are boxes last seen (``ages``, :func:`_ages`) moving more
    than ``motion.carry_on`` s before ``t_k``: taken to have come to rest where the carry-on
    left them, dropped onto the support below and answered ``uncertain``. Their velocity was
    fitted mid-fall or mid-tumble, and boxes stop within a second of landing; restarted with
    it at every later ``t_k``, a fallen block would be answered moving while it lies still.
    A sphere keeps its velocity: it rolls on."""
    boxes = np.array([o.shape == "box" for o in inventory])
    stale = ages > cfg.motion.carry_on + SAME_TIME
    return stale & boxes & ~_at_rest(velocities, cfg)


def _landing(
    inventory: Sequence[ObjectKnowledge],
    latest: np.ndarray,
    velocities: np.ndarray,
    lost: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Which objects (n,) bool are boxes seen falling (tracked downward faster than
    ``motion.land_speed``, not ``lost``) that are taken to rest where they land, and where
    that is (n, 3): the latest sample carried on at its planar velocity until its centre
    would reach its lowest resting height under gravity
    (:func:`~pss_drake.motion.landing_time`); others: ``latest``. Such a box is dropped onto
    the support below there, lying on its largest face, and answered ``uncertain``: its
    velocity is that of a topple or a fall, which the landing ends, and restarted with it a
    toppling slab would slide on across the floor. A box without known extents has no
    landing height and is rolled out as it is."""
    where = np.array(latest, dtype=float)
    speed = cfg.motion.land_speed
    fall = np.array(
        [
            landing_time(float(c[2]), float(v[2]), o, cfg.motion) if o.shape == "box" else np.inf
            for o, c, v in zip(inventory, latest, velocities, strict=True)
        ]
    )
    falling = np.isfinite(fall) & (velocities[:, 2] < -speed) & ~np.asarray(lost, bool)
    where[falling, :2] += velocities[falling, :2] * fall[falling, None]
    return falling, where


def _grounded(
    inventory: Sequence[ObjectKnowledge], centres: np.ndarray, half: np.ndarray, cfg: RolloutConfig
) -> np.ndarray:
    """Which rebuilt objects (n,) bool rest on the floor within
    :attr:`RolloutConfig.grounded_height` of their lowest resting height
    (:func:`~pss_drake.motion.resting_height`)."""
    lowest = np.array([resting_height(o) for o in inventory], dtype=float)
    on_floor = centres[:, 2] - half[:, 2] <= cfg.snap_tolerance
    return on_floor & (centres[:, 2] - lowest <= cfg.grounded_height)


def _lagged_start(
    ages: np.ndarray,
    seen: np.ndarray,
    latest: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, float]:
    """Where the rollout starts each object (n, 3), and how long before ``t_k`` that is, s.

    ``seen`` is where the forecast takes each object to be at ``t_k``: its latest sample
    (``latest``, ``ages`` s before it, :func:`_ages`), carried on at its planar velocity
    for up to ``motion.carry_on`` s
    (:func:`~pss_drake.motion.reference_centre`). Carried on in a straight line, a ball last
    seen rolling into a domino may be put on the far side of it, and the domino it struck
    answered "still". So the rollout starts ``lag`` s before ``t_k`` (the
    longest carry of a moving object, at most ``carry_on``), with each moving object back
    along its velocity from its latest sample, so that it passes that sample when it was
    taken, and runs through the lag before the answer's times: the carry-on goes through the
    world's physics (also where the forecast's carry stops at a landing,
    :attr:`~pss_drake.motion.MotionConfig.land_speed`). Objects at rest start where they
    are."""
    moving = ~_at_rest(velocities, cfg)
    carried = np.minimum(ages, cfg.motion.carry_on)
    lag = float(np.max(carried[moving], initial=0.0))
    lag = round(lag / cfg.timestep) * cfg.timestep
    start = np.array(seen, dtype=float)
    back = (lag - carried[moving])[:, None]
    start[moving, :2] = latest[moving, :2] - velocities[moving, :2] * back
    return start, lag


def rollout_answers(request: PredictionRequest, cfg: RolloutConfig) -> list[dict]:
    """Every inventory object's answer, in inventory order: objects never seen by ``t_k``
    have no pose (:func:`~pss_drake.predictors.observed.unseen_answer`) and are not rebuilt;
    the others are rolled out together (:func:`_rolled_out`)."""
    unseen = set()
    for obj in request.inventory:
        try:
            track = request.tracks.get(obj.object_id)
        except KeyError:
            raise PredictionFailure(f"no track for {obj.object_id}") from None
        if samples(track, request.t_k)[0].size == 0:  # as observed() judges it
            unseen.add(obj.object_id)
    visible = tuple(o for o in request.inventory if o.object_id not in unseen)
    answers = {a["id"]: a for a in _rolled_out(request, visible, cfg)}
    return [
        unseen_answer(o.object_id) if o.object_id in unseen else answers[o.object_id]
        for o in request.inventory
    ]


def _rolled_out(
    request: PredictionRequest, inventory: Sequence[ObjectKnowledge], cfg: RolloutConfig
) -> list[dict]:
    """The answers of the seen objects ``inventory``, rolled out together."""
    if not inventory:
        return []
    tracked = [observed(request, obj.object_id) for obj in inventory]
    velocities = np.array([np.asarray(track.velocity, dtype=float) for track, _ in tracked])
    # Where the forecast will start each object (the tracked centre carried on to t_k).
    seen = np.array(
        [
            reference_centre(request.tracks.get(obj.object_id), request.t_k, obj, cfg.motion)
            for obj in inventory
        ]
    )
    ages = _ages(request, inventory)
    lost = _lost(inventory, ages, velocities, cfg)
    latest = np.array([centre for _, centre in tracked], dtype=float)
    landing, landed = _landing(inventory, latest, velocities, lost, cfg)
    # Come to rest where the carry-on left it, or where the fall ends.
    velocities[lost | landing] = 0.0
    start, lag = _lagged_start(ages, seen, latest, velocities, cfg)
    start[landing, :2] = landed[landing, :2]
    dropped = lost | landing
    centres, quats, half = _poses(inventory, start, velocities, cfg, dropped=dropped)
    # Answers are displacements from where the forecast starts each object (the tracked
    # centre carried on to t_k).
    origin = seen
    model = _build_model(inventory, centres, quats, cfg)
    data = mujoco.MjData(model)
    bodies = np.array([model.body(obj.object_id).id for obj in inventory])
    # Moving objects (carried on, started back along their velocities) give way to objects
    # at rest.
    rank = np.where(_at_rest(velocities, cfg), 1, 2)
    centres = _separate(model, data, bodies, rank, cfg)
    grounded = _grounded(inventory, centres, half, cfg)
    at_rest, groups = _sleep_at_rest(
        model, data, bodies, _at_rest(velocities, cfg), centres, half, cfg
    )
    mass0 = model.body_mass.copy()
    log_mass = np.log(np.array([mass_range(o, cfg) for o in inventory]))  # (n, 2)
    frictions = np.array([friction_range(o, cfg) for o in inventory])  # (n, 2)
    geoms = np.array([model.body_geomadr[b] for b in bodies])
    inertia0 = model.body_inertia.copy()
    n = len(inventory)
    t_seed = int(round(abs(request.t_k) * 1000.0))
    rng = np.random.default_rng([cfg.seed, t_seed, int(request.t_k < 0)])
    knots = np.round((lag + np.asarray(DISPLACEMENT_DT)) / cfg.timestep).astype(int)
    steps = np.diff(np.concatenate([[0], knots]))
    radius = np.array([o.size[0] if o.shape == "sphere" else 0.0 for o in inventory])
    on_floor = (radius > 0) & (np.abs(centres[:, 2] - radius) <= cfg.snap_tolerance)
    each = np.zeros((cfg.n_hypotheses, len(knots), n, 3))
    trees = model.body_treeid[bodies]
    woken = ~at_rest  # an object awake at some point of some rollout
    for h in range(cfg.n_hypotheses):
        mass = np.exp(rng.uniform(log_mass[:, 0], log_mass[:, 1]))
        friction = rng.uniform(frictions[:, 0], frictions[:, 1])
        speed = 1.0 + rng.normal(0.0, cfg.speed_sigma, size=n)
        heading = rng.normal(0.0, cfg.heading_sigma, size=n)
        if h == 0:  # unperturbed; drawn all the same, so the others' draws stay
            mass, friction = np.exp(log_mass.mean(axis=1)), frictions.mean(axis=1)
            speed, heading = np.ones(n), np.zeros(n)
        model.body_mass[:] = mass0
        model.body_inertia[:] = inertia0
        factor = mass / mass0[bodies]
        model.body_mass[bodies] = mass
        model.body_inertia[bodies] = inertia0[bodies] * factor[:, None]
        model.geom_friction[geoms, 0] = friction
        c, s = np.cos(heading), np.sin(heading)
        v = velocities.copy()
        v[:, 0] = c * velocities[:, 0] - s * velocities[:, 1]
        v[:, 1] = s * velocities[:, 0] + c * velocities[:, 1]
        v *= speed[:, None]
        v[at_rest] = 0.0
        mujoco.mj_resetData(model, data)  # every object at its start pose (the model's)
        _link_sleeping_groups(data, trees, groups, at_rest)
        qvel = data.qvel.reshape(n, 6)
        qvel[:, :3] = v
        qvel[on_floor, 3] = -v[on_floor, 1] / radius[on_floor]
        qvel[on_floor, 4] = v[on_floor, 0] / radius[on_floor]
        for k, nstep in enumerate(steps):
            # In chunks no longer than a woken tree must stay awake, so no wake is missed.
            for chunk in np.diff(np.append(np.arange(0, nstep, mujoco.mjMINAWAKE), nstep)):
                mujoco.mj_step(model, data, nstep=int(chunk))
                woken |= data.tree_awake[trees].astype(bool)
            each[h, k] = data.xpos[bodies] - origin
    # A group is disturbed as a whole (it also wakes as one: _link_sleeping_groups).
    woken = np.isin(groups, groups[woken])
    mean = each.mean(axis=0)
    if not np.all(np.isfinite(each)):
        raise PredictionFailure("the rollout diverged (non-finite positions)")
    dt = np.asarray(DISPLACEMENT_DT)
    states = np.where(woken | dropped, "uncertain", np.where(grounded, "grounded", "secure"))
    answers = []
    for i, obj in enumerate(inventory):
        answer = {
            "id": obj.object_id,
            # Secure (or grounded, debris on the floor): asleep through every rollout,
            # nothing reached it; uncertain: something did, or where it came to rest is
            # only assumed.
            "attachment_state": str(states[i]),
            "displacements": np.column_stack([dt, mean[:, i]]).round(4).tolist(),
            "motion": f"mean of {cfg.n_hypotheses} MuJoCo rollouts",
            "hypotheses": [
                np.column_stack([dt, each[h, :, i]]).round(4).tolist()
                for h in range(cfg.n_hypotheses)
            ],
        }
        answers.append(answer)
    return answers
