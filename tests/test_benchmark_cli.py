"""``pss-drake benchmark``: the committed cases, or fresh ones from another seed."""

import argparse
import json

import pytest

from pss_drake.diagrams import batch, benchmark_cli
from pss_drake.diagrams.batch import RESULTS_FILE
from pss_drake.scenarios import registry


def _args(tmp_path, *argv):
    parser = argparse.ArgumentParser()
    benchmark_cli.add_arguments(parser)
    return parser.parse_args(["--out", str(tmp_path), *argv])


def test_default_cases_are_the_committed_ones():
    cases = benchmark_cli.benchmark_cases(None)
    assert [c.case_id for c in cases] == [c.case_id for c in registry.load_cases()]
    assert {c.seed for c in cases} == {registry.CASE_SEED + k for k in range(3)}


def test_fresh_cases_come_from_the_seed(monkeypatch):
    calls = []
    monkeypatch.setattr(benchmark_cli, "generate_all", lambda seed: calls.append(seed) or [])
    assert benchmark_cli.benchmark_cases(5000) == []
    assert calls == [5000]


@pytest.mark.parametrize(
    "seed, fragment",
    [
        (100, "calibration"),
        (98, "calibration"),  # dominoes would use 100
        (199, "calibration"),
        (1, "prior"),
        (-1, "prior"),  # stack 0, dominoes 1
    ],
)
def test_seeds_whose_cases_are_not_fresh_are_refused(seed, fragment):
    assert any(fragment in c for c in benchmark_cli.fresh_seed_conflicts(seed))
    with pytest.raises(SystemExit, match=f"--case-seed {seed}"):
        benchmark_cli.benchmark_cases(seed)


@pytest.mark.parametrize("seed", [4, 97, 200, 2027, registry.CASE_SEED])
def test_other_seeds_are_fresh(seed):
    assert benchmark_cli.fresh_seed_conflicts(seed) == []


def test_a_folder_of_other_seeds_cases_is_not_resumed(tmp_path, monkeypatch):
    row = {"case_id": "stack_00_p0", "method": "pss", "seed": 5001, "error": None}
    (tmp_path / RESULTS_FILE).write_text(json.dumps(row) + "\n")
    ran = []
    monkeypatch.setattr(batch, "run_configuration", lambda config: ran.append(config))
    with pytest.raises(SystemExit, match=r"seed\(s\) \[5001\].*another --out"):
        benchmark_cli.main(_args(tmp_path, "--methods", "pss", "--cases", "stack_00"))
    assert not ran
    assert (tmp_path / RESULTS_FILE).read_text() == json.dumps(row) + "\n"


# ----------------------------------------------------------------------------- --calibration


def _shipped_copy(tmp_path):
    from importlib.resources import files

    path = tmp_path / "mine.json"
    path.write_bytes(files("pss_drake.models").joinpath("calibration.json").read_bytes())
    return path


def _fake_episodes(monkeypatch):
    """Record what each episode was built with instead of simulating it."""
    from pss_drake.diagrams import episode, methods

    built = []

    def build(case, method, *, pose_index=0, meshcat=None, calibration=None):
        built.append((case.case_id, method, calibration))
        return (case, method, pose_index)

    def run(ep):
        case, method, pose = ep
        return {
            "case_id": f"{case.case_id}_p{pose}",
            "method": method,
            "seed": case.seed,
            "safe": True,
            "error": None,
        }

    monkeypatch.setattr(methods, "build_method_episode", build)
    monkeypatch.setattr(episode, "run_episode", run)
    return built


def test_a_calibration_file_goes_to_pss_only_and_its_rows_say_which(tmp_path, monkeypatch):
    from pss_drake.diagrams.methods import calibration_label

    built = _fake_episodes(monkeypatch)
    mine = _shipped_copy(tmp_path)
    out = tmp_path / "out"
    args = ["--methods", "pss", "backup_cbf", "--cases", "stack_00", "--poses", "1"]
    assert benchmark_cli.main(_args(out, *args, "--calibration", str(mine))) == 0
    assert sorted(built) == [("stack_00", "backup_cbf", None), ("stack_00", "pss", str(mine))]
    rows = {r["method"]: r for r in batch.read_rows(out)}
    assert rows["pss"]["calibration"] == calibration_label(mine)
    assert rows["pss"]["calibration"].startswith(f"{mine}@")
    assert "calibration" not in rows["backup_cbf"]
    # Resuming the folder with the shipped calibration would mix two calibrations' rows.
    with pytest.raises(SystemExit, match="another calibration"):
        benchmark_cli.main(_args(out, *args))
    assert len(batch.read_rows(out)) == 2


def test_the_shipped_label_names_the_package_file():
    from pss_drake.diagrams.methods import SHIPPED, calibration_label

    label = calibration_label(None)
    assert label.startswith(f"{SHIPPED}@") and len(label.split("@")[1]) == 12


def test_a_bad_calibration_file_stops_the_run_before_any_episode(tmp_path, monkeypatch):
    from pss_drake.conformal import CalibrationError

    built = _fake_episodes(monkeypatch)
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "pss-drake-calibration", "version": 6')
    args = ["--methods", "pss", "--cases", "stack_00", "--poses", "1", "--calibration"]
    with pytest.raises(CalibrationError, match="not valid JSON"):
        benchmark_cli.main(_args(tmp_path / "out", *args, str(bad)))
    with pytest.raises(CalibrationError, match="no calibration file"):
        benchmark_cli.main(_args(tmp_path / "out", *args, str(tmp_path / "missing.json")))
    with pytest.raises(SystemExit, match="none of"):
        benchmark_cli.main(
            _args(tmp_path / "out", "--methods", "backup_cbf", "--calibration", str(bad))
        )
    assert built == []


def test_a_calibration_reaches_the_pss_occupancy_and_no_other_method(tmp_path):
    from pss_drake.conformal import load_calibration
    from pss_drake.diagrams.methods import build_method_episode
    from pss_drake.systems.conformal import ConformalOccupancy

    case = registry.case_by_id("stack_00")
    mine = _shipped_copy(tmp_path)
    for calibration in (mine, load_calibration(mine)):
        episode = build_method_episode(case, "pss", calibration=calibration)
        (occupancy,) = [
            s for s in episode.diagram.GetSystems() if isinstance(s, ConformalOccupancy)
        ]
        assert occupancy.calibration.q_hat == load_calibration(mine).part("stack").q_hat
    with pytest.raises(ValueError, match=r"uses no conformal calibration \(these do: pss\)"):
        build_method_episode(case, "pss_no_conformal", calibration=mine)


def test_episode_refuses_a_calibration_for_a_method_without_one(tmp_path):
    from pss_drake.diagrams.cli import main as cli

    with pytest.raises(SystemExit, match="'backup_cbf' uses no conformal calibration"):
        cli(
            [
                "episode",
                "stack_00",
                "--method",
                "backup_cbf",
                "--calibration",
                str(_shipped_copy(tmp_path)),
            ]
        )
