"""Where the robot faces: along the route, or, stopped inside the *lost* disk of an object out
of view, toward where the prediction takes that object to be."""

from __future__ import annotations

from collections.abc import Collection

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, EventStatus, LeafSystem, State

from pss_drake.events import Tracks
from pss_drake.looking import LookConfig, LookState, next_look
from pss_drake.occupancy import Occupancy, whole_plane


class LookAtLost(LeafSystem):
    """A heading reference for the PSS chain (:func:`pss_drake.looking.next_look`), opt-in:
    ``pss_perception(..., look_at_lost=True)``; the methods face along the route, as the
    shipped calibration was made.

    The robot walks facing along the route (its camera looks ahead). Once it has stood still
    inside a disk answered *lost* (``Occupancy.classes``) of an object the tracker has not seen
    for a while (such a disk keeps everything the object might have done since, and the robot
    waits it out to the horizon), it turns on the spot toward where the prediction takes that
    object to be, and holds that heading long enough for the next prediction to be made from
    the new view; then it faces along the route again. The filter acts on planar motion only,
    so turning changes none of its constraints, only what the camera sees.

    .. pydrake_system::

        name: LookAtLost
        input_ports:
        - planar_state
        - tracks
        - occupancy
        output_ports:
        - heading_reference

    - ``planar_state``: ``[x, y, vx, vy]`` (the filter's).
    - ``tracks``: the tracker's :class:`~pss_drake.events.Tracks` (live: whether an object
      has been seen again).
    - ``occupancy``: the :class:`~pss_drake.occupancy.Occupancy` the filter acts on.
    - ``heading_reference``: desired yaw, rad (the locomotion command's input).

    The choice is abstract state (:class:`~pss_drake.looking.LookState`), updated at
    ``config.period``. ``look_for``: the objects that may be looked for (None: any; the PSS
    chain's default passes the inventory's spheres, the objects that roll on once lost,
    :func:`~pss_drake.diagrams.pss.looked_for`).
    """

    def __init__(
        self,
        *,
        route_heading: float = 0.0,
        config: LookConfig | None = None,
        look_for: Collection[str] | None = None,
    ) -> None:
        super().__init__()
        self._config = config or LookConfig()
        self._look_for = None if look_for is None else frozenset(look_for)
        self._route_heading = float(route_heading)
        self._planar = self.DeclareVectorInputPort("planar_state", 4)
        self._tracks = self.DeclareAbstractInputPort("tracks", AbstractValue.Make(Tracks(0.0)))
        self._occupancy = self.DeclareAbstractInputPort(
            "occupancy", AbstractValue.Make(whole_plane(0.0))
        )
        self._state = self.DeclareAbstractState(
            AbstractValue.Make(LookState(heading=self._route_heading))
        )
        self.DeclareVectorOutputPort(
            "heading_reference",
            1,
            self._calc_heading,
            prerequisites_of_calc={self.abstract_state_ticket(self._state)},
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._config.period, 0.0, self._update)

    @property
    def config(self) -> LookConfig:
        return self._config

    @property
    def look_for(self) -> frozenset[str] | None:
        """The objects that may be looked for (None: any)."""
        return self._look_for

    def look(self, context: Context) -> LookState:
        """The current choice in ``context`` (this system's context)."""
        return context.get_abstract_state(self._state).get_value()

    def _calc_heading(self, context: Context, output: BasicVector) -> None:
        output.SetAtIndex(0, self.look(context).heading)

    def _update(self, context: Context, state: State) -> EventStatus:
        occupancy: Occupancy = self._occupancy.Eval(context)
        tracks: Tracks = self._tracks.Eval(context)
        look = next_look(
            self.look(context),
            t=context.get_time(),
            planar_state=self._planar.Eval(context),
            tracks=tracks,
            occupancy=occupancy,
            route_heading=self._route_heading,
            config=self._config,
            look_for=self._look_for,
        )
        state.get_mutable_abstract_state(self._state).set_value(look)
        return EventStatus.Succeeded()
