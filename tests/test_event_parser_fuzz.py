"""Fuzzing the answer parser (``extract_json`` + the event schema) with hypothesis.

Valid generated answers, bare or fenced, are accepted and read back exactly; truncated,
duplicated-key, NaN/Infinity, out-of-range, wrong-grid, extra-text and two-value answers
are never accepted.
"""

from __future__ import annotations

import json
import string

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pss_drake.events import (
    ATTACHMENT_STATES,
    DISPLACEMENT_DT,
    MAX_SPEED,
    MECHANISMS,
    RELEASE_WINDOW,
    SchemaError,
    Tracks,
)
from pss_drake.predictors import PredictionRequest, extract_json, parse_answer
from pss_drake.scenarios.base import SceneObject

FUZZ = settings(max_examples=150, deadline=None)

PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
ROUTE_OBJECTS = (
    SceneObject("block0", "block0", 0.23),
    SceneObject("block1", "block1", 0.25),
    SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,)),
)
ROUTE_IDS = tuple(obj.object_id for obj in ROUTE_OBJECTS)
CEILING = PredictionRequest(3.0, "ceiling", (), Tracks(3.0), (PANEL,))
ROUTE = PredictionRequest(3.0, "stack", (), Tracks(3.0), ROUTE_OBJECTS)
PROSE = string.ascii_letters + string.digits + " .,:;!?'-()\n"
"""Prose characters: no quotes, brackets, braces, backticks or '<', so that prose around an
answer can never close or open a JSON value or a fence by accident."""

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
descriptions = st.text(max_size=40) | st.sampled_from(["```", "a ```json b", "<think>", "</think>"])
"""Motion descriptions, with fence and thinking markers that a valid answer may quote."""


@st.composite
def ceiling_events(draw):
    """A valid ceiling answer in the authors' convention: ``supported`` only for a secure
    object and without an interval, ``rest`` without one, ``free_fall`` with or without."""
    attachment = draw(st.sampled_from(ATTACHMENT_STATES))
    mechanisms = [m for m in MECHANISMS if not (m == "supported" and attachment != "secure")]
    mechanism = draw(st.sampled_from(mechanisms))
    bounds = st.floats(0.0, RELEASE_WINDOW, allow_nan=False)
    interval = None
    if mechanism == "free_fall":
        interval = draw(st.none() | st.lists(bounds, min_size=2, max_size=2).map(sorted))
    event = {
        "id": "panel",
        "attachment_state": attachment,
        "evolution": mechanism,
        "release_interval_s": interval,
    }
    if draw(st.booleans()):
        event["motion"] = draw(descriptions)
    return event


@st.composite
def route_events(draw, object_id: str):
    # Per-axis step speeds within MAX_SPEED / sqrt(3) keep every knot-to-knot speed legal.
    limit = 0.99 * MAX_SPEED / np.sqrt(3.0)
    velocities = draw(
        st.lists(st.lists(st.floats(-limit, limit), min_size=3, max_size=3), min_size=5, max_size=5)
    )
    steps = np.diff(np.concatenate([[0.0], DISPLACEMENT_DT]))
    positions = np.cumsum(np.array(velocities) * steps[:, None], axis=0)
    rows = [[dt, *map(float, p)] for dt, p in zip(DISPLACEMENT_DT, positions, strict=True)]
    event = {
        "id": object_id,
        "attachment_state": draw(st.sampled_from(ATTACHMENT_STATES)),
        "displacements": rows,
    }
    if draw(st.booleans()):
        event["motion"] = draw(descriptions)
    return event


@st.composite
def route_answers(draw):
    events = [draw(route_events(i)) for i in ROUTE_IDS]
    return draw(st.permutations(events))


@st.composite
def answers(draw):
    """``(request, value)``: a valid answer for the ceiling or the stack query."""
    if draw(st.booleans()):
        return CEILING, draw(ceiling_events())
    return ROUTE, draw(route_answers())


@st.composite
def rendered(draw, value):
    """The answer as a model might write it: compact or indented, bare or fenced."""
    text = json.dumps(
        value, indent=draw(st.sampled_from([None, 1, 2])), ensure_ascii=draw(st.booleans())
    )
    fence = draw(st.sampled_from(["", "```json\n", "```\n", "```JSON\n"]))
    if fence:
        text = f"{fence}{text}\n```"
    pad = st.sampled_from(["", " ", "\n", "\n\n  "])
    return draw(pad) + text + draw(pad)


def _invalid(request, text):
    prediction = parse_answer(request, text, source="vlm")
    assert prediction.source == "vlm" and prediction.t_k == request.t_k
    assert not prediction.valid and prediction.reason, f"accepted {text!r}"
    return prediction.reason


# --- valid answers are accepted and read back exactly ---------------------------------------


@FUZZ
@given(st.data())
def test_valid_answers_are_accepted_exactly(data):
    request, value = data.draw(answers())
    text = data.draw(rendered(value))

    prediction = parse_answer(request, text, source="vlm")

    assert prediction.valid, prediction.reason
    for raw in [value] if isinstance(value, dict) else value:
        event = prediction.event(raw["id"])
        assert event.attachment_state == raw["attachment_state"]
        assert event.description == raw.get("motion", "")
        if "displacements" in raw:
            assert event.mechanism == "displacement"
            np.testing.assert_array_equal(event.displacements, np.array(raw["displacements"]))
        else:
            assert event.mechanism == raw["evolution"]
            interval = raw["release_interval_s"]
            assert event.release_interval == (None if interval is None else tuple(interval))


def test_an_empty_thinking_block_is_tolerated_but_thinking_is_not():
    answer = json.dumps(
        {
            "id": "panel",
            "attachment_state": "secure",
            "evolution": "supported",
            "release_interval_s": None,
        }
    )
    assert parse_answer(CEILING, "<think>\n\n</think>\n\n" + answer, source="vlm").valid
    assert "thinking" in _invalid(CEILING, "<think>it will fall</think>\n" + answer)


# --- malformed answers are never accepted ----------------------------------------------------


@pytest.mark.parametrize(
    ("attachment", "mechanism", "interval", "match"),
    [
        ("secure", "supported", [1.0, 2.0], "'supported' means it stays up"),
        ("secure", "supported", [0.0, 0.0], "'supported' means it stays up"),
        ("loose", "supported", None, "'supported' means it stays up"),
        ("uncertain", "supported", [1.0, 2.0], "'supported' means it stays up"),
        ("detached", "supported", None, "'supported' means it stays up"),
        ("grounded", "supported", None, "'supported' means it stays up"),
        ("grounded", "rest", [0.0, 1.0], "at rest takes no release interval"),
        ("secure", "rest", [2.0, 3.0], "at rest takes no release interval"),
    ],
)
def test_mechanisms_outside_the_authors_convention_are_schema_errors(
    attachment, mechanism, interval, match
):
    # A future release is free_fall with its interval; supported stays up (secure, no
    # interval); rest takes no interval.
    from pss_drake.events import parse_object_event

    raw = {
        "id": "panel",
        "attachment_state": attachment,
        "evolution": mechanism,
        "release_interval_s": interval,
    }
    with pytest.raises(SchemaError, match=match):
        parse_object_event(raw, known_ids=["panel"])
    assert match in _invalid(CEILING, json.dumps(raw))  # the whole answer is invalid
    future = {**raw, "evolution": "free_fall", "release_interval_s": [1.0, 2.0]}
    event = parse_object_event(future, known_ids=["panel"])
    assert (event.mechanism, event.release_interval) == ("free_fall", (1.0, 2.0))


@FUZZ
@given(st.data())
def test_truncated_answers_are_invalid(data):
    request, value = data.draw(answers())
    text = data.draw(rendered(value))
    cut = data.draw(st.integers(0, len(text.rstrip()) - 1))
    _invalid(request, text[:cut])


@FUZZ
@given(st.data())
def test_duplicate_keys_are_invalid(data):
    request, value = data.draw(answers())
    events = [value] if isinstance(value, dict) else value
    k = data.draw(st.integers(0, len(events) - 1))
    items = list(events[k].items())
    key, original = data.draw(st.sampled_from(items))
    repeat = data.draw(st.sampled_from([original, "secure", 0.0, None]))
    items.insert(data.draw(st.integers(0, len(items))), (key, repeat))
    pieces = [json.dumps(e) for e in events]
    pieces[k] = "{" + ", ".join(f"{json.dumps(a)}: {json.dumps(b)}" for a, b in items) + "}"
    text = pieces[0] if isinstance(value, dict) else "[" + ", ".join(pieces) + "]"

    assert "duplicate keys" in _invalid(request, text)


@FUZZ
@given(answer=route_answers(), data=st.data())
def test_nan_and_infinity_literals_are_invalid(answer, data):
    k = data.draw(st.integers(0, len(answer) - 1))
    row, col = data.draw(st.integers(0, 4)), data.draw(st.integers(0, 3))
    literal = data.draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e400"]))
    answer[k]["displacements"][row][col] = "__LITERAL__"
    text = json.dumps(answer).replace('"__LITERAL__"', literal)

    _invalid(ROUTE, text)


@FUZZ
@given(event=ceiling_events(), data=st.data())
def test_out_of_range_release_intervals_are_invalid(event, data):
    kind = data.draw(st.sampled_from(["negative", "late", "reversed"]))
    if kind == "negative":
        a, b = data.draw(st.floats(-1e6, -1e-9)), data.draw(st.floats(0.0, RELEASE_WINDOW))
    elif kind == "late":
        a, b = (
            data.draw(st.floats(0.0, RELEASE_WINDOW)),
            data.draw(st.floats(RELEASE_WINDOW + 1e-6, 1e6)),
        )
    else:
        b = data.draw(st.floats(0.0, RELEASE_WINDOW - 1e-3))
        a = data.draw(st.floats(b + 1e-6, RELEASE_WINDOW))
    event["release_interval_s"] = [a, b]

    assert "release_interval_s" in _invalid(CEILING, json.dumps(event))


@FUZZ
@given(answer=route_answers(), data=st.data())
def test_impossible_speeds_are_invalid(answer, data):
    k = data.draw(st.integers(0, len(answer) - 1))
    row = data.draw(st.integers(0, 4))
    # A knot moved by at least JUMP: legal steps move under MAX_SPEED * 0.5 s per knot (4 m),
    # so some step now covers more than 8 m/s * 0.5 s.
    jump = data.draw(st.floats(2.0 * MAX_SPEED, 1e6)) * data.draw(st.sampled_from([-1, 1]))
    answer[k]["displacements"][row][1 + data.draw(st.integers(0, 2))] += jump

    assert "speed" in _invalid(ROUTE, json.dumps(answer))


@FUZZ
@given(answer=route_answers(), data=st.data())
def test_off_grid_displacements_are_invalid(answer, data):
    k = data.draw(st.integers(0, len(answer) - 1))
    rows = answer[k]["displacements"]
    kind = data.draw(st.sampled_from(["dt", "fewer", "more", "short_row", "long_row"]))
    if kind == "dt":
        rows[data.draw(st.integers(0, 4))][0] += data.draw(st.sampled_from([-1, 1])) * data.draw(
            st.floats(1e-4, 10.0)
        )
    elif kind == "fewer":
        del rows[data.draw(st.integers(0, 4))]
    elif kind == "more":
        rows.append([3.0, 0.0, 0.0, 0.0])
    elif kind == "short_row":
        rows[data.draw(st.integers(0, 4))].pop()
    else:
        rows[data.draw(st.integers(0, 4))].append(0.0)

    _invalid(ROUTE, json.dumps(answer))


@FUZZ
@given(st.data())
def test_extra_text_around_the_answer_is_invalid(data):
    request, value = data.draw(answers())
    text = data.draw(rendered(value))
    prose = st.text(PROSE, min_size=1, max_size=30).filter(str.strip)
    where = data.draw(st.sampled_from(["before", "after", "both"]))
    before = data.draw(prose) + " " if where in ("before", "both") else ""
    after = " " + data.draw(prose) if where in ("after", "both") else ""

    _invalid(request, before + text + after)


@FUZZ
@given(st.data())
def test_two_json_values_are_invalid(data):
    request, value = data.draw(answers())
    first, second = data.draw(rendered(value)), data.draw(rendered(value))
    _invalid(request, first + data.draw(st.sampled_from(["", "\n", " "])) + second)


@FUZZ
@given(st.data())
def test_wrong_shapes_ids_and_fields_are_invalid(data):
    request, value = data.draw(answers())
    events = [value] if isinstance(value, dict) else value
    event = events[data.draw(st.integers(0, len(events) - 1))]
    kind = data.draw(st.sampled_from(["state", "id", "extra", "missing", "shape"]))
    if kind == "state":
        event["attachment_state"] = data.draw(
            st.text(max_size=10).filter(lambda s: s not in ATTACHMENT_STATES)
        )
    elif kind == "id":
        event["id"] = data.draw(
            st.text(max_size=10).filter(lambda s: s not in ("panel", *ROUTE_IDS))
        )
    elif kind == "extra":
        event[data.draw(st.sampled_from(["confidence", "dt", "Id"]))] = 1
    elif kind == "missing":
        del event["attachment_state"]
    else:  # the ceiling answer as a list, the route answer as one object
        value = [value] if isinstance(value, dict) else value[0]

    _invalid(request, json.dumps(value))


def test_route_answers_must_answer_every_object_once():
    rows = [[dt, 0.0, 0.0, 0.0] for dt in DISPLACEMENT_DT]
    events = [{"id": i, "attachment_state": "grounded", "displacements": rows} for i in ROUTE_IDS]
    assert parse_answer(ROUTE, json.dumps(events), source="vlm").valid
    assert "no answer" in _invalid(ROUTE, json.dumps(events[:2]))
    assert "more than once" in _invalid(ROUTE, json.dumps([*events, events[0]]))


@FUZZ
@given(st.text(max_size=200))
def test_arbitrary_text_is_never_accepted(text):
    _invalid(ROUTE, text)
    _invalid(CEILING, text)


json_values = st.recursive(
    st.none() | st.booleans() | finite | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)


@FUZZ
@given(json_values)
def test_arbitrary_json_is_an_invalid_prediction_not_an_exception(value):
    _invalid(ROUTE, json.dumps(value))
    _invalid(CEILING, json.dumps(value))


@pytest.mark.parametrize(
    "text",
    [
        "```json\n[]\n```\nDone.",
        "```json\n[]",
        "```python\n[]\n```",
        "[" * 100_000 + "]" * 100_000,
        "1" * 5000,
        '{"a": 1}{"a": 1}',
        '{"a": 1, "a": 1}',
        '{"a": {"b": 1, "b": 2}}',
        "",
        "   \n ",
    ],
)
def test_extract_json_rejects_edge_cases(text):
    with pytest.raises(SchemaError):
        extract_json(text)


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ('```json\n{"a": [1, 2.5]}\n```', {"a": [1, 2.5]}),
        ("  [1]\n", [1]),
        ("```\n[]```", []),
        ('["a ``` in a string"]', ["a ``` in a string"]),
        ('```json\n["```"]\n```', ["```"]),
    ],
)
def test_extract_json_accepts_one_value(text, value):
    assert extract_json(text) == value


def test_displacement_hypotheses_are_checked_like_displacements():
    from pss_drake.events import MAX_HYPOTHESES, parse_object_event

    rows = [[dt, 0.1 * dt, 0.0, 0.0] for dt in DISPLACEMENT_DT]
    base = {"id": "ball", "attachment_state": "uncertain", "displacements": rows}
    ok = parse_object_event({**base, "hypotheses": [rows, rows]}, known_ids=ROUTE_IDS)
    assert ok.hypotheses.shape == (2, 5, 4)
    far = [[dt, 0.1 * dt + 0.5, 0.0, 0.0] for dt in DISPLACEMENT_DT]
    fast = [[dt, 9.0 * dt, 0.0, 0.0] for dt in DISPLACEMENT_DT]
    bad = [
        ({**base, "hypotheses": [far]}, "mean"),  # not their mean
        ({**base, "hypotheses": []}, "1 to"),
        ({**base, "hypotheses": [rows] * (MAX_HYPOTHESES + 1)}, "1 to"),
        ({**base, "hypotheses": [rows[:4]]}, "rows"),  # wrong grid
        ({**base, "displacements": fast, "hypotheses": [fast]}, "speed"),
        ({**base, "hypotheses": "[[0.5, 0, 0, 0]]"}, "list"),
        (
            {
                "id": "ball",
                "attachment_state": "secure",
                "evolution": "rest",
                "release_interval_s": None,
                "hypotheses": [rows],
            },
            "only a displacement",
        ),
    ]
    for raw, match in bad:
        with pytest.raises(SchemaError, match=match):
            parse_object_event(raw, known_ids=ROUTE_IDS)


# --- no answer escapes the parser, whatever its size ------------------------------------------

pathological_text = st.builds(
    lambda head, fill, n, tail: head + fill * n + tail,
    st.sampled_from(["", "```", "```json", "```json\n{", "<think>", '{"id": ', "["]),
    st.sampled_from([" ", "\n", " \n\t", "{", "[", "9", "`", "0."]),
    st.integers(0, 80_000),
    st.sampled_from(["", "```", "}", "]", "x"]),
)


@settings(max_examples=200, deadline=None)
@given(st.one_of(pathological_text, st.text(max_size=3000)))
def test_any_text_is_a_prediction_never_an_exception(text):
    for request in (CEILING, ROUTE):
        prediction = parse_answer(request, text, source="vlm")
        assert prediction.t_k == request.t_k and prediction.source == "vlm"
        assert prediction.valid or prediction.reason


def test_the_fuzz_bench_finds_no_escaped_exception_and_no_mismatch():
    from pss_drake.diagrams.bench_parser import fuzz

    result = fuzz(3000, seed=1)
    assert result["escaped_exceptions"] == 0
    assert result["validity_mismatches"] == 0
    assert 0 < result["accepted"] < result["answers"]
