"""The paper's queries to Code-as-World-VL, as Qwen chat messages, and the answer they ask for.

A query states only what the information contract gives (:class:`~pss_drake.knowledge.
SceneKnowledge`, the request's ``knowledge``): the scenario and, per object, its id, shape,
size, extent radius ``r_j`` and material class (described in words by
:attr:`~pss_drake.knowledge.MaterialClass.looks`), with the perceived frames and the measured
tracks of the request. No mass, friction, pose or timing from the simulator.

Ceiling fixture: a two-step query. Step 1 shows up to :data:`CEILING_FRAMES` recent RGB frames
with the measured facts (current centre, a few past ``[t, x, y, z]`` samples, the fitted
velocity, the measured extent) and asks the model to interpret the interaction in free text;
step 2 continues the conversation and asks for the structured event as one JSON object
``{id, attachment_state, evolution, release_interval_s, motion}``. ``evolution`` with
``release_interval_s`` says what the object will do (:data:`CEILING_EVOLUTIONS`, the authors'
convention): ``supported`` with null, it stays up (only a ``secure`` object); ``free_fall``
with null, it is falling now; ``free_fall`` with ``[a, b]``, it is still up and is released,
and falls, at a time within ``a … b`` seconds after the observation; ``rest`` with null, it
lies on the floor.

Stack and dominoes: one query with :data:`ROUTE_FRAMES` frames, the object inventory (id,
shape, size, extent radius, material) with the measured centres and short tracks; the answer
is one JSON list with, per object, ``{id, attachment_state, displacements, motion}`` and five
``[dt, dx, dy, dz]`` rows at dt = 0.5 ... 2.5 s.

Messages follow the Qwen chat format: ``[{"role": "system" | "user" | "assistant",
"content": [{"type": "text", "text": ...} | {"type": "image"}, ...]}]``; the images are the
frames of :func:`select_frames`, in the order of the image entries. Thinking is disabled
when the template is applied (``enable_thinking=False``, :data:`CHAT_TEMPLATE_KWARGS`).
Times in the prompts are seconds relative to ``t_k`` (0 = now; release times are after it).
Everything here is a pure function of the request.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from pss_drake.events import (
    ATTACHMENT_STATES,
    DISPLACEMENT_DT,
    MAX_SPEED,
    MECHANISMS,
    RELEASE_WINDOW,
    ObjectTrack,
    SchemaError,
)
from pss_drake.knowledge import MATERIALS, ObjectKnowledge
from pss_drake.predictors.base import PredictionRequest

CEILING_FRAMES = 12
"""Most recent RGB frames shown in the ceiling query (the paper: up to 12)."""
ROUTE_FRAMES = 16
"""Most recent RGB frames shown in the stack and dominoes query (the paper: 16)."""
CEILING_PAST_SAMPLES = 5
"""Past ``[t, x, y, z]`` samples of the panel's track quoted in the ceiling query ("a few")."""
ROUTE_TRACK_SAMPLES = 4
"""Samples per object quoted in the stack and dominoes query ("short tracks")."""
CHAT_TEMPLATE_KWARGS = {"add_generation_prompt": True, "enable_thinking": False}
"""Arguments of ``apply_chat_template``: open the assistant turn, no thinking block."""
DIGITS = 3
"""Decimals of metres, seconds and m/s in the prompts (mm, ms)."""
CEILING_EVOLUTIONS = (
    (
        "supported",
        "null",
        'it stays up over the whole window (only with attachment_state "secure")',
    ),
    ("free_fall", "null", "it has been released and is falling now"),
    (
        "free_fall",
        "[a, b]",
        "it is still up now and will be released, and fall, at some time"
        " between a and b seconds from now",
    ),
    ("rest", "null", "it lies on the floor and stays there"),
)
"""The ceiling answer's ``evolution`` with its ``release_interval_s``, and what each pair
means (the authors' convention, which :func:`pss_drake.events.parse_object_event` enforces)."""
CEILING_EXAMPLE = {
    "attachment_state": "loose",
    "evolution": "free_fall",
    "release_interval_s": [2.0, 3.5],
    "motion": "held at one end only and tilting; expected to drop within seconds",
}
"""The example answer of the ceiling's step 2 (a future release), its id added."""

SYSTEM_PROMPT = (
    "You are a physical reasoning assistant for a legged robot walking through a scene. "
    "From camera frames and measured object motion you predict how objects will move in the "
    "next seconds. Coordinates are world frame, metres, z up; the robot walks along +x at "
    "y = 0. Times are seconds relative to now (0 = the latest frame). Answer exactly in the "
    "format asked for."
)


def query_steps(scenario: str) -> int:
    """Model calls of a scenario's query: 2 for the ceiling (interpret, then answer), else 1."""
    return 2 if scenario == "ceiling" else 1


def select_frames(request: PredictionRequest) -> tuple[tuple[float, np.ndarray], ...]:
    """The most recent frames the query shows (oldest first)."""
    n = CEILING_FRAMES if request.scenario == "ceiling" else ROUTE_FRAMES
    return request.frames[-n:]


def ceiling_target(request: PredictionRequest) -> ObjectKnowledge:
    """The ceiling query's object: the inventory's only hazard (the panel)."""
    hazards = [obj for obj in request.inventory if obj.hazard]
    if len(hazards) != 1:
        raise ValueError(
            "the ceiling query is about exactly one hazardous object; the inventory has"
            f" {[obj.object_id for obj in hazards]}"
        )
    return hazards[0]


def answer_ids(request: PredictionRequest) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(known_ids, required_ids)`` of the answer: the ceiling target alone, or every
    inventory object (each answered exactly once)."""
    if request.scenario == "ceiling":
        ids = (ceiling_target(request).object_id,)
    else:
        ids = request.object_ids
    return ids, ids


def answer_events(request: PredictionRequest, value: Any) -> list[Any]:
    """The decoded answer as a list of object events: the ceiling answer is one JSON object,
    the stack and dominoes answer one JSON list. Raises SchemaError for the other shape."""
    if request.scenario == "ceiling":
        if not isinstance(value, dict):
            raise SchemaError(
                f"the ceiling answer must be one JSON object, got a {_json_type(value)}"
            )
        return [value]
    if not isinstance(value, list):
        raise SchemaError(
            f"the {request.scenario} answer must be a JSON list of objects, got a"
            f" {_json_type(value)}"
        )
    return value


def build_messages(request: PredictionRequest, answers: Sequence[str] = ()) -> list[dict]:
    """Chat messages for the next step of the request's query.

    ``answers``: the model's responses to the earlier steps (the ceiling's step 2 takes the
    step-1 interpretation). Raises ValueError past the last step.
    """
    steps = query_steps(request.scenario)
    if len(answers) >= steps:
        raise ValueError(
            f"the {request.scenario} query has {steps} step(s); got {len(answers)} answers"
        )
    system = {"role": "system", "content": [_text(SYSTEM_PROMPT)]}
    if request.scenario != "ceiling":
        return [
            system,
            {"role": "user", "content": [*_frame_entries(request), _text(_route_query(request))]},
        ]
    target = ceiling_target(request)
    step1 = {
        "role": "user",
        "content": [
            *_frame_entries(request),
            _text(_ceiling_interpretation_query(request, target)),
        ],
    }
    if not answers:
        return [system, step1]
    return [
        system,
        step1,
        {"role": "assistant", "content": [_text(answers[0])]},
        {"role": "user", "content": [_text(_ceiling_event_query(target))]},
    ]


def n_images(messages: Sequence[dict]) -> int:
    """Image entries in the messages (the number of images the processor must be given)."""
    return sum(
        1
        for message in messages
        if isinstance(message["content"], list)
        for item in message["content"]
        if item.get("type") == "image"
    )


def _json_type(value: Any) -> str:
    names = {dict: "object", list: "list", str: "string", bool: "boolean", type(None): "null"}
    return names.get(type(value), "number")


def _text(text: str) -> dict:
    return {"type": "text", "text": text}


def _frame_entries(request: PredictionRequest) -> list[dict]:
    frames = select_frames(request)
    entries: list[dict] = [_text(f"{len(frames)} recent camera frames, oldest first.")]
    for k, (time, _) in enumerate(frames, start=1):
        entries.append(_text(f"\nFrame {k} (t = {_num(time - request.t_k)} s):"))
        entries.append({"type": "image"})
    return entries


def _num(x: float) -> str:
    x = float(x)
    if not np.isfinite(x):
        return "unknown"
    text = f"{x:.{DIGITS}f}"
    return "0.000" if text == "-0.000" else text


def _vec(values: Any) -> str:
    return "[" + ", ".join(_num(x) for x in np.asarray(values, dtype=float).ravel()) + "]"


def _track(request: PredictionRequest, object_id: str) -> ObjectTrack | None:
    try:
        return request.tracks.get(object_id)
    except KeyError:
        return None


def _samples(request: PredictionRequest, track: ObjectTrack, n: int) -> str:
    """Up to ``n`` samples ``[t, x, y, z]`` evenly spread over the track, latest included."""
    count = track.times.shape[0]
    if count == 0:
        return "none"
    picks = np.unique(np.linspace(0, count - 1, min(n, count)).round().astype(int))
    rows = [np.concatenate([[track.times[i] - request.t_k], track.centroids[i]]) for i in picks]
    return "[" + ", ".join(_vec(row) for row in rows) + "]"


def _size(obj: ObjectKnowledge) -> str:
    size = tuple(getattr(obj, "size", ()) or ())
    if not size:
        return "size unknown"
    if obj.shape == "sphere":
        return f"radius {_num(size[0])} m"
    return "size " + " x ".join(_num(s) for s in size) + " m"


def _material(obj: ObjectKnowledge) -> str:
    """The object's material class, in words where the contract's table describes it."""
    material = getattr(obj, "material", "")
    if not isinstance(material, str) or not material:
        return "material unknown"
    known = MATERIALS.get(material)
    looks = f" ({known.looks})" if known is not None else ""
    return f"material {material}{looks}"


def describe_object(obj: ObjectKnowledge) -> str:
    """What the queries say of an inventory object: exactly the contract's fields
    (:class:`~pss_drake.knowledge.ObjectKnowledge`) but its id: shape, size, extent radius
    ``r_j`` and material class."""
    return f"{obj.shape}, {_size(obj)}, extent radius {_num(obj.radius)} m, {_material(obj)}"


def _measured(request: PredictionRequest, obj: ObjectKnowledge, n_samples: int) -> list[str]:
    track = _track(request, obj.object_id)
    if track is None or track.times.shape[0] == 0:
        return ["not measured yet"]
    last_seen = _num(track.last_seen - request.t_k)
    seen = "" if track.seen else f" (not in the latest frame; last seen at t = {last_seen} s)"
    return [
        f"current centre [x, y, z] = {_vec(track.centroid)} m{seen}",
        f"past samples [t, x, y, z] = {_samples(request, track, n_samples)}",
        f"fitted velocity [vx, vy, vz] = {_vec(track.velocity)} m/s",
        f"measured extent = {_vec(track.extent)} m",
    ]


def _ceiling_interpretation_query(request: PredictionRequest, target: ObjectKnowledge) -> str:
    facts = "\n".join(f"- {line}" for line in _measured(request, target, CEILING_PAST_SAMPLES))
    return (
        f"\nScene: {request.scenario}. The frames show '{target.object_id}'"
        f" ({describe_object(target)}), an object at the ceiling above the robot's route.\n"
        f"Measured facts about '{target.object_id}':\n{facts}\n\n"
        "Interpret the interaction: is it held as it was mounted, held only in part,"
        " falling, or lying on the floor? How are its supports behaving, and what will happen"
        f" to it in the next {RELEASE_WINDOW:g} s: will it stay up, or come down, and when?"
        " Answer in a few sentences."
    )


def _ceiling_event_query(target: ObjectKnowledge) -> str:
    example = {"id": target.object_id, **CEILING_EXAMPLE}
    pairs = "\n".join(
        f'  - "evolution": "{evolution}" with "release_interval_s": {release}: {meaning}'
        for evolution, release, meaning in CEILING_EVOLUTIONS
    )
    return (
        "Now give your prediction as exactly one JSON object and nothing else, with the fields\n"
        f'- "id": "{target.object_id}"\n'
        f'- "attachment_state": one of {json.dumps(list(ATTACHMENT_STATES))}, how it is held'
        " now (secure: as mounted; loose: still up but held only in part or weakly; detached:"
        " nothing holds it; grounded: on the floor; uncertain: cannot tell)\n"
        f'- "evolution", one of {json.dumps(list(MECHANISMS))}, and "release_interval_s",'
        f" which together say what it will do over the next {RELEASE_WINDOW:g} s; use one of"
        f" these pairs, with 0 <= a <= b <= {RELEASE_WINDOW:g}:\n{pairs}\n"
        '- "motion": a short description of its motion\n'
        f"For example (a release expected later): {json.dumps(example)}"
    )


def _route_query(request: PredictionRequest) -> str:
    lines = []
    for obj in request.inventory:
        measured = "; ".join(_measured(request, obj, ROUTE_TRACK_SAMPLES))
        lines.append(f"- {obj.object_id}: {describe_object(obj)}; {measured}")
    rows = ", ".join(f"[{dt}, dx, dy, dz]" for dt in DISPLACEMENT_DT)
    example = {
        "id": request.inventory[0].object_id if request.inventory else "block0",
        "attachment_state": "grounded",
        "displacements": [[dt, 0.0, 0.0, 0.0] for dt in DISPLACEMENT_DT],
        "motion": "stays at rest",
    }
    return (
        f"\nScene: {request.scenario}. Object inventory with measurements:\n"
        + "\n".join(lines)
        + "\n\nFor every object, predict its displacement from its current centre at dt = "
        + ", ".join(str(dt) for dt in DISPLACEMENT_DT)
        + " s from now. Answer with exactly one JSON list and nothing else, one entry per"
        " object, each with the fields\n"
        '- "id": the object id\n'
        f'- "attachment_state": one of {json.dumps(list(ATTACHMENT_STATES))}\n'
        f'- "displacements": five rows {rows}, metres, world frame (an object at rest has'
        f" zeros; moves faster than {MAX_SPEED:g} m/s are rejected)\n"
        '- "motion": a short description of its motion\n'
        f"For example, one entry: {json.dumps(example)}"
    )
