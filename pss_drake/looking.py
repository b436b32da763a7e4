"""Looking for an object lost from view: the heading rule of :class:`~pss_drake.systems.
heading.LookAtLost`.

An object the tracker has not seen for a while is answered *lost*
(:func:`~pss_drake.conformal.answer_class`): where it went since is only assumed, so its disk
is wide (the stack's target knocked off and rolled out of view: 5.5 m) and it moves on with
the assumed roll, so a robot inside it brakes and, facing along the route, never sees the
object again. In the 40 hazardous stack configurations the robot stood 116 s inside such
disks of the target (and 123 s inside its moving disk), most of it from 5-8 s to the horizon.

The rule: while the robot stands still (planar speed below :attr:`LookConfig.still_speed`)
inside a *lost* disk (``Occupancy.classes``) of an object that is not in view and was last
seen more than :attr:`LookConfig.stale_age` ago, turn toward the centre of its disk now (where
the prediction in force takes it to be: a lost ball rolled on at its last measured velocity),
and hold that heading for :attr:`LookConfig.dwell` (more than the predictor's 1 s period,
so an answer is made from what the turn shows); otherwise face along the route. Of several
such objects it looks for the one whose disk reaches deepest into the robot. The planar
state's velocity is the commanded one (the filter's state), zero once the filter has braked
the robot.

Only lost disks, and only of objects that roll (``look_for``: the inventory's spheres). An
object answered at rest out of view (the ceiling's panel lying where it fell, a block passed
close by) is where the answer says, give or take its tracking error; a lost box or slab is
taken to lie where it landed. A lost ball is taken to roll on, and its disk, as wide as the
balls that stopped among the debris or bounced back, moves on with it: the robot can wait
for it to the horizon. In a pilot that looked into every stale object's disk, the turns
toward the fallen panel and the toppled slabs changed their views and so their errors (the
panel's still row 0.05 -> 0.21 m, a slab's 9 m away error), which the recalibrated disks
then carried into every episode.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from pss_drake.events import Tracks
from pss_drake.occupancy import Occupancy, disks_now

LOST = "lost"
"""The event class (:data:`~pss_drake.conformal.EVENT_CLASSES`) of the disks looked into."""


@dataclass(frozen=True)
class LookConfig:
    """Settings of the heading rule (this implementation's choices)."""

    period: float = 0.05
    """How often the rule is applied, s (the camera's 20 Hz)."""
    still_speed: float = 0.1
    """The robot stands still below this planar speed, m/s."""
    inside: float = 0.4
    """The robot is in an object's disk when its centre is less than this outside it, m (the
    robot's radius, 0.3 m in the filter, plus a margin)."""
    stale_age: float = 0.5
    """An object not in view, last seen more than this ago, is looked for, s (the lost class's
    age, :data:`~pss_drake.conformal.LOST_AGE`)."""
    dwell: float = 1.5
    """A chosen heading is held this long, s."""

    def __post_init__(self) -> None:
        for name in ("period", "still_speed", "stale_age", "dwell"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"LookConfig.{name} must be positive and finite, got {value}")
        if not math.isfinite(self.inside):
            raise ValueError(f"LookConfig.inside must be finite, got {self.inside}")


@dataclass(frozen=True)
class LookState:
    """The heading in force, rad, until ``until`` s, and the object looked for ("" along the
    route)."""

    heading: float
    until: float = -math.inf
    looking_for: str = ""


def lost_objects_holding(
    t: float,
    position: np.ndarray,
    tracks: Tracks,
    occupancy: Occupancy,
    config: LookConfig,
    look_for: Collection[str] | None = None,
) -> list[tuple[float, str, np.ndarray]]:
    """``(clearance, object id, disk centre (2,))`` of every object of ``look_for`` (None:
    any) whose disk holds the robot at ``position`` at time ``t``, is of class ``lost``
    (``occupancy.classes``) and whose object is not in view and stale, least clearance
    first."""
    if occupancy.is_whole_plane or occupancy.n_objects == 0:
        return []
    centres, _, clearance = disks_now(occupancy, t, position)
    found = []
    for j, object_id in enumerate(occupancy.object_ids):
        if look_for is not None and object_id not in look_for:
            continue
        if clearance[j] >= config.inside:
            continue
        if j >= len(occupancy.classes) or occupancy.classes[j] != LOST:
            continue
        try:
            track = tracks.get(object_id)
        except KeyError:
            continue
        if track.seen or track.times.size == 0:
            continue
        if not t - float(track.last_seen) > config.stale_age:
            continue
        found.append((float(clearance[j]), object_id, centres[j].copy()))
    return sorted(found, key=lambda item: item[0])


def next_look(
    look: LookState,
    *,
    t: float,
    planar_state: np.ndarray,
    tracks: Tracks,
    occupancy: Occupancy,
    route_heading: float,
    config: LookConfig,
    look_for: Collection[str] | None = None,
) -> LookState:
    """The heading choice at ``t`` (see the module docstring); ``look_for``: the objects
    that may be looked for (None: any)."""
    if t < look.until:
        return look
    x = np.asarray(planar_state, dtype=float)
    if float(np.hypot(x[2], x[3])) >= config.still_speed:
        return LookState(route_heading)
    holding = lost_objects_holding(t, x[:2], tracks, occupancy, config, look_for)
    if not holding:
        return LookState(route_heading)
    _, object_id, centre = holding[0]
    offset = centre - x[:2]
    if not np.all(np.isfinite(offset)) or float(np.hypot(*offset)) < 1e-6:
        return LookState(route_heading)
    heading = float(np.arctan2(offset[1], offset[0]))
    return LookState(heading, until=t + config.dwell, looking_for=object_id)
