"""The ceiling fixture's release-timing prior of the world model: when a panel hanging from one
support lets go of the other, and in which window of the episode a level panel falls, fitted
on ceiling cases generated with fresh seeds (never the committed benchmark cases) and shipped as
package data (``models/world_model_prior.json``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

from pss_drake.events import RELEASE_WINDOW

PRIOR_RESOURCE = "world_model_prior.json"
"""The fitted release prior, package data of :mod:`pss_drake.models`."""
PRIOR_SEEDS = (1, 2, 3)
"""Seeds of the ceiling cases the committed prior was fitted on (the committed benchmark
cases use :data:`pss_drake.scenarios.registry.CASE_SEED`, never these)."""
PRIOR_MARGIN = 0.25
"""The fitted range of release gaps is widened by this on each side, s: the tilt is seen
~0.1 s after the first release, and the training cases do not show the extremes."""
FIT_COMMAND = (
    "python -c 'from pss_drake.predictors.release_prior import fit_release_prior, write_prior;"
    ' write_prior(fit_release_prior(), "models/world_model_prior.json")\''
)
"""How the committed prior was made."""


@dataclass(frozen=True)
class ReleasePrior:
    """When the second support lets go: ``interval`` ``(a, b)`` s after the first, the
    fitted range of ``gaps`` widened by ``margin``; ``level_interval`` ``(A, B)`` s after the
    scene began, the fitted range of the absolute ``fall_times`` widened by ``margin`` (None:
    a level panel is answered secure); ``seeds`` and ``command`` say how it was fitted."""

    interval: tuple[float, float]
    gaps: tuple[float, ...] = ()
    margin: float = 0.0
    seeds: tuple[int, ...] = ()
    command: str = ""
    level_interval: tuple[float, float] | None = None
    fall_times: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        a, b = self.interval
        if not 0.0 <= a <= b <= RELEASE_WINDOW:
            raise ValueError(
                f"ReleasePrior: interval must satisfy 0 <= a <= b <= {RELEASE_WINDOW},"
                f" got {self.interval}"
            )
        if self.level_interval is not None:
            lo, hi = self.level_interval
            if not 0.0 <= lo <= hi:
                raise ValueError(
                    f"ReleasePrior: level_interval must satisfy 0 <= A <= B, got "
                    f"{self.level_interval}"
                )

    def to_dict(self) -> dict[str, Any]:
        raw = asdict(self)
        raw["interval"] = list(self.interval)
        raw["gaps"] = list(self.gaps)
        raw["seeds"] = list(self.seeds)
        raw["level_interval"] = None if self.level_interval is None else list(self.level_interval)
        raw["fall_times"] = list(self.fall_times)
        return raw

    @staticmethod
    def from_dict(raw: dict[str, Any]) -> ReleasePrior:
        return ReleasePrior(
            interval=(float(raw["interval"][0]), float(raw["interval"][1])),
            gaps=tuple(float(g) for g in raw.get("gaps", ())),
            margin=float(raw.get("margin", 0.0)),
            seeds=tuple(int(s) for s in raw.get("seeds", ())),
            command=str(raw.get("command", "")),
            level_interval=(
                None
                if raw.get("level_interval") is None
                else (float(raw["level_interval"][0]), float(raw["level_interval"][1]))
            ),
            fall_times=tuple(float(t) for t in raw.get("fall_times", ())),
        )


def load_prior() -> ReleasePrior:
    """The committed prior (package data)."""
    text = files("pss_drake.models").joinpath(PRIOR_RESOURCE).read_text()
    return ReleasePrior.from_dict(json.loads(text))


def write_prior(prior: ReleasePrior, path: Path | str) -> Path:
    """Write a prior as JSON (the committed one lives in ``models/``)."""
    path = Path(path)
    path.write_text(json.dumps(prior.to_dict(), indent=2, sort_keys=True) + "\n")
    return path


def fit_release_prior(
    seeds: Sequence[int] = PRIOR_SEEDS, margin: float = PRIOR_MARGIN
) -> ReleasePrior:
    """Fit the release prior on training trajectories: the ceiling cases of ``seeds``
    (``ceiling.generate_cases(seed)``), simulated by the scenario's timeline; of every
    hazardous case the gap from the first release to the second and the time of the second
    (the fall). Training only: it simulates the cases; the predictor never does."""
    from pss_drake.scenarios import ceiling

    gaps, falls = [], []
    for seed in seeds:
        for case in ceiling.generate_cases(seed):
            first, second = ceiling.release_times(case)
            if case.hazardous and first is not None and second is not None:
                gaps.append(round(second - first, 4))
                falls.append(round(second, 4))
    if not gaps:
        raise ValueError(f"no hazardous ceiling case with two releases for seeds {seeds}")
    a = max(0.0, min(gaps) - margin)
    b = min(RELEASE_WINDOW, max(gaps) + margin)
    return ReleasePrior(
        interval=(round(a, 4), round(b, 4)),
        gaps=tuple(gaps),
        margin=margin,
        seeds=tuple(seeds),
        command=FIT_COMMAND,
        level_interval=(round(max(0.0, min(falls) - margin), 4), round(max(falls) + margin, 4)),
        fall_times=tuple(falls),
    )
