"""The OmniVLA baseline: checkpoint loading, the controller in an episode with a tiny
random-weight model, and the unavailable method's n/a rows."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator

from pss_drake.omnivla import INSTRUCTION, OmniVlaUnavailable, decode, load_omnivla
from pss_drake.scenarios.registry import case_by_id


class TinyOmniVla(torch.nn.Module):
    """A random-weight stand-in for the test only: image + goal -> 8 waypoints."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 4, 5, stride=4)
        self.head = torch.nn.Linear(4 + 4, 32)

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        features = self.conv(image).mean(dim=(2, 3))
        out = self.head(torch.cat([features, goal * 0.01], dim=1))
        return out.reshape(-1, 8, 4) * 3.0


def _checkpoint(directory, variant="edge"):
    """A checkpoint folder as a user makes one: the model exported to ONNX, and a manifest."""
    directory.mkdir(parents=True, exist_ok=True)
    example = (torch.zeros(1, 3, 48, 64), torch.zeros(1, 4))
    torch.onnx.export(
        TinyOmniVla(),
        example,
        str(directory / "tiny.onnx"),
        input_names=["image", "goal"],
        output_names=["waypoints"],
        dynamo=False,
    )
    (directory / "omnivla.json").write_text(
        json.dumps({"variant": variant, "weights": "tiny.onnx", "image_size": [48, 64], "step": 7})
    )
    return directory


def test_unavailable_checkpoints_say_why(tmp_path, monkeypatch):
    monkeypatch.delenv("PSS_DRAKE_OMNIVLA", raising=False)
    with pytest.raises(OmniVlaUnavailable, match="no OmniVLA checkpoint"):
        load_omnivla()
    with pytest.raises(OmniVlaUnavailable, match="omnivla.json"):
        load_omnivla(tmp_path)
    with pytest.raises(OmniVlaUnavailable, match="OmniVLA-original"):
        load_omnivla(_checkpoint(tmp_path / "orig", variant="original"))
    broken = _checkpoint(tmp_path / "broken")
    (broken / "tiny.onnx").write_bytes(b"not a model")
    with pytest.raises(OmniVlaUnavailable, match="cannot be loaded"):
        load_omnivla(broken)


def test_tiny_model_drives_the_go1_through_the_decoder(tmp_path):
    from pss_drake.diagrams.episode import build_episode
    from pss_drake.diagrams.methods import METHODS, OmniVla

    model = load_omnivla(_checkpoint(tmp_path / "ckpt"))
    assert model.name == "omnivla-edge@7"
    rgb = np.zeros((120, 160, 3), np.uint8)
    waypoints = model.predict(rgb, np.zeros(4), INSTRUCTION)
    assert waypoints.shape == (8, 4) and np.all(np.isfinite(waypoints))
    with pytest.raises(ValueError, match="instruction"):
        model.predict(rgb, np.zeros(4), "go left")

    spec = dataclasses.replace(METHODS["omnivla"], controller=OmniVla(str(tmp_path / "ckpt")))
    assert spec.unavailable() is None
    episode = build_episode(case_by_id("stack_00"), spec)
    parts = episode.parts
    assert parts.safety_filter is None and parts.navigator is None
    simulator = Simulator(episode.diagram)
    simulator.AdvanceTo(1.5)
    root = simulator.get_context()
    controller = parts.controller
    context = controller.GetMyContextFromRoot(root)
    v, w, updates, failures = context.get_discrete_state(0).get_value()
    assert updates == 3 and failures == 0  # 0.8, 1.13, 1.47 s: 3 Hz after the warm-up
    camera = episode.diagram.GetSubsystemByName("rgbd_camera")
    frame = camera.GetOutputPort("rgbd").Eval(camera.GetMyContextFromRoot(root))
    command = controller.GetOutputPort("body_velocity_command").Eval(context)
    assert command[1] == 0.0 and 0.0 <= command[0] <= 0.3 and abs(command[2]) <= 0.3
    assert (v, w) == tuple(command[[0, 2]])
    assert np.isfinite(frame.time)
    assert decode(model.predict(frame.rgb, np.zeros(4), INSTRUCTION))[0] >= 0.0


def test_benchmark_records_an_unavailable_omnivla_as_n_a(tmp_path, monkeypatch):
    from pss_drake.diagrams.batch import configurations, read_rows, run_batch
    from pss_drake.diagrams.summary import markdown_table, summarize_rows

    monkeypatch.delenv("PSS_DRAKE_OMNIVLA", raising=False)
    configs = configurations([case_by_id("stack_00")], ["omnivla"], poses=2)
    counts = run_batch(configs, tmp_path, progress=False)
    assert counts["ran"] == 0 and counts["unavailable"] == 2 and counts["errors"] == 0
    assert "no OmniVLA checkpoint" in counts["unavailable_reasons"]["omnivla"]
    rows = read_rows(tmp_path)
    assert len(rows) == 2 and all("no OmniVLA checkpoint" in r["unavailable"] for r in rows)
    summary = summarize_rows(rows)
    assert summary["omnivla"]["all"]["n"] == 0
    assert summary["omnivla"]["all"]["unavailable"]
    assert "| omnivla | all | n/a (unavailable) |" in markdown_table(summary)
