"""Calibrations as values and files: sigma per scenario, the scores and q_hat.

A :class:`CalibrationSet` calibrates several index sets (one per scenario, its *parts*): each
calibration trajectory belongs to one part and scores on its part's index set. With the
``per_scenario`` quantile (the default of ``pss-drake calibrate``) each part's q_hat is the
quantile of its own scores, so the guarantee holds within each scenario (group-conditional,
"Mondrian" split conformal: the scenario is part of what the predictor is told); with
``joint`` one q_hat of all the parts' scores holds over the mixture of scenarios the
trajectories were drawn from, and a scenario whose scores run high is covered less than the
others. :meth:`CalibrationSet.part` is one scenario's :class:`Calibration`. A set is saved
as a versioned JSON file (:func:`save_calibration`, :func:`load_calibration`); the package
ships one (:func:`shipped_calibration`).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from pss_drake import __version__
from pss_drake.calibration.conformal import (
    DELTA,
    SIGMA_FLOOR,
    _as_index_array,
    q_hat,
    scores,
    sigma_table,
)
from pss_drake.calibration.index_set import (
    CLASS_SEPARATOR,
    EVENT_CLASSES,
    CalibrationError,
    IndexSet,
    class_key,
    row_classes,
    sigma_lookup,
)

CALIBRATION_SCHEMA = "pss-drake-calibration"
"""The ``schema`` field of a calibration file."""
CALIBRATION_VERSION = 8
"""The version of the calibration file layout this code reads and writes. Files of other
versions are refused with a message (``docs/experiments.md`` lists what each changed)."""
JOINT = "joint"
"""The ``quantile`` field of a calibration file: one q_hat of all the parts' scores."""
PER_SCENARIO = "per_scenario"
"""The ``quantile`` field of a calibration file: each part's q_hat of its own scores."""
QUANTILES = (PER_SCENARIO, JOINT)
_INF = "inf"
"""+∞ in a calibration file (JSON has no infinity)."""
SHIPPED_CALIBRATION = "calibration.json"
"""The calibration the ``pss`` method uses, package data of :mod:`pss_drake.models`, made by
``make calibrate``."""
SHIPPED = "shipped"
"""The name :func:`calibration_label` gives the shipped calibration."""


def _creation_info() -> dict[str, str]:
    return {
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "pss_drake": __version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def _check_q_hat(value: float, r: np.ndarray, delta: float) -> None:
    """Raise :class:`CalibrationError` unless ``value`` is the conformal quantile of ``r``."""
    expected = q_hat(r, delta)
    if float(value) != expected:
        raise CalibrationError(
            f"q_hat {value} does not match the scores and delta={delta} "
            f"(the order statistic is {expected})"
        )


@dataclass(frozen=True, eq=False)
class Calibration:
    """One scenario's conformal calibration: sigma per index, the scores and q_hat.

    - ``index_set``: the :class:`~pss_drake.calibration.index_set.IndexSet`.
    - ``sigma``: (n_rows, n_obs, n_fut) normalisers [m], finite and ≥ ``SIGMA_FLOOR``.
    - ``scores``: (N_cal,) the calibration scores ``R_c`` its q_hat is the quantile of (+∞
      allowed; for a part of a set, the scores of all its parts).
    - ``q_hat``: the conformal quantile (must match ``scores`` and ``delta``).
    - ``settings``: what produced it (scenario, predictor, seeds, …), JSON-serialisable.
    - ``created``: when and with which versions.
    """

    index_set: IndexSet
    sigma: np.ndarray
    scores: np.ndarray
    q_hat: float
    delta: float
    n_train: int
    settings: Mapping[str, Any] = field(default_factory=dict)
    created: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sigma = np.asarray(self.sigma, dtype=float)
        if sigma.shape != self.index_set.shape:
            raise CalibrationError(
                f"sigma has shape {sigma.shape}, the index set {self.index_set.shape} "
                "(rows, observation times, future times)"
            )
        if not np.all(np.isfinite(sigma)) or np.any(sigma < SIGMA_FLOOR):
            raise CalibrationError(f"sigma must be finite and >= {SIGMA_FLOOR} m everywhere")
        r = np.asarray(self.scores, dtype=float)
        if r.ndim != 1 or np.any(np.isnan(r)) or np.any(r < 0.0):
            raise CalibrationError("scores must be a 1-D list of non-negative numbers or +inf")
        if self.n_train < 1:
            raise CalibrationError(f"n_train must be >= 1, got {self.n_train}")
        _check_q_hat(self.q_hat, r, self.delta)
        for a in (sigma, r):
            a.setflags(write=False)
        object.__setattr__(self, "sigma", sigma)
        object.__setattr__(self, "scores", r)
        object.__setattr__(self, "q_hat", float(self.q_hat))
        object.__setattr__(self, "n_train", int(self.n_train))
        object.__setattr__(self, "settings", dict(self.settings))
        object.__setattr__(self, "created", dict(self.created))

    @property
    def n_cal(self) -> int:
        return self.scores.size

    def rho(
        self, object_id: str, t_k: float, s: np.ndarray, event_class: str | None = None
    ) -> np.ndarray:
        """Conformal radius ``ρ = q_hat·sigma`` (n_t,) [m] at future times ``s`` after ``t_k``
        (looked up as :func:`~pss_drake.calibration.index_set.sigma_lookup`; raises
        :class:`CalibrationError` where none exists). A class-split calibration needs the
        answer's ``event_class``; one whose rows are objects ignores it."""
        if not math.isfinite(self.q_hat):
            raise CalibrationError("q_hat is +inf: no finite radius is calibrated")
        key = object_id
        if self.index_set.class_split:
            if event_class is None:
                raise CalibrationError(
                    "this calibration's sigma depends on the answer's event class; pass it"
                )
            key = class_key(object_id, event_class)
        return self.q_hat * sigma_lookup(self.index_set, self.sigma, key, t_k, s)


@dataclass(frozen=True, eq=False)
class CalibrationSet:
    """Several index sets (``parts``, one per scenario) and their q_hat (module docstring).

    - ``index_sets`` / ``sigma``: per part its index set and sigma table [m].
    - ``scores``: per part the scores of its calibration trajectories (each trajectory
      belongs to one part).
    - ``q_hat``: the joint quantile of all the scores (reported either way; with
      ``quantile`` :data:`PER_SCENARIO` each part uses its own, :meth:`part_q_hat`).
    - ``n_train``: per part the training trajectories its sigma came from.
    - ``quantile``: :data:`PER_SCENARIO` or :data:`JOINT`.
    """

    index_sets: Mapping[str, IndexSet]
    sigma: Mapping[str, np.ndarray]
    scores: Mapping[str, np.ndarray]
    q_hat: float
    delta: float
    n_train: Mapping[str, int]
    settings: Mapping[str, Any] = field(default_factory=dict)
    created: Mapping[str, Any] = field(default_factory=dict)
    quantile: str = JOINT

    def __post_init__(self) -> None:
        if self.quantile not in QUANTILES:
            raise CalibrationError(f"quantile must be one of {QUANTILES}, got {self.quantile!r}")
        names = tuple(self.index_sets)
        if not names:
            raise CalibrationError("a calibration set needs at least one part")
        for what, table in (("sigma", self.sigma), ("scores", self.scores)):
            if tuple(table) != names:
                raise CalibrationError(f"{what} has parts {tuple(table)}, the index sets {names}")
        if set(self.n_train) != set(names):
            raise CalibrationError(f"n_train has parts {tuple(self.n_train)}, expected {names}")
        everything = self.all_scores()
        _check_q_hat(self.q_hat, everything, self.delta)
        joint = self.quantile == JOINT
        parts = {
            # Validates each part's sigma, and its q_hat against the scores it is of.
            name: Calibration(
                index_set=self.index_sets[name],
                sigma=self.sigma[name],
                scores=everything if joint else self.scores[name],
                q_hat=self.q_hat if joint else q_hat(self.scores[name], self.delta),
                delta=self.delta,
                n_train=int(self.n_train[name]),
                settings={**self.settings, "part": name},
                created=self.created,
            )
            for name in names
        }
        object.__setattr__(self, "_parts", parts)
        object.__setattr__(self, "q_hat", float(self.q_hat))

    def all_scores(self) -> np.ndarray:
        """Every calibration score, part after part (N_cal,)."""
        return np.concatenate([np.asarray(self.scores[k], dtype=float) for k in self.index_sets])

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.index_sets)

    @property
    def n_cal(self) -> int:
        return self.all_scores().size

    def part_q_hat(self, name: str) -> float:
        """The q_hat part ``name``'s radii are drawn with."""
        return self.part(name).q_hat

    def part(self, name: str) -> Calibration:
        """One part's :class:`Calibration`: its sigma with its q_hat and the scores that q_hat
        is the quantile of (its own, or with a joint quantile all of them)."""
        if name not in self._parts:
            raise CalibrationError(f"no calibrated part {name!r}; the set has {self.parts}")
        return self._parts[name]


def part_for_scene(
    calibration: CalibrationSet, scenario: str, object_ids: Sequence[str], source: str = ""
) -> Calibration:
    """The part of ``calibration`` for an episode of ``scenario`` with objects ``object_ids``,
    after checking that it can give every one of them a radius: the scenario has a part, its
    rows are object-and-class rows of the event classes this code files answers by, and every
    object has a row in every class. :class:`CalibrationError` saying what does not match
    (without the check an uncalibrated object is the whole plane at every step, and the robot
    stands still for the whole episode)."""
    where = f"calibration {source}: " if source else "calibration: "
    if scenario not in calibration.parts:
        calibrated = ", ".join(calibration.parts)
        raise CalibrationError(
            f"{where}no part for scenario {scenario!r} (it calibrates {calibrated})"
        )
    part = calibration.part(scenario)
    keys = part.index_set.object_ids
    if not part.index_set.class_split:
        raise CalibrationError(f"{where}part {scenario!r} has no event-class rows")
    classes = {key.split(CLASS_SEPARATOR, 1)[1] for key in keys}
    unknown = sorted(classes - set(EVENT_CLASSES))
    if unknown:
        raise CalibrationError(
            f"{where}part {scenario!r} has rows of event classes {unknown} this code does not"
            f" file answers by ({', '.join(EVENT_CLASSES)}); recalibrate with this version"
        )
    have = set(keys)
    missing = [o for o in object_ids if any(class_key(o, c) not in have for c in EVENT_CLASSES)]
    if missing:
        calibrated = sorted({key.split(CLASS_SEPARATOR, 1)[0] for key in keys})
        raise CalibrationError(
            f"{where}part {scenario!r} has no sigma rows for objects {missing} of this scene"
            f" (it calibrates {calibrated}); calibrate for this scene's objects"
        )
    return part


def calibrate_set(
    train_errors: Mapping[str, np.ndarray],
    cal_errors: Mapping[str, np.ndarray],
    index_sets: Mapping[str, IndexSet],
    *,
    delta: float = DELTA,
    settings: Mapping[str, Any] | None = None,
    quantile: str = JOINT,
) -> CalibrationSet:
    """sigma per part from its training errors
    (:func:`~pss_drake.calibration.conformal.sigma_table`, empty rows filled within their event
    class), the scores of each part's calibration trajectories on its own index set, and q_hat
    as ``quantile`` says (module docstring).

    ``train_errors[name]`` (N_train_k, *index_sets[name].shape), ``cal_errors[name]``
    (N_cal_k, …) [m]; a part may have no calibration trajectories (an empty array). The index
    sets must be class-split (:func:`~pss_drake.calibration.index_set.scenario_index_set`)."""
    sigma, r, n_train = {}, {}, {}
    for name, index_set in index_sets.items():
        if name not in train_errors or name not in cal_errors:
            raise CalibrationError(f"part {name!r} has no training or calibration errors")
        train = _as_index_array(train_errors[name], index_set.shape, f"train_errors[{name!r}]")
        sigma[name] = sigma_table(train, index_set.mask, row_classes(index_set))
        cal = np.asarray(cal_errors[name], dtype=float)
        if cal.size == 0:  # a part without calibration trajectories
            cal = cal.reshape(0, *index_set.shape)
        cal = _as_index_array(cal, index_set.shape, f"cal_errors[{name!r}]")
        r[name] = scores(cal, sigma[name], index_set.mask)
        n_train[name] = train.shape[0]
    return CalibrationSet(
        index_sets=dict(index_sets),
        sigma=sigma,
        scores=r,
        q_hat=q_hat(np.concatenate(list(r.values())), delta),
        delta=delta,
        n_train=n_train,
        settings=dict(settings or {}),
        created=_creation_info(),
        quantile=quantile,
    )


def _encode(value: float) -> float | str:
    return _INF if value == np.inf else float(value)


def _decode(value: Any, what: str) -> float:
    if value == _INF:
        return math.inf
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CalibrationError(f"{what}: expected a finite number or {_INF!r}, got {value!r}")
    return float(value)


def calibration_to_dict(cal: CalibrationSet) -> dict[str, Any]:
    """The JSON document of a calibration set (see :func:`save_calibration`)."""
    return {
        "schema": CALIBRATION_SCHEMA,
        "version": CALIBRATION_VERSION,
        "created": dict(cal.created),
        "settings": dict(cal.settings),
        "delta": cal.delta,
        "n_cal": cal.n_cal,
        "quantile": cal.quantile,
        "q_hat": _encode(cal.q_hat),
        "parts": {
            name: {
                "q_hat": _encode(cal.part_q_hat(name)),
                "n_train": int(cal.n_train[name]),
                "index_set": cal.index_sets[name].to_dict(),
                "sigma": np.asarray(cal.sigma[name]).tolist(),
                "scores": [_encode(r) for r in cal.scores[name]],
            }
            for name in cal.parts
        },
    }


def _read_part(name: str, raw: Any, source: str, redo: str) -> tuple[IndexSet, np.ndarray, Any]:
    where = f"{source}: part {name!r}"
    if not isinstance(raw, Mapping):
        raise CalibrationError(f"{where}: expected an object")
    missing = [k for k in ("n_train", "index_set", "sigma", "scores") if k not in raw]
    if missing:
        raise CalibrationError(f"{where}: missing fields {missing}; {redo}")
    try:
        index = raw["index_set"]
        index_set = IndexSet(
            tuple(index["object_ids"]),
            index["observation_times"],
            index["future_times"],
            index.get("horizon"),
        )
        sigma = np.asarray(raw["sigma"], dtype=float)
    except (KeyError, TypeError, ValueError) as error:
        raise CalibrationError(f"{where}: malformed index set or sigma ({error}); {redo}") from None
    if sigma.shape != index_set.shape:
        raise CalibrationError(
            f"{where}: sigma has shape {sigma.shape} but the index set is {index_set.shape}; {redo}"
        )
    if not np.all(np.isfinite(sigma)):
        raise CalibrationError(f"{where}: sigma contains non-finite values; {redo}")
    if not isinstance(raw["scores"], list):
        raise CalibrationError(f"{where}: scores must be a list")
    r = np.array([_decode(v, f"{where}: scores[{i}]") for i, v in enumerate(raw["scores"])])
    n_train = raw["n_train"]
    if isinstance(n_train, bool) or not isinstance(n_train, int):
        raise CalibrationError(f"{where}: n_train must be an integer, got {n_train!r}")
    return index_set, sigma, (r, n_train)


def calibration_from_dict(raw: Any, source: str = "calibration") -> CalibrationSet:
    """Validate a calibration document; raises :class:`CalibrationError` saying what is wrong."""
    redo = "recalibrate with `pss-drake calibrate`"
    if not isinstance(raw, Mapping):
        raise CalibrationError(f"{source}: expected a JSON object")
    if raw.get("schema") != CALIBRATION_SCHEMA:
        raise CalibrationError(
            f"{source}: not a calibration file (schema {raw.get('schema')!r}, "
            f"expected {CALIBRATION_SCHEMA!r})"
        )
    if raw.get("version") != CALIBRATION_VERSION:
        raise CalibrationError(
            f"{source}: calibration file version {raw.get('version')!r}, this code reads "
            f"version {CALIBRATION_VERSION}; {redo}"
        )
    required = ("created", "settings", "delta", "n_cal", "quantile", "q_hat", "parts")
    missing = [k for k in required if k not in raw]
    if missing:
        raise CalibrationError(f"{source}: missing fields {missing}; {redo}")
    for name in ("settings", "created"):
        if not isinstance(raw[name], Mapping):
            raise CalibrationError(
                f"{source}: {name} must be an object, got {type(raw[name]).__name__}; {redo}"
            )
    if raw["quantile"] not in QUANTILES:
        raise CalibrationError(
            f"{source}: quantile {raw['quantile']!r}; this code reads {' and '.join(QUANTILES)}"
            f" calibrations; {redo}"
        )
    if not isinstance(raw["parts"], Mapping) or not raw["parts"]:
        raise CalibrationError(f"{source}: parts must be a non-empty object; {redo}")
    index_sets, sigma, scores_, n_train = {}, {}, {}, {}
    for name, part in raw["parts"].items():
        index_sets[name], sigma[name], (scores_[name], n_train[name]) = _read_part(
            name, part, source, redo
        )
    n_cal = sum(r.size for r in scores_.values())
    if raw["n_cal"] != n_cal:
        raise CalibrationError(f"{source}: n_cal is {raw['n_cal']} but {n_cal} scores are stored")
    try:
        made = CalibrationSet(
            index_sets=index_sets,
            sigma=sigma,
            scores=scores_,
            q_hat=_decode(raw["q_hat"], f"{source}: q_hat"),
            delta=_decode(raw["delta"], f"{source}: delta"),
            n_train=n_train,
            settings=raw["settings"],
            created=raw["created"],
            quantile=raw["quantile"],
        )
    except CalibrationError as error:
        raise CalibrationError(f"{source}: {error}; {redo}") from None
    for name, part in raw["parts"].items():
        if "q_hat" in part and _decode(part["q_hat"], f"{source}: {name} q_hat") != made.part_q_hat(
            name
        ):
            raise CalibrationError(
                f"{source}: part {name!r} states q_hat {part['q_hat']}, its scores give"
                f" {made.part_q_hat(name)}; {redo}"
            )
    return made


def save_calibration(path: str | Path, cal: CalibrationSet) -> Path:
    """Write a calibration set as a versioned JSON file (+∞ written as ``"inf"``), replacing
    any file there in one step; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(calibration_to_dict(cal), allow_nan=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def load_calibration(path: str | Path) -> CalibrationSet:
    """Read and validate a calibration file (schema, version, shapes, finite sigma, q_hat)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"no calibration file {path}")
    return calibration_from_text(path.read_text(), str(path))


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise _NonFinite(f"the file contains {name}")


def calibration_from_text(text: str, source: str = "calibration") -> CalibrationSet:
    """Parse and validate a calibration document (see :func:`load_calibration`)."""
    try:
        raw = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as error:
        raise CalibrationError(f"{source}: not valid JSON ({error})") from None
    except _NonFinite as error:
        raise CalibrationError(f"{source}: {error}; non-finite numbers are not allowed") from None
    return calibration_from_dict(raw, source)


def _shipped_resource():
    from importlib.resources import files

    return files("pss_drake.models").joinpath(SHIPPED_CALIBRATION)


def shipped_calibration() -> CalibrationSet:
    """The calibration shipped with the package (:data:`SHIPPED_CALIBRATION`)."""
    resource = _shipped_resource()
    if not resource.is_file():
        raise CalibrationError(
            f"no shipped calibration ({SHIPPED_CALIBRATION} in pss_drake.models); make one "
            "with `make calibrate`"
        )
    return calibration_from_text(resource.read_text(), f"pss_drake.models/{SHIPPED_CALIBRATION}")


@lru_cache(maxsize=4)
def _load_cached(path: str, mtime_ns: int) -> CalibrationSet:
    return load_calibration(path)


def calibration_file(path: str | Path) -> CalibrationSet:
    """The calibration set in ``path`` (read once per process while the file is unchanged);
    raises :class:`CalibrationError` for a missing file or one that is not a calibration."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"no calibration file {path}")
    return _load_cached(str(path.resolve()), path.stat().st_mtime_ns)


def calibration_label(path: str | Path | None) -> str:
    """What a result row records of its calibration: the file's path (:data:`SHIPPED` for the
    shipped one, ``path`` None) and the first 12 hex digits of its sha256, so a file changed
    between two runs is another label."""
    if path is None:
        name, data = SHIPPED, _shipped_resource().read_bytes()
    else:
        name, data = str(path), Path(path).read_bytes()
    return f"{name}@{hashlib.sha256(data).hexdigest()[:12]}"


def same_calibration(a: str | None, b: str | None) -> bool:
    """Whether two :func:`calibration_label` s name the same file contents (the same file
    under another path is the same calibration)."""
    digest = [None if label is None else label.rsplit("@", 1)[-1] for label in (a, b)]
    return digest[0] == digest[1]
