"""The ``replay`` backend: recorded model responses fed back through the ``vlm`` parser.

A response log (JSON lines, one record per request, written by
:class:`~pss_drake.predictors.base.ResponseLog`) is replayed in order: the i-th request gets
the i-th record, whose final response goes through the same
:func:`~pss_drake.predictors.vlm.parse_answer` as a live model's. This runs the VLM path, and
reproduces a VLM episode, without a GPU.

A record is used only for the request it was made for: its scenario must match, its ``t_k``
must be within :data:`T_K_TOLERANCE` of the request's, and it must hold one response per
query step. Otherwise, or when the records run out, the prediction is invalid with the
reason. Replay is stateful (a cursor over the records); :meth:`ReplayPredictor.reset`
rewinds it.

A log of many episodes (what :class:`~pss_drake.diagrams.methods.Vlm` writes, e.g. in
``pss-drake benchmark --predictor vlm``) tags each record's ``extra`` with the episode and
method it was asked in; ``select`` replays only the records whose ``extra`` holds those items.
A log none of whose records carries the selected keys (one episode's log, written by a
:class:`~pss_drake.predictors.vlm.VlmPredictor` of one's own) is replayed whole. An episode
logged more than once (a resumed benchmark runs an interrupted episode again) is replayed from
its last run: the selected records after the last one whose ``t_k`` is not later than its
predecessor's.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pss_drake.events import EventPrediction
from pss_drake.predictors.base import PredictionRequest, ResponseRecord, read_responses
from pss_drake.predictors.prompts import query_steps
from pss_drake.predictors.vlm import parse_answer

SOURCE = "replay"
T_K_TOLERANCE = 1e-3
"""A record answers a request whose t_k is within this of its own, s (well below the 0.05 s
camera period, above float noise in a re-run episode's clock)."""


class ReplayPredictor:
    """Replays recorded responses in order (``records``: a log file or the records).

    ``t_k_tolerance``: how far a record's t_k may be from the request's, s; ``select``: items
    a record's ``extra`` must hold to be replayed (module docstring), e.g.
    ``{"episode": "ceiling_03_p0", "method": "pss"}``.
    """

    name = SOURCE

    def __init__(
        self,
        records: Path | str | Iterable[ResponseRecord],
        *,
        t_k_tolerance: float = T_K_TOLERANCE,
        select: Mapping[str, Any] | None = None,
    ) -> None:
        if isinstance(records, str | Path):
            self.origin = str(records)
            self.records = read_responses(records)
        else:
            self.origin = "the given records"
            self.records = tuple(records)
        select = dict(select or {})
        if select and any(key in r.extra for r in self.records for key in select):
            chosen = [
                r for r in self.records if all(r.extra.get(k) == v for k, v in select.items())
            ]
            starts = [i for i in range(1, len(chosen)) if chosen[i].t_k <= chosen[i - 1].t_k]
            self.records = tuple(chosen[starts[-1] if starts else 0 :])
            which = ", ".join(f"{k} {v}" for k, v in select.items())
            self.origin = f"{self.origin} ({which})"
        if not t_k_tolerance >= 0.0:
            raise ValueError(f"t_k_tolerance must be >= 0, got {t_k_tolerance}")
        self.t_k_tolerance = float(t_k_tolerance)
        self._cursor = 0

    @property
    def remaining(self) -> int:
        """Records not replayed yet."""
        return len(self.records) - self._cursor

    def reset(self) -> None:
        """Rewind to the first record."""
        self._cursor = 0

    def predict(self, request: PredictionRequest) -> EventPrediction:
        """The next record's answer to this request (one record per request, in order)."""
        index = self._cursor
        if index >= len(self.records):
            return EventPrediction.invalid(
                request.t_k,
                f"replay: no recorded response left ({len(self.records)} records in"
                f" {self.origin}, request {index + 1} at t_k = {request.t_k})",
                SOURCE,
            )
        self._cursor += 1
        record = self.records[index]
        what = f"replay record {index + 1} of {self.origin}"
        if record.scenario != request.scenario:
            reason = (
                f"{what} is for scenario {record.scenario!r}, the request for {request.scenario!r}"
            )
            return EventPrediction.invalid(request.t_k, reason, SOURCE)
        if not abs(record.t_k - request.t_k) <= self.t_k_tolerance:
            reason = (
                f"{what} was recorded at t_k = {record.t_k}, the request is at t_k ="
                f" {request.t_k} (tolerance {self.t_k_tolerance} s)"
            )
            return EventPrediction.invalid(request.t_k, reason, SOURCE)
        steps = query_steps(request.scenario)
        if len(record.responses) != steps:
            reason = (
                f"{what} holds {len(record.responses)} response(s); the {request.scenario}"
                f" query has {steps} step(s)"
                + (f" (recorded failure: {record.reason})" if record.reason else "")
            )
            return EventPrediction.invalid(request.t_k, reason, SOURCE)
        return parse_answer(request, record.responses[-1], source=SOURCE)
