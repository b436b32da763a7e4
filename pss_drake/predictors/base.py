"""The predictor protocol: what every backend is asked, what it answers, and its response log.

A predictor is asked at observation time ``t_k`` with a :class:`PredictionRequest` (recent
RGB frames, the measured tracks and the object inventory) and answers with an
:class:`~pss_drake.events.EventPrediction`. It never raises for a bad answer: an answer that
cannot be used is an invalid prediction with a reason (the occupancy then covers the whole
plane and the robot brakes). Backends: ``world_model``, ``vlm``, ``replay``, ``oracle``.

:class:`ResponseLog` appends every raw model response with a summary of its request to a
JSON-lines file; :func:`read_responses` reads it back, and the ``replay`` backend feeds it
through the same parser again.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pss_drake.events import EventPrediction, Tracks
from pss_drake.knowledge import ObjectKnowledge, SceneKnowledge

SCENARIOS = ("ceiling", "stack", "dominoes")
"""Scenarios a predictor is asked about (the paper's three benchmark scenes)."""


@dataclass(frozen=True, eq=False)
class PredictionRequest:
    """What a predictor is asked at observation time ``t_k`` (s).

    ``scenario``: one of :data:`SCENARIOS` (it selects the query);
    ``frames``: recent RGB frames, oldest first, each ``(time s, rgb (h, w, 3) uint8)``;
    ``tracks``: the measured object motion; ``inventory``: the objects of the scene as the
    information contract gives them (:class:`~pss_drake.knowledge.ObjectKnowledge`: id,
    shape, size, radius ``r_j``, material class). Scene objects given here are reduced to
    that, so nothing else about them (the simulator's body, a mass, a pose) reaches a
    predictor; :attr:`knowledge` is the whole contract.
    """

    t_k: float
    scenario: str
    frames: tuple[tuple[float, np.ndarray], ...]
    tracks: Tracks
    inventory: tuple[ObjectKnowledge, ...]

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {list(SCENARIOS)}, got {self.scenario!r}")
        if not math.isfinite(self.t_k):
            raise ValueError(f"t_k must be finite, got {self.t_k!r}")
        for k, frame in enumerate(self.frames):
            if len(frame) != 2:
                raise ValueError(f"frame {k} must be (time, rgb), got {len(frame)} items")
            time, rgb = frame
            if not math.isfinite(time):
                raise ValueError(f"frame {k}: time must be finite, got {time!r}")
            if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3:
                raise ValueError(f"frame {k}: rgb must be a (h, w, 3) uint8 array")
            if rgb.shape[2] != 3:
                raise ValueError(f"frame {k}: rgb must be (h, w, 3), got shape {rgb.shape}")
        times = [time for time, _ in self.frames]
        if any(b < a for a, b in zip(times, times[1:], strict=False)):
            raise ValueError(f"frames must be oldest first, got times {times}")
        knowledge = SceneKnowledge.of(self.scenario, self.inventory)  # checks the ids
        object.__setattr__(self, "inventory", knowledge.objects)
        object.__setattr__(self, "frames", tuple(self.frames))

    @staticmethod
    def of(
        t_k: float,
        knowledge: SceneKnowledge,
        frames: Sequence[tuple[float, np.ndarray]],
        tracks: Tracks,
    ) -> PredictionRequest:
        """The request at ``t_k`` from the contract, the recent frames and the tracks."""
        return PredictionRequest(t_k, knowledge.scenario, tuple(frames), tracks, knowledge.objects)

    @property
    def knowledge(self) -> SceneKnowledge:
        """Everything the predictor is told about the scene (the information contract)."""
        return SceneKnowledge(self.scenario, self.inventory)

    @property
    def object_ids(self) -> tuple[str, ...]:
        return tuple(obj.object_id for obj in self.inventory)


@runtime_checkable
class Predictor(Protocol):
    """A predictor backend: ``name`` (its source label) and :meth:`predict`.

    ``predict`` returns an :class:`EventPrediction` for the request's ``t_k``; a failure of any
    kind is an invalid prediction with a reason, never an exception.
    """

    name: str

    def predict(self, request: PredictionRequest) -> EventPrediction: ...


def _json_number(x: float) -> float | None:
    """A float for a strict JSON document: NaN and infinities become null."""
    x = float(x)
    return x if math.isfinite(x) else None


def _json_vector(values: np.ndarray) -> list[float | None]:
    return [_json_number(x) for x in np.asarray(values, dtype=float).ravel()]


def request_summary(request: PredictionRequest) -> dict[str, Any]:
    """A JSON-safe summary of a request (no pixels): frame times and shape, inventory ids,
    each track's latest centroid, velocity and whether it was seen."""
    shape = list(request.frames[-1][1].shape) if request.frames else None
    return {
        "t_k": request.t_k,
        "scenario": request.scenario,
        "frame_times": [float(t) for t, _ in request.frames],
        "frame_shape": shape,
        "inventory": list(request.object_ids),
        "tracks": {
            track.object_id: {
                "centroid": _json_vector(track.centroid),
                "velocity": _json_vector(track.velocity),
                "seen": bool(track.seen),
                "n_samples": int(track.times.shape[0]),
            }
            for track in request.tracks.tracks
        },
    }


@dataclass(frozen=True)
class ResponseRecord:
    """One logged request: its ``t_k`` (s) and scenario, the raw model responses in the
    order they were produced (one per query step), the logging backend, the validity its
    answer had then, and the request summary and extras."""

    t_k: float
    scenario: str
    responses: tuple[str, ...]
    source: str = ""
    valid: bool | None = None
    reason: str = ""
    request: Mapping[str, Any] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(
            {
                "t_k": self.t_k,
                "scenario": self.scenario,
                "responses": list(self.responses),
                "source": self.source,
                "valid": self.valid,
                "reason": self.reason,
                "request": dict(self.request),
                "extra": dict(self.extra),
            },
            allow_nan=False,
            sort_keys=True,
        )

    @staticmethod
    def from_dict(raw: Any, what: str = "record") -> ResponseRecord:
        """Validate a decoded JSON record; a ValueError says which field was wrong."""
        if not isinstance(raw, Mapping):
            raise ValueError(f"{what}: expected a JSON object, got {type(raw).__name__}")
        t_k = raw.get("t_k")
        if isinstance(t_k, bool) or not isinstance(t_k, int | float) or not math.isfinite(t_k):
            raise ValueError(f"{what}: t_k must be a finite number, got {t_k!r}")
        scenario = raw.get("scenario")
        if scenario not in SCENARIOS:
            raise ValueError(f"{what}: scenario must be one of {list(SCENARIOS)}, got {scenario!r}")
        responses = raw.get("responses")
        if not isinstance(responses, list) or not all(isinstance(r, str) for r in responses):
            raise ValueError(f"{what}: responses must be a list of strings")
        valid = raw.get("valid")
        if valid is not None and not isinstance(valid, bool):
            raise ValueError(f"{what}: valid must be true, false or null, got {valid!r}")
        request = raw.get("request", {})
        extra = raw.get("extra", {})
        if not isinstance(request, Mapping) or not isinstance(extra, Mapping):
            raise ValueError(f"{what}: request and extra must be JSON objects")
        return ResponseRecord(
            t_k=float(t_k),
            scenario=scenario,
            responses=tuple(responses),
            source=str(raw.get("source", "")),
            valid=valid,
            reason=str(raw.get("reason", "")),
            request=dict(request),
            extra=dict(extra),
        )


class ResponseLog:
    """Appends every raw model response, with its request summary, to a JSON-lines file.

    One line per request (see :class:`ResponseRecord`); the file is created with its folder
    and only ever appended to, so several runs can share it. :class:`ReplayPredictor` reads
    it back.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)

    def append(
        self,
        request: PredictionRequest,
        responses: Sequence[str],
        *,
        source: str,
        prediction: EventPrediction | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> ResponseRecord:
        """Write one record (responses in the order produced) and return it."""
        record = ResponseRecord(
            t_k=float(request.t_k),
            scenario=request.scenario,
            responses=tuple(str(r) for r in responses),
            source=source,
            valid=None if prediction is None else bool(prediction.valid),
            reason="" if prediction is None else prediction.reason,
            request=request_summary(request),
            extra=dict(extra or {}),
        )
        line = record.to_json() + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as stream:
            stream.write(line)
        return record

    def read(self) -> tuple[ResponseRecord, ...]:
        return read_responses(self.path)


def read_responses(path: Path | str) -> tuple[ResponseRecord, ...]:
    """All records of a JSON-lines response log, in file order (blank lines skipped).

    Raises FileNotFoundError for a missing file and ValueError naming the line of a
    malformed record.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"response log {path} does not exist; record one with a ResponseLog"
            " (e.g. VlmPredictor(..., log=ResponseLog(path)))"
        )
    records = []
    with path.open(encoding="utf-8") as stream:
        for number, line in enumerate(stream, start=1):
            if not line.strip():
                continue
            what = f"{path} line {number}"
            try:
                raw = json.loads(line)
            except json.JSONDecodeError as error:
                raise ValueError(f"{what}: not JSON ({error})") from error
            records.append(ResponseRecord.from_dict(raw, what))
    return tuple(records)
