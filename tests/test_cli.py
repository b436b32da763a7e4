"""What a user of ``pss-drake`` runs into: one-line refusals with exit status 2, ``--json`` with
nothing but JSON on stdout, ``--version``, and a ``--help`` that imports no simulator."""

import json
import subprocess
import sys

import pytest

from pss_drake import __version__
from pss_drake.diagrams.cli import COMMANDS, main


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"pss-drake {__version__}"
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_help_imports_neither_the_simulator_nor_scipy():
    code = (
        "import sys\n"
        "from pss_drake.diagrams.cli import build_parser\n"
        "build_parser(['--help'])\n"
        "heavy = ('pydrake', 'mujoco', 'scipy', 'numpy', 'torch')\n"
        "print([m for m in heavy if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["episode", "stack_99"], "unknown case 'stack_99'; known: ceiling_00"),
        (["episode", "stack_00", "--pose", "7"], "--pose: must be 0 to 4, got 7"),
        (["episode", "stack_00", "--horizon", "nan"], "--horizon: must be a finite number above 0"),
        (["episode", "stack_00", "--horizon", "-1"], "--horizon: must be a finite number above 0"),
        (["episode", "stack_00", "--method", "magic"], "invalid choice: 'magic'"),
        (["demo", "--case", "stack_00"], "the demo shows a ceiling-fixture case"),
        (["plot", "missing.parquet"], "no trace file missing.parquet"),
        (["summarize", "no_such_folder"], "no results folder no_such_folder"),
        (["calibrate", "--workers", "0"], "--workers: must be at least 1"),
        (["calibrate", "--delta", "1.5"], "--delta: must lie strictly between 0 and 1"),
        (["calibrate", "--calibration", "missing.json", "--coverage"], "no calibration file"),
        (["bench", "filter", "--ticks", "5"], "--ticks must be at least 10"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_command_lines_are_one_line_refusals(argv, fragment, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert fragment in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def test_json_means_only_json_on_stdout(capsys):
    assert main(["cases", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 30 and rows[0]["case"] == "ceiling_00"
    assert {"scenario", "hazardous", "robot_speed", "horizon"} <= set(rows[0])


def test_an_episode_row_as_json(capsys):
    argv = ["episode", "stack_00", "--method", "backup_cbf", "--horizon", "0.2", "--json"]
    assert main(argv) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["case_id"] == "stack_00_p0" and row["method"] == "backup_cbf"
    assert row["sim_time"] == pytest.approx(0.2) and row["error"] is None


def test_bench_startup_prints_its_figures(capsys):
    assert main(["bench", "startup", "--repeat", "2", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["repeat"] == 2 and "--help" in figures["command"]
    assert figures["help_median_s"] > 0 and figures["import_numpy_median_s"] > 0
    assert figures["ratio_median"] == pytest.approx(
        figures["help_median_s"] / figures["import_numpy_median_s"]
    )


def test_a_broken_cases_file_is_a_one_line_refusal(monkeypatch, capsys):
    from pss_drake.scenarios import registry
    from pss_drake.scenarios.base import CaseError

    def broken():
        raise CaseError("pss_drake.models/cases.json: not valid JSON (Expecting value)")

    monkeypatch.setattr(registry, "load_cases", broken)
    assert main(["cases"]) == 2
    err = capsys.readouterr().err
    assert "cases.json: not valid JSON" in err and len(err.strip().splitlines()) == 1


def test_rescoring_a_folder_made_before_truth_was_kept_is_a_one_line_refusal(capsys, tmp_path):
    import numpy as np

    from pss_drake.calibration.index_set import object_index_set
    from pss_drake.calibration.trajectories import save_trajectory

    layout = object_index_set("ceiling")
    meta = {"index": 0, "scenario": "ceiling", "first_hazard_contact_time": None}
    save_trajectory(tmp_path, np.zeros(layout.shape), meta, np.zeros(layout.shape[:2]), "[]")
    assert main(["calibrate", "--dir", str(tmp_path), "--rescore", "--json"]) == 2
    err = capsys.readouterr().err
    assert "did not record its answers and truth" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
