"""Bad files and interrupted runs: no code runs from a checkpoint, no row is lost on resume, no
answer hangs or escapes the parser, a calibration that does not fit the scene is refused, and
a run's workers end with it."""

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from pss_drake.calibration import CalibrationError, calibrate_set, scenario_index_set
from pss_drake.calibration.files import calibration_from_dict, calibration_to_dict
from pss_drake.diagrams import batch
from pss_drake.diagrams.batch import (
    RESULTS_FILE,
    TORN_FILE,
    Configuration,
    FolderLock,
    ResultsFolderError,
    append_row,
    read_rows,
    run_batch,
)
from pss_drake.diagrams.methods import METHODS
from pss_drake.events import Tracks
from pss_drake.omnivla import OmniVlaUnavailable, load_omnivla
from pss_drake.predictors import PredictionRequest, parse_answer
from pss_drake.predictors.base import ResponseRecord
from pss_drake.predictors.replay import ReplayPredictor
from pss_drake.scenarios.base import CaseError, SceneObject
from pss_drake.scenarios.registry import case_by_id, cases_from_text

PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
CEILING = PredictionRequest(3.0, "ceiling", (), Tracks(3.0), (PANEL,))


# ----------------------------------------------------------------------------- checkpoints


class Planted:
    """Unpickling this writes a file: what a crafted checkpoint would run."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _manifest(directory: Path, weights: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "omnivla.json").write_text(
        json.dumps({"variant": "edge", "weights": weights, "image_size": [48, 64]})
    )
    return directory


@pytest.mark.parametrize("name", ["model.pt", "model.pt2", "model.onnx"])
def test_a_pickled_checkpoint_is_refused_and_runs_nothing(tmp_path, name):
    marker = tmp_path / "code_ran"
    directory = _manifest(tmp_path / "ckpt", name)
    (directory / name).write_bytes(pickle.dumps(Planted(marker)))
    with pytest.raises(OmniVlaUnavailable, match="a Python pickle") as refused:
        load_omnivla(directory)
    assert "torch.onnx.export" in str(refused.value)
    assert not marker.exists(), "code from the checkpoint ran"


def test_a_torch_export_archive_is_refused_before_it_is_opened(tmp_path):
    torch = pytest.importorskip("torch")
    marker = tmp_path / "code_ran"
    directory = _manifest(tmp_path / "ckpt", "tiny.pt2")
    program = torch.export.export(torch.nn.Linear(4, 2), (torch.zeros(1, 4),))
    torch.export.save(program, str(directory / "tiny.pt2"))
    with pytest.raises(OmniVlaUnavailable, match="zip archive"):
        load_omnivla(directory)
    assert not marker.exists()


@pytest.mark.parametrize("weights", ["../outside.onnx", "/etc/hostname", "link.onnx"])
def test_checkpoint_files_must_lie_inside_its_folder(tmp_path, weights):
    (tmp_path / "outside.onnx").write_bytes(b"\x08\x07")
    directory = _manifest(tmp_path / "ckpt", weights)
    (directory / "link.onnx").symlink_to(tmp_path / "outside.onnx")
    with pytest.raises(OmniVlaUnavailable, match="outside the checkpoint directory"):
        load_omnivla(directory)


def test_a_vlm_checkpoint_with_only_pickled_weights_is_refused(tmp_path):
    from pss_drake.predictors.vlm import CheckpointError, VlmPredictor

    marker = tmp_path / "code_ran"
    directory = tmp_path / "vlm"
    directory.mkdir()
    (directory / "config.json").write_text("{}")
    (directory / "pytorch_model.bin").write_bytes(pickle.dumps(Planted(marker)))
    with pytest.raises(CheckpointError, match="no safetensors weights.*pytorch_model.bin"):
        VlmPredictor(directory)
    assert not marker.exists()


# ----------------------------------------------------------------------------- results files


def _fake_run(config: Configuration) -> dict:
    return {**batch._row_without_result(config), "safe": True, "error": None}


def test_a_torn_last_line_is_set_aside_and_its_configuration_reruns(tmp_path, monkeypatch):
    monkeypatch.setattr(batch, "run_configuration", _fake_run)
    case = case_by_id("stack_00")
    configs = batch.configurations([case], ["plain_cbf", "backup_cbf"], poses=2)
    first = _fake_run(configs[0])
    append_row(tmp_path, first)
    torn = json.dumps(_fake_run(configs[1]))[:37]
    with open(tmp_path / RESULTS_FILE, "a") as f:
        f.write(torn)  # a writer killed mid-row
    counts = run_batch(configs, tmp_path, progress=False)
    assert counts["skipped"] == 1 and counts["ran"] == 3
    lines = (tmp_path / RESULTS_FILE).read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line) for line in lines)
    assert json.loads(lines[0]) == json.loads(json.dumps(first, sort_keys=True))
    assert (tmp_path / TORN_FILE).read_text() == torn + "\n", "the fragment is kept, not lost"


def test_a_second_run_on_one_folder_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(batch, "run_configuration", _fake_run)
    configs = batch.configurations([case_by_id("stack_00")], ["plain_cbf"], poses=1)
    with FolderLock(tmp_path):
        with pytest.raises(
            ResultsFolderError, match=rf"in use by another run \(pid {os.getpid()}\)"
        ):
            run_batch(configs, tmp_path, progress=False)
    assert read_rows(tmp_path) == []
    assert run_batch(configs, tmp_path, progress=False)["ran"] == 1, "free again afterwards"


WORKER_SCRIPT = textwrap.dedent(
    """
    import dataclasses, sys
    from pss_drake.diagrams.batch import configurations, run_batch
    from pss_drake.scenarios.registry import case_by_id
    case = case_by_id("ceiling_00")
    configs = configurations([case], ["pss", "backup_cbf"], poses=5)
    run_batch(configs, sys.argv[1], workers=2, progress=False)
    """
)


def _children(pid: int) -> list[int]:
    from pss_drake.diagrams.bench_resume import _children

    return _children(pid)


def test_workers_end_with_a_killed_parent(tmp_path):
    from pss_drake.diagrams.bench_resume import _alive

    env = {**os.environ, "MUJOCO_GL": "egl"}
    parent = subprocess.Popen([sys.executable, "-c", WORKER_SCRIPT, str(tmp_path)], env=env)
    workers: list[int] = []
    deadline = time.monotonic() + 60.0
    while len(workers) < 2 and time.monotonic() < deadline:  # the pool is up
        time.sleep(0.5)
        workers = [w for w in _children(parent.pid) if "spawn" in _cmdline(w)]
    assert len(workers) == 2, "the run started its two workers"
    time.sleep(2.0)  # they are inside an episode now
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    gone = time.monotonic() + 10.0
    while any(_alive(w) for w in workers) and time.monotonic() < gone:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "a worker outlived the killed run"


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return ""


# ----------------------------------------------------------------------------- model answers


@pytest.mark.parametrize(
    "text",
    [
        "```json\n" + " " * 8_000,  # took 126 s with the backtracking fence pattern
        "```json" + " \n" * 30_000 + "x" + " \n" * 1_000 + "```",
        "```" + "\n" * 60_000,
        " " * 70_000,  # over the size limit
    ],
)
def test_a_pathological_answer_is_invalid_and_does_not_hang(text):
    """Parsed in a child process with a generous deadline: a hang, not a speed, is tested."""
    code = (
        "import sys\n"
        "from pss_drake.events import Tracks\n"
        "from pss_drake.predictors import PredictionRequest, parse_answer\n"
        "from pss_drake.scenarios.base import SceneObject\n"
        "panel = SceneObject('panel', 'panel', 0.62, shape='box', size=(1.16, 0.46, 0.076))\n"
        "request = PredictionRequest(3.0, 'ceiling', (), Tracks(3.0), (panel,))\n"
        "p = parse_answer(request, sys.stdin.read(), source='vlm')\n"
        "print(p.valid, p.reason[:60])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], input=text, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("False ")


@pytest.mark.parametrize(
    "number, reason",
    [("9" * 400, "more than 18 digits"), ("1" + "0" * 400 + ".5", "overflows")],
)
def test_huge_numbers_are_invalid_answers_not_exceptions(number, reason):
    text = (
        '{"id": "panel", "attachment_state": "loose", "evolution": "free_fall",'
        f' "release_interval_s": [{number}, 2.0]}}'
    )
    prediction = parse_answer(CEILING, text, source="vlm")
    assert not prediction.valid and reason in prediction.reason
    replay = ReplayPredictor([ResponseRecord(3.0, "ceiling", ("{}", text))])  # two steps
    replayed = replay.predict(CEILING)  # promises never to raise
    assert not replayed.valid and reason in replayed.reason


def test_an_answer_over_the_time_limit_is_invalid_and_counted():
    from pydrake.systems.analysis import Simulator

    from pss_drake.systems.predictor import EventPredictor

    class Slow:
        name = "slow"

        def predict(self, request):
            time.sleep(0.05)
            from pss_drake.events import EventPrediction

            return EventPrediction(request.t_k, (), source="slow")

    system = EventPredictor(
        predictor=Slow(), scenario="ceiling", inventory=(), first_request=0.0, time_limit=0.01
    )
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.GetInputPort("tracks").FixValue(context, Tracks(0.0))
    simulator.AdvanceTo(0.01)  # the request at t = 0
    memory = system.memory(context)
    assert memory.requests == 1 and memory.overtime == 1 and memory.accepted == 0
    assert "over its 0.01 s limit" in memory.last_reason


# ----------------------------------------------------------------------------- calibration


def _ceiling_calibration_of_a_lamp():
    """A ceiling calibration whose one object is a "lamp", not the scene's "panel"."""
    from pss_drake.calibration import IndexSet

    index = scenario_index_set("ceiling")
    lamp = tuple(k.replace("panel@", "lamp@") for k in index.object_ids)
    other = IndexSet(lamp, index.observation_times, index.future_times, index.horizon)
    errors = np.full((5, *other.shape), 0.1)
    return calibrate_set({"ceiling": errors}, {"ceiling": errors[:0]}, {"ceiling": other})


def test_a_calibration_of_other_objects_is_refused_before_the_episode(tmp_path, capsys):
    from pss_drake.calibration import save_calibration
    from pss_drake.diagrams.cli import main as cli
    from pss_drake.diagrams.episode import build_episode

    mismatched = _ceiling_calibration_of_a_lamp()
    spec = METHODS["pss"].with_calibration(mismatched)
    with pytest.raises(CalibrationError, match=r"no sigma rows for objects \['panel'\]"):
        build_episode(case_by_id("ceiling_00"), spec)
    # In a batch the episode is an error row that says why.
    counts = run_batch(
        [Configuration(case_by_id("ceiling_00"), 0, spec)], tmp_path / "a", progress=False
    )
    (row,) = read_rows(tmp_path / "a")
    assert counts["errors"] == 1 and "no sigma rows for objects ['panel']" in row["error"]
    # From the command line the run stops before any episode.
    path = save_calibration(tmp_path / "lamp.json", mismatched)
    argv = ["benchmark", "--methods", "pss", "--cases", "ceiling_00", "--poses", "1"]
    assert cli([*argv, "--calibration", str(path), "--out", str(tmp_path / "b")]) == 2
    assert "no sigma rows for objects ['panel']" in capsys.readouterr().err
    assert not (tmp_path / "b" / RESULTS_FILE).exists()


def test_calibration_settings_must_be_an_object():
    from pss_drake.calibration import shipped_calibration

    raw = calibration_to_dict(shipped_calibration())
    raw["settings"] = ["not", "an", "object"]
    with pytest.raises(CalibrationError, match="settings must be an object, got list"):
        calibration_from_dict(raw, "edited.json")


# ----------------------------------------------------------------------------- cases files


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda text: text[: len(text) // 2], "not valid JSON"),
        (lambda text: text.replace('"horizon": 20.0', '"horizon": "20"', 1), "horizon must be"),
        (
            lambda text: text.replace('"seed": 20261213', '"seed": true', 1),
            "seed must be a whole number",
        ),
        (lambda text: text.replace('"ceiling_01"', '"ceiling_00"', 1), "more than once"),
        (lambda text: json.dumps({"cases": {}}), "a list of cases"),
    ],
)
def test_a_bad_cases_file_is_a_clear_error(edit, message):
    from importlib.resources import files

    text = files("pss_drake.models").joinpath("cases.json").read_text()
    with pytest.raises(CaseError, match=message):
        cases_from_text(edit(text), "cases.json")
