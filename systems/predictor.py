"""The event predictor as a Drake system: asks a backend at 1 Hz, keeps the accepted answer."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State

from pss_drake.calibration import Calibration, Region, predicted_occupancy
from pss_drake.camera import RgbdFrame
from pss_drake.cbf import FilterConfig, backup_margins, occupancy_grid
from pss_drake.dynamics import DoubleIntegratorBrakeFlow
from pss_drake.events import EventPrediction, Tracks
from pss_drake.knowledge import SceneKnowledge
from pss_drake.motion import MotionConfig
from pss_drake.prediction_updates import (
    RECOVERABLE_TOLERANCE,
    TIME_LIMIT,
    AcceptanceConfig,
    PredictorMemory,
    apply_answer,
    expire,
)
from pss_drake.predictors.base import PredictionRequest, Predictor
from pss_drake.scenarios.base import SceneObject

FRAME_PERIOD = 0.05
"""The system's tick: it collects camera frames at the camera's 20 Hz, s."""

TIME_TOLERANCE = 1e-6
"""Slack when matching tick times to request times, s."""


class EventPredictor(LeafSystem):
    """Requests a prediction every ``period`` seconds and holds the accepted one.

    Each 20 Hz tick (an unrestricted update) keeps the latest ``frames`` RGB images; at each
    request time it builds a :class:`~pss_drake.predictors.base.PredictionRequest` from them
    and the ``tracks`` and asks the backend. With ``latency`` > 0 the answer becomes active
    that much later, keeping its observation time ``t_k``; the backend works on one request at
    a time, so a request time that falls while an answer is still on its way is skipped
    (counted in ``busy``): a backend slower than ``period`` is asked about once per
    ``latency``, as a single GPU serving a VLM would be. Acceptance follows the paper
    (:mod:`pss_drake.prediction_updates`): a valid, fresh answer for every object under which
    the current state is recoverable; otherwise the previous one stays while it covers the
    present; with none, the output is an invalid prediction and the robot brakes. An answer
    that took the backend longer than ``time_limit`` (wall time) is invalid and counted
    (``overtime``): a backend must be fast enough to be used, and a slow answer is never
    mistaken for a good one. All of this is abstract state
    (:class:`~pss_drake.prediction_updates.PredictorMemory`).

    .. pydrake_system::

        name: EventPredictor
        input_ports:
        - tracks
        - rgbd
        - planar_state
        output_ports:
        - prediction
        - tracks

    - ``tracks``: :class:`~pss_drake.events.Tracks` from the tracker.
    - ``rgbd``: :class:`~pss_drake.camera.RgbdFrame` (optional: no frames if unconnected).
    - ``planar_state``: ``[x, y, vx, vy]`` of the filter (optional: without it the
      recoverability check is skipped).
    - ``prediction``: the :class:`~pss_drake.events.EventPrediction` in force.
    - ``tracks`` (output): the :class:`~pss_drake.events.Tracks` that prediction was made
      from (the input's at its request time); :class:`ConformalOccupancy` draws the
      occupancy from the two, as the calibration scored each answer with its own tracks.

    ``calibration`` and ``region`` are the occupancy's (:class:`ConformalOccupancy`), with
    which the recoverability check draws a candidate answer.
    """

    def __init__(
        self,
        *,
        predictor: Predictor,
        scenario: str,
        inventory: Sequence[SceneObject],
        period: float = 1.0,
        first_request: float = 1.0,
        latency: float = 0.0,
        frames: int = 16,
        calibration: Calibration | None = None,
        motion: MotionConfig | None = None,
        filter_config: FilterConfig | None = None,
        acceptance: AcceptanceConfig | None = None,
        region: Region | None = None,
        time_limit: float = TIME_LIMIT,
    ) -> None:
        super().__init__()
        for name, value in (("period", period), ("latency", latency)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"EventPredictor: {name} must be finite and >= 0, got {value}")
        if not (math.isfinite(time_limit) and time_limit > 0):
            raise ValueError(f"EventPredictor: time_limit must be finite and > 0, got {time_limit}")
        self._time_limit = float(time_limit)
        self._predictor = predictor
        self._inventory = tuple(inventory)
        # What the backend is told: the information contract, nothing of the simulator.
        self._knowledge = SceneKnowledge.of(scenario, self._inventory)
        self._ids = tuple(o.object_id for o in self._inventory)
        self._period = period
        self._first = first_request
        self._latency = latency
        self._n_frames = frames
        self._calibration = calibration
        self._region = None if region is None else tuple(float(v) for v in region)
        self._motion = motion or MotionConfig()
        self._filter_config = filter_config or FilterConfig()
        self._flow = DoubleIntegratorBrakeFlow(self._filter_config.backup)
        self._acceptance = acceptance or AcceptanceConfig()
        self._tracks = self.DeclareAbstractInputPort("tracks", AbstractValue.Make(Tracks(0.0)))
        self._rgbd = self.DeclareAbstractInputPort("rgbd", AbstractValue.Make(RgbdFrame.empty()))
        self._planar = self.DeclareVectorInputPort("planar_state", 4)
        self._memory = self.DeclareAbstractState(AbstractValue.Make(PredictorMemory.initial()))
        self.DeclareAbstractOutputPort(
            "prediction",
            lambda: AbstractValue.Make(PredictorMemory.initial().active),
            lambda c, o: o.set_value(c.get_abstract_state(self._memory).get_value().active),
            prerequisites_of_calc={self.abstract_state_ticket(self._memory)},
        )
        self.DeclareAbstractOutputPort(
            "tracks",
            lambda: AbstractValue.Make(PredictorMemory.initial().active_tracks),
            lambda c, o: o.set_value(c.get_abstract_state(self._memory).get_value().active_tracks),
            prerequisites_of_calc={self.abstract_state_ticket(self._memory)},
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(FRAME_PERIOD, 0.0, self._tick)

    @property
    def predictor(self) -> Predictor:
        return self._predictor

    @property
    def latency(self) -> float:
        """How long after its request an answer comes into force, s."""
        return self._latency

    def memory(self, context: Context) -> PredictorMemory:
        """The predictor's memory in ``context`` (this system's context)."""
        return context.get_abstract_state(self._memory).get_value()

    def _is_request_time(self, t: float) -> bool:
        if t < self._first - TIME_TOLERANCE:
            return False
        k = round((t - self._first) / self._period) if self._period > 0 else 0
        return abs(self._first + k * self._period - t) < TIME_TOLERANCE

    def _recoverable(self, context: Context, tracks: Tracks):
        if not self._planar.HasValue(context):
            return None
        x = np.asarray(self._planar.Eval(context), dtype=float)
        t = context.get_time()

        def check(candidate: EventPrediction) -> bool:
            occupancy = predicted_occupancy(
                candidate, tracks, self._inventory, self._calibration, self._motion, self._region
            )
            if occupancy.is_whole_plane:
                return False
            if occupancy.n_objects == 0:
                return True
            grid = occupancy_grid(occupancy, self._filter_config)
            margins = backup_margins(x, t, grid, self._flow, self._filter_config)
            return bool(np.all(margins >= -RECOVERABLE_TOLERANCE))

        return check

    def _tick(self, context: Context, state: State) -> EventStatus:
        t = context.get_time()
        memory = self.memory(context)
        frames = memory.frames
        if self._rgbd.HasValue(context):
            frame: RgbdFrame = self._rgbd.Eval(context)
            if math.isfinite(frame.time) and (not frames or frame.time > frames[-1][0]):
                frames = (*frames, (float(frame.time), frame.rgb))[-self._n_frames :]
        memory = replace(memory, frames=frames)
        tracks: Tracks = self._tracks.Eval(context)
        review = dict(t=t, inventory_ids=self._ids, config=self._acceptance)
        if memory.pending is not None and t >= memory.pending_at - TIME_TOLERANCE:
            made_from = memory.pending_tracks  # a delayed answer is judged with its own tracks
            memory = apply_answer(
                replace(memory, pending=None, pending_tracks=None),
                memory.pending,
                tracks=made_from,
                recoverable=self._recoverable(context, made_from),
                **review,
            )
        asking = self._is_request_time(t)
        if asking and memory.pending is not None:
            memory = replace(memory, busy=memory.busy + 1)  # still working on the last one
        elif asking:
            request = PredictionRequest.of(t, self._knowledge, frames, tracks)
            started = time.perf_counter()
            answer = self._predictor.predict(request)
            took = time.perf_counter() - started
            memory = replace(memory, requests=memory.requests + 1)
            if took > self._time_limit:
                answer = EventPrediction.invalid(
                    t,
                    f"the {self._predictor.name} backend took {took:.1f} s, over its"
                    f" {self._time_limit:g} s limit",
                    answer.source,
                )
                memory = replace(memory, overtime=memory.overtime + 1)
            if self._latency > 0:
                memory = replace(
                    memory, pending=answer, pending_tracks=tracks, pending_at=t + self._latency
                )
            else:
                memory = apply_answer(
                    memory,
                    answer,
                    tracks=tracks,
                    recoverable=self._recoverable(context, tracks),
                    **review,
                )
        memory = expire(memory, t)
        state.get_mutable_abstract_state(self._memory).set_value(memory)
        return EventStatus.Succeeded()
