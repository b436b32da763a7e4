"""The ``vlm`` backend end to end with a tiny random-weight Qwen3.5 checkpoint built here
(:mod:`tiny_vlm`), offline."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pss_drake.events import ObjectTrack, Tracks
from pss_drake.predictors import (
    CheckpointError,
    PredictionRequest,
    Predictor,
    ReplayPredictor,
    ResponseLog,
    VlmPredictor,
    parse_answer,
)
from pss_drake.predictors.prompts import (
    CEILING_EXAMPLE,
    CEILING_FRAMES,
    CEILING_PAST_SAMPLES,
    CHAT_TEMPLATE_KWARGS,
    ROUTE_FRAMES,
    build_messages,
    n_images,
    query_steps,
    select_frames,
)
from pss_drake.scenarios.base import SceneObject

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from tiny_vlm import build_checkpoint  # noqa: E402

FRAME_SHAPE = (32, 48, 3)
"""Tiny frames: one merged image token each at 16 px patches, merge 2."""

PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
ROUTE_OBJECTS = (
    SceneObject("block0", "block0", 0.23, shape="box", size=(0.43, 0.16, 0.24)),
    SceneObject("target", "target", 0.178, shape="sphere", size=(0.178,)),
    SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,)),
)
CEILING_ANSWER = {
    "id": "panel",
    "attachment_state": "loose",
    "evolution": "free_fall",
    "release_interval_s": [1.5, 3.0],
    "motion": "hangs from one support, swinging; drops within seconds",
}
ROUTE_ANSWER = [
    {
        "id": obj.object_id,
        "attachment_state": "grounded",
        "displacements": [[dt, 0.1 * k * dt, 0.0, 0.0] for dt in (0.5, 1.0, 1.5, 2.0, 2.5)],
        "motion": "rolls along x" if k else "stays",
    }
    for k, obj in enumerate(ROUTE_OBJECTS)
]


def _track(object_id: str, t_k: float, centre: tuple[float, float, float], n: int = 9):
    times = t_k - 0.05 * np.arange(n)[::-1]
    centroids = np.array(centre) + np.outer(times - t_k, [0.0, 0.0, -0.01])
    return ObjectTrack(
        object_id,
        times,
        centroids,
        extent=np.array([0.4, 0.2, 0.1]),
        velocity=np.array([0.0, 0.0, -0.01]),
        seen=True,
        last_seen=t_k,
    )


def _request(scenario: str, t_k: float = 3.0, n_frames: int = 20) -> PredictionRequest:
    rng = np.random.default_rng(7)
    frames = tuple(
        (t_k - 0.05 * (n_frames - 1 - k), rng.integers(0, 256, FRAME_SHAPE, dtype=np.uint8))
        for k in range(n_frames)
    )
    inventory = (PANEL,) if scenario == "ceiling" else ROUTE_OBJECTS
    tracks = Tracks(
        t_k,
        tuple(_track(obj.object_id, t_k, (1.2, 0.1 * i, 1.98)) for i, obj in enumerate(inventory)),
    )
    return PredictionRequest(t_k, scenario, frames, tracks, inventory)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny random-weight Qwen3.5 image-text-to-text checkpoint directory."""
    return build_checkpoint(tmp_path_factory.mktemp("tiny_qwen3_5_vl"))


def _fake_generate(tokenizer, answers, calls):
    """A stand-in for ``model.generate``: the prompt followed by the next known answer."""
    eos = tokenizer.convert_tokens_to_ids("<|im_end|>")

    def generate(**kwargs):
        calls.append(kwargs)
        answer = answers[len(calls) - 1]
        new = tokenizer(answer, add_special_tokens=False, return_tensors="pt").input_ids
        return torch.cat([kwargs["input_ids"], new, torch.tensor([[eos]])], dim=1)

    return generate


# --- construction: missing checkpoints and code in a checkpoint ---------------------------


def test_missing_checkpoint_names_the_path_and_what_to_do(tmp_path):
    missing = tmp_path / "Code-as-World-VL-9B"
    with pytest.raises(FileNotFoundError) as error:
        VlmPredictor(missing)
    assert str(missing) in str(error.value)
    assert "download" in str(error.value)


def test_directory_without_config_is_not_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        VlmPredictor(tmp_path)


@pytest.mark.parametrize("file", ["config.json", "processor_config.json", "tokenizer_config.json"])
def test_code_in_a_checkpoint_is_refused_without_opt_in(tmp_path, checkpoint, file):
    local = tmp_path / "ckpt"
    shutil.copytree(checkpoint, local)
    marker = tmp_path / "imported"
    (local / "evil.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    raw = json.loads((local / file).read_text())
    raw["auto_map"] = {"AutoModelForImageTextToText": "evil.Model", "AutoProcessor": "evil.P"}
    (local / file).write_text(json.dumps(raw))

    with pytest.raises(CheckpointError) as error:
        VlmPredictor(local)
    assert "trust_remote_code=True" in str(error.value) and file in str(error.value)
    assert not marker.exists()
    opted_in = VlmPredictor(local, trust_remote_code=True)  # accepted, nothing loaded yet
    assert opted_in.trust_remote_code and not marker.exists()


def test_loading_is_offline_and_runs_no_checkpoint_code(checkpoint, monkeypatch):
    seen = []
    for auto in (transformers.AutoProcessor, transformers.AutoModelForImageTextToText):
        original = auto.from_pretrained

        def recording(path, *args, _original=original, **kwargs):
            seen.append(kwargs)
            return _original(path, *args, **kwargs)

        monkeypatch.setattr(auto, "from_pretrained", recording)
    VlmPredictor(checkpoint).load()
    assert len(seen) == 2
    assert all(k["local_files_only"] is True and k["trust_remote_code"] is False for k in seen)


# --- the random-weight model: garbage in, invalid out --------------------------------------


@pytest.mark.parametrize("scenario", ["ceiling", "stack"])
def test_random_weights_give_an_invalid_prediction_and_a_log(checkpoint, tmp_path, scenario):
    log = ResponseLog(tmp_path / "responses.jsonl")
    predictor = VlmPredictor(checkpoint, max_new_tokens=12, log=log)
    assert isinstance(predictor, Predictor)
    request = _request(scenario)

    prediction = predictor.predict(request)

    assert not prediction.valid and prediction.reason
    assert prediction.source == "vlm" and prediction.t_k == request.t_k
    (record,) = log.read()
    assert len(record.responses) == query_steps(scenario)
    assert all(isinstance(r, str) and r for r in record.responses)
    assert record.valid is False and record.reason == prediction.reason
    assert record.request["frame_times"] == [t for t, _ in request.frames]
    replayed = ReplayPredictor(log.path).predict(request)
    assert not replayed.valid and replayed.reason == prediction.reason


# --- the success path through the real processor and tokenizer ----------------------------


def test_known_ceiling_answer_goes_through_both_steps(checkpoint, tmp_path, monkeypatch):
    log = ResponseLog(tmp_path / "responses.jsonl")
    predictor = VlmPredictor(checkpoint, log=log)
    tokenizer = predictor.processor.tokenizer
    interpretation = "The right support has let go; the panel hangs from the left one."
    answer = "```json\n" + json.dumps(CEILING_ANSWER, indent=2) + "\n```"
    calls = []
    monkeypatch.setattr(
        predictor.model, "generate", _fake_generate(tokenizer, [interpretation, answer], calls)
    )
    request = _request("ceiling", n_frames=15)

    prediction = predictor.predict(request)

    assert prediction.valid, prediction.reason
    event = prediction.event("panel")
    assert (event.attachment_state, event.mechanism) == ("loose", "free_fall")
    assert event.release_interval == (1.5, 3.0)
    assert event.description == CEILING_ANSWER["motion"]
    assert len(calls) == 2
    vision_start = tokenizer.convert_tokens_to_ids("<|vision_start|>")
    for call in calls:
        assert call["do_sample"] is False
        assert int((call["input_ids"] == vision_start).sum()) == CEILING_FRAMES
        assert call["image_grid_thw"].shape[0] == CEILING_FRAMES
        prompt = tokenizer.decode(call["input_ids"][0])
        assert prompt.endswith("<|im_start|>assistant\n<think>\n\n</think>\n\n")
    first, second = (tokenizer.decode(c["input_ids"][0]) for c in calls)
    assert interpretation not in first and interpretation in second
    assert '"release_interval_s"' in second
    (record,) = log.read()
    assert record.responses == (interpretation, answer) and record.valid is True
    replayed = ReplayPredictor(log.path).predict(request)
    assert replayed.valid and replayed.source == "replay"
    assert replayed.event("panel").release_interval == event.release_interval


def test_known_route_answer_is_one_query_with_sixteen_frames(checkpoint, monkeypatch):
    predictor = VlmPredictor(checkpoint)
    tokenizer = predictor.processor.tokenizer
    calls = []
    answer = json.dumps(ROUTE_ANSWER)
    monkeypatch.setattr(predictor.model, "generate", _fake_generate(tokenizer, [answer], calls))

    prediction = predictor.predict(_request("dominoes", n_frames=20))

    assert prediction.valid, prediction.reason
    assert [e.object_id for e in prediction.events] == ["block0", "target", "ball"]
    np.testing.assert_allclose(
        prediction.event("ball").displacements, np.array(ROUTE_ANSWER[2]["displacements"])
    )
    (call,) = calls
    assert call["image_grid_thw"].shape[0] == ROUTE_FRAMES
    assert "pixel_values" in call


def test_answer_with_prose_around_the_json_is_invalid(checkpoint, monkeypatch):
    predictor = VlmPredictor(checkpoint)
    tokenizer = predictor.processor.tokenizer
    answer = "Here is my prediction: " + json.dumps(ROUTE_ANSWER) + " Hope it helps."
    monkeypatch.setattr(predictor.model, "generate", _fake_generate(tokenizer, [answer], []))

    prediction = predictor.predict(_request("stack"))

    assert not prediction.valid and "JSON" in prediction.reason


# --- failures are invalid predictions, never exceptions ------------------------------------


def test_a_generation_error_is_an_invalid_prediction(checkpoint, tmp_path, monkeypatch):
    log = ResponseLog(tmp_path / "responses.jsonl")
    predictor = VlmPredictor(checkpoint, log=log)

    def broken(**kwargs):
        raise RuntimeError("CUDA out of memory")

    monkeypatch.setattr(predictor.model, "generate", broken)
    prediction = predictor.predict(_request("ceiling"))

    assert not prediction.valid
    assert "RuntimeError" in prediction.reason and "out of memory" in prediction.reason
    assert "step 1" in prediction.reason
    (record,) = log.read()
    assert record.responses == () and record.valid is False


def test_a_load_error_is_an_invalid_prediction_at_predict_time(checkpoint, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    predictor = VlmPredictor(broken)  # the directory looks like a checkpoint

    first = predictor.predict(_request("stack"))
    second = predictor.predict(_request("stack", t_k=4.0))

    assert not first.valid and "cannot load VLM checkpoint" in first.reason
    assert str(broken) in first.reason
    assert not second.valid and second.reason == first.reason and second.t_k == 4.0
    with pytest.raises(CheckpointError):
        predictor.load()


# --- the prompts ----------------------------------------------------------------------------


def test_ceiling_query_is_two_steps_with_measured_facts():
    request = _request("ceiling", n_frames=20)
    step1 = build_messages(request)
    step2 = build_messages(request, ["it hangs from one support"])

    assert [m["role"] for m in step1] == ["system", "user"]
    assert [m["role"] for m in step2] == ["system", "user", "assistant", "user"]
    assert n_images(step1) == n_images(step2) == CEILING_FRAMES
    assert [t for t, _ in select_frames(request)] == [
        t for t, _ in request.frames[-CEILING_FRAMES:]
    ]
    facts = " ".join(item["text"] for item in step1[1]["content"] if item["type"] == "text")
    assert "[1.200, 0.000, 1.980]" in facts  # current centre
    assert "1.160 x 0.460 x 0.076" in facts  # panel size
    assert "velocity [vx, vy, vz] = [0.000, 0.000, -0.010]" in facts
    samples = facts.split("past samples [t, x, y, z] = ")[1].split("\n")[0]
    assert samples.count("[") - 1 == CEILING_PAST_SAMPLES
    assert step2[2]["content"][0]["text"] == "it hangs from one support"
    question = step2[3]["content"][0]["text"]
    assert "release_interval_s" in question and "exactly one JSON object" in question
    with pytest.raises(ValueError, match="2 step"):
        build_messages(request, ["a", "b"])


def test_route_query_lists_every_object_with_its_extent():
    request = _request("stack", n_frames=30)
    (system, user) = build_messages(request)

    assert system["role"] == "system" and user["role"] == "user"
    assert n_images([system, user]) == ROUTE_FRAMES
    text = user["content"][-1]["text"]
    for obj in ROUTE_OBJECTS:
        assert f"- {obj.object_id}: {obj.shape}" in text
        assert f"extent radius {obj.radius:.3f} m" in text
    assert "[0.5, dx, dy, dz]" in text and "exactly one JSON list" in text


def test_chat_template_disables_thinking_and_places_every_image(checkpoint):
    processor = VlmPredictor(checkpoint).processor
    messages = build_messages(_request("stack"))

    prompt = processor.apply_chat_template(messages, tokenize=False, **CHAT_TEMPLATE_KWARGS)

    assert prompt.startswith("<|im_start|>system\n")
    assert prompt.count("<|vision_start|><|image_pad|><|vision_end|>") == ROUTE_FRAMES
    assert prompt.endswith("<|im_start|>assistant\n<think>\n\n</think>\n\n")


# --- the ceiling answer's convention and the information contract ---------------------------


@pytest.mark.parametrize(
    ("attachment", "evolution", "release"),
    [
        ("secure", "supported", None),
        ("detached", "free_fall", None),
        ("loose", "free_fall", [2.0, 3.5]),
        ("grounded", "rest", None),
    ],
)
def test_every_pair_the_ceiling_prompt_offers_is_a_valid_answer(attachment, evolution, release):
    request = _request("ceiling")
    question = build_messages(request, ["it hangs"])[3]["content"][0]["text"]
    shown = "[a, b]" if release else "null"
    assert f'"evolution": "{evolution}" with "release_interval_s": {shown}' in question
    answer = {
        "id": "panel",
        "attachment_state": attachment,
        "evolution": evolution,
        "release_interval_s": release,
        "motion": "",
    }
    prediction = parse_answer(request, json.dumps(answer), source="vlm")
    assert prediction.valid, prediction.reason
    event = prediction.event("panel")
    assert event.mechanism == evolution
    assert event.release_interval == (None if release is None else tuple(release))


def test_the_ceiling_prompt_example_is_a_future_release_and_valid():
    request = _request("ceiling")
    question = build_messages(request, ["it hangs"])[3]["content"][0]["text"]
    example = json.loads(question.split("For example (a release expected later): ")[1])
    assert example == {"id": "panel", **CEILING_EXAMPLE}
    assert example["evolution"] == "free_fall" and example["release_interval_s"] is not None
    assert parse_answer(request, json.dumps(example), source="vlm").valid
    # What the convention rules out is not what the prompt asks for.
    stays = {**example, "evolution": "supported"}  # "supported" with a release interval
    assert not parse_answer(request, json.dumps(stays), source="vlm").valid


def test_prompts_state_the_contract_and_nothing_else():
    from pss_drake.knowledge import MATERIALS, ObjectKnowledge

    panel = ObjectKnowledge("panel", "box", (1.16, 0.46, 0.076), 0.62, "ceiling_tile")
    ball = ObjectKnowledge("ball", "sphere", (0.15,), 0.15, "hollow_ball")
    block = ObjectKnowledge("block0", "box", (0.43, 0.16, 0.24), 0.23, "")
    base = _request("ceiling")
    ceiling = PredictionRequest(base.t_k, "ceiling", base.frames, base.tracks, (panel,))
    route = PredictionRequest(base.t_k, "stack", base.frames, base.tracks, (block, ball))
    texts = {
        "ceiling": " ".join(
            item["text"]
            for message in build_messages(ceiling, ["it hangs"])
            for item in message["content"]
            if item["type"] == "text"
        ),
        "stack": build_messages(route)[1]["content"][-1]["text"],
    }
    assert "material ceiling_tile (" + MATERIALS["ceiling_tile"].looks + ")" in texts["ceiling"]
    assert "extent radius 0.620 m" in texts["ceiling"]
    assert (
        "ball: sphere, radius 0.150 m, extent radius 0.150 m, material hollow_ball"
        in texts["stack"]
    )
    assert (
        "block0: box, size 0.430 x 0.160 x 0.240 m, extent radius 0.230 m, material unknown"
        in (texts["stack"])
    )
    for text in texts.values():
        for word in ("mass", "kg", "friction", "density", "placed", "supports are"):
            assert word not in text.lower(), word
