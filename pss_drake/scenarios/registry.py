"""Scenario modules by name, and the committed base cases."""

from __future__ import annotations

import importlib
import json
from importlib.resources import files
from types import ModuleType

from pss_drake.scenarios.base import CaseError, CaseSpec

SCENARIOS = ("ceiling", "stack", "dominoes")
"""The benchmark's scenarios, in report order."""
CASES_RESOURCE = "cases.json"
"""The 30 base cases, package data of :mod:`pss_drake.models` (regenerate with
``pss-drake cases --regenerate``)."""
CASE_SEED = 20261213
"""Seed of the committed cases (each scenario derives its own stream from it)."""


_REGISTERED: dict[str, ModuleType] = {}
"""Scenarios added by users (:func:`register`), beside the built-in ones."""


def register(name: str, module: ModuleType) -> None:
    """Make a user scenario module (with ``build_scene(case)``) available under ``name``."""
    if name in SCENARIOS:
        raise ValueError(f"{name!r} is a built-in scenario")
    if not callable(getattr(module, "build_scene", None)):
        raise TypeError(f"scenario module {module!r} has no build_scene(case)")
    _REGISTERED[name] = module


def scenario(name: str) -> ModuleType:
    """The module implementing scenario ``name`` (``generate_cases``, ``build_scene``)."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name not in SCENARIOS:
        known = (*SCENARIOS, *_REGISTERED)
        raise ValueError(f"unknown scenario {name!r}; choose from {known}")
    return importlib.import_module(f"pss_drake.scenarios.{name}")


def generate_all(seed: int = CASE_SEED) -> list[CaseSpec]:
    """All base cases, scenario by scenario, deterministic in ``seed``."""
    cases = []
    for k, name in enumerate(SCENARIOS):
        cases.extend(scenario(name).generate_cases(seed + k))
    return cases


def load_cases() -> list[CaseSpec]:
    """The committed base cases; :class:`~pss_drake.scenarios.base.CaseError` saying what is
    wrong with a truncated, mistyped or duplicated file."""
    return cases_from_text(
        files("pss_drake.models").joinpath(CASES_RESOURCE).read_text(),
        f"pss_drake.models/{CASES_RESOURCE}",
    )


def cases_from_text(text: str, source: str) -> list[CaseSpec]:
    """The cases of a cases file's text (``{"seed": …, "cases": [...]}``), checked: valid
    JSON, every case well formed (:meth:`CaseSpec.from_dict`), no case id twice."""
    redo = "regenerate it with `pss-drake cases --regenerate`"
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as error:
        raise CaseError(f"{source}: not valid JSON ({error}); {redo}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("cases"), list):
        raise CaseError(f"{source}: expected an object with a list of cases; {redo}")
    cases = [CaseSpec.from_dict(c, f"{source}: case {k}") for k, c in enumerate(raw["cases"])]
    ids = [c.case_id for c in cases]
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise CaseError(f"{source}: case ids {twice} appear more than once; {redo}")
    return cases


def case_by_id(case_id: str) -> CaseSpec:
    """The committed base case ``case_id``; ``KeyError`` listing the known ids."""
    cases = load_cases()
    for case in cases:
        if case.case_id == case_id:
            return case
    known = ", ".join(c.case_id for c in cases)
    raise KeyError(f"unknown case {case_id!r}; known: {known}")
