"""The predicted (conformal) occupancy as a Drake system: a thin wrapper of
:func:`pss_drake.calibration.occupancy.predicted_occupancy`."""

from __future__ import annotations

from collections.abc import Sequence

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, LeafSystem

from pss_drake.calibration import Calibration, Region, predicted_occupancy
from pss_drake.events import EventPrediction, Tracks
from pss_drake.motion import MotionConfig
from pss_drake.occupancy import Occupancy, whole_plane
from pss_drake.scenarios.base import SceneObject


class ConformalOccupancy(LeafSystem):
    """Turns an event prediction into the predicted occupancy: per object, disks of radius
    ``r_j + d_j + ρ_j`` about the mean of the event-conditioned motion hypotheses.

    .. pydrake_system::

        name: ConformalOccupancy
        input_ports:
        - prediction
        - tracks
        output_ports:
        - occupancy

    - ``prediction`` (abstract :class:`~pss_drake.events.EventPrediction`): the latest
      prediction, made at its ``t_k``.
    - ``tracks`` (abstract :class:`~pss_drake.events.Tracks`): measured object motion, the
      tracks the prediction was made from (:class:`EventPredictor`'s ``tracks`` output): each
      object's centre is its latest sample at or before ``t_k``
      (:func:`~pss_drake.motion.centre_at`), the velocity its fit then. The calibration
      scores each answer with those; the tracker's live tracks differ from them in the
      velocity, and lose every sample by ``t_k`` of an object seen again after its history
      ran out (the whole plane).
    - ``occupancy`` (abstract :class:`~pss_drake.occupancy.Occupancy`): a direct function of
      the inputs (cached on them). The whole plane when an input is unconnected, the
      prediction is invalid, an object is missing or the calibration gives no radius.

    The occupancy is a pure function of the two inputs, both immutable, so the system keeps
    the last one it drew and hands it out again while the same prediction and tracks (the
    same objects) come in: Drake recomputes the port whenever the predictor's state changes,
    with every camera frame it keeps (20 Hz), while its prediction changes at most once per
    request (1 Hz).

    ``calibration`` None gives no conformal margin (the ``pss_no_conformal`` method).
    ``region`` is the workspace the calibration covers,
    :func:`~pss_drake.calibration.index_set.workspace` of the case (answers that keep an object
    out of it are of class ``away``); None files no answer away.
    """

    def __init__(
        self,
        *,
        inventory: Sequence[SceneObject],
        calibration: Calibration | None = None,
        config: MotionConfig | None = None,
        region: Region | None = None,
    ) -> None:
        super().__init__()
        self.set_name("ConformalOccupancy")
        self._inventory = tuple(inventory)
        self._calibration = calibration
        self._region = None if region is None else tuple(float(v) for v in region)
        self._config = config if config is not None else MotionConfig()
        self._last: tuple[EventPrediction, Tracks, Occupancy] | None = None
        """The last (prediction, tracks) drawn and their occupancy."""
        self._prediction = self.DeclareAbstractInputPort(
            "prediction",
            AbstractValue.Make(EventPrediction.invalid(0.0, "no prediction yet")),
        )
        self._tracks = self.DeclareAbstractInputPort("tracks", AbstractValue.Make(Tracks(0.0)))
        self.DeclareAbstractOutputPort(
            "occupancy",
            lambda: AbstractValue.Make(whole_plane(0.0)),
            self._calc_occupancy,
            prerequisites_of_calc={
                self.input_port_ticket(self._prediction.get_index()),
                self.input_port_ticket(self._tracks.get_index()),
            },
        )

    @property
    def inventory(self) -> tuple[SceneObject, ...]:
        return self._inventory

    @property
    def region(self) -> Region | None:
        """The workspace the calibration covers (None: no answer is away)."""
        return self._region

    @property
    def calibration(self) -> Calibration | None:
        return self._calibration

    def _calc_occupancy(self, context: Context, output: AbstractValue) -> None:
        ids = tuple(o.object_id for o in self._inventory)
        if not self._prediction.HasValue(context):
            output.set_value(whole_plane(context.get_time(), ids))
            return
        prediction = self._prediction.Eval(context)
        if not isinstance(prediction, EventPrediction):
            raise RuntimeError(
                f"{self.get_name()}: input 'prediction' must carry a pss_drake.events."
                f"EventPrediction, got {type(prediction).__name__}"
            )
        if not self._tracks.HasValue(context):
            output.set_value(whole_plane(prediction.t_k, ids))
            return
        tracks = self._tracks.Eval(context)
        if not isinstance(tracks, Tracks):
            raise RuntimeError(
                f"{self.get_name()}: input 'tracks' must carry a pss_drake.events.Tracks, "
                f"got {type(tracks).__name__}"
            )
        last = self._last
        if last is not None and last[0] is prediction and last[1] is tracks:
            output.set_value(last[2])
            return
        occupancy: Occupancy = predicted_occupancy(
            prediction, tracks, self._inventory, self._calibration, self._config, self._region
        )
        self._last = (prediction, tracks, occupancy)
        output.set_value(occupancy)
