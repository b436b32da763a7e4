"""``pss-drake benchmark``: the committed cases or fresh ones, methods by name, a calibration
for the methods that have one."""

import json

import pytest

from pss_drake.calibration import CalibrationError, calibration_label, load_calibration
from pss_drake.diagrams import batch
from pss_drake.diagrams.batch import RESULTS_FILE, benchmark_cases, fresh_seed_conflicts
from pss_drake.diagrams.cli import main as cli
from pss_drake.diagrams.methods import METHODS, SHIPPED
from pss_drake.scenarios import registry


def test_default_cases_are_the_committed_ones():
    cases = benchmark_cases(None)
    assert [c.case_id for c in cases] == [c.case_id for c in registry.load_cases()]
    assert {c.seed for c in cases} == {registry.CASE_SEED + k for k in range(3)}


def test_fresh_cases_come_from_the_seed():
    cases = benchmark_cases(5000)
    assert len(cases) == 30
    assert {c.seed for c in cases} == {5000, 5001, 5002}


@pytest.mark.parametrize(
    "seed, fragment",
    [
        (100, "calibration"),
        (98, "calibration"),  # dominoes would use 100
        (199, "calibration"),
        (1, "prior"),
        (0, "prior"),  # stack 1, dominoes 2
    ],
)
def test_seeds_whose_cases_are_not_fresh_are_refused(seed, fragment, capsys):
    assert any(fragment in c for c in fresh_seed_conflicts(seed))
    with pytest.raises(ValueError, match=f"case seed {seed}"):
        benchmark_cases(seed)
    assert cli(["benchmark", "--case-seed", str(seed), "--out", "unused"]) == 2
    assert f"case seed {seed}" in capsys.readouterr().err


@pytest.mark.parametrize("seed", [4, 97, 200, 2027, registry.CASE_SEED])
def test_other_seeds_are_fresh(seed):
    assert fresh_seed_conflicts(seed) == []


def _never_run(monkeypatch):
    ran = []
    monkeypatch.setattr(batch, "run_configuration", lambda config: ran.append(config))
    return ran


def test_a_folder_of_other_seeds_cases_is_not_resumed(tmp_path, monkeypatch, capsys):
    row = {"case_id": "stack_00_p0", "method": "pss", "seed": 5001, "error": None}
    (tmp_path / RESULTS_FILE).write_text(json.dumps(row) + "\n")
    ran = _never_run(monkeypatch)
    argv = ["benchmark", "--methods", "pss", "--cases", "stack_00", "--out", str(tmp_path)]
    assert cli(argv) == 2
    err = capsys.readouterr().err
    assert "seed(s) [5001]" in err and "another --out" in err and len(err.splitlines()) == 1
    assert not ran
    assert (tmp_path / RESULTS_FILE).read_text() == json.dumps(row) + "\n"


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--workers", "0"], "--workers: must be at least 1"),
        (["--workers", "-1"], "--workers: must be at least 1"),
        (["--executor", "ray", "--workers", "0"], "--workers: must be at least 1"),
        (["--poses", "0"], "--poses: must be at least 1"),
        (["--poses", "9"], "--poses: a case has 5 pose variations"),
        (["--cases", "stack_99"], "unknown cases ['stack_99']; known: ceiling, stack"),
        (["--methods", "psss"], "invalid choice: 'psss'"),
    ],
)
def test_bad_arguments_are_one_line_errors_before_any_episode(
    argv, fragment, tmp_path, monkeypatch, capsys
):
    ran = _never_run(monkeypatch)
    assert cli(["benchmark", "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1
    assert not ran


def test_an_unwritable_out_folder_is_refused_before_any_episode(tmp_path, monkeypatch, capsys):
    ran = _never_run(monkeypatch)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert cli(["benchmark", "--cases", "stack_00", "--out", str(blocker / "out")]) == 2
    assert "cannot write to" in capsys.readouterr().err
    assert not ran


# ----------------------------------------------------------------------------- --calibration


def _shipped_copy(tmp_path):
    from importlib.resources import files

    path = tmp_path / "mine.json"
    path.write_bytes(files("pss_drake.models").joinpath("calibration.json").read_bytes())
    return path


def _fake_episodes(monkeypatch):
    """Record what each episode was built with instead of simulating it."""
    from pss_drake.diagrams import episode

    built = []

    def build(case, spec, *, pose_index=0, meshcat=None, policy=None):
        built.append((case.case_id, spec.name, getattr(spec.occupancy, "calibration", None)))
        return (case, spec, pose_index)

    def run(ep):
        case, spec, pose = ep
        row = {
            "case_id": f"{case.case_id}_p{pose}",
            "method": spec.name,
            "seed": case.seed,
            "safe": True,
            "error": None,
        }
        label = spec.calibration_label()
        return row if label is None else {**row, "calibration": label}

    monkeypatch.setattr(episode, "build_episode", build)
    monkeypatch.setattr(episode, "run_episode", run)
    return built


def test_a_calibration_file_goes_to_pss_only_and_its_rows_say_which(tmp_path, monkeypatch, capsys):
    built = _fake_episodes(monkeypatch)
    mine = _shipped_copy(tmp_path)
    out = tmp_path / "out"
    argv = ["benchmark", "--methods", "pss", "backup_cbf", "--cases", "stack_00", "--poses", "1"]
    argv += ["--out", str(out)]
    assert cli([*argv, "--calibration", str(mine)]) == 0
    assert sorted(built) == [("stack_00", "backup_cbf", None), ("stack_00", "pss", str(mine))]
    rows = {r["method"]: r for r in batch.read_rows(out)}
    assert rows["pss"]["calibration"] == calibration_label(mine)
    assert rows["pss"]["calibration"].startswith(f"{mine}@")
    assert "calibration" not in rows["backup_cbf"]
    # Resuming the folder with the shipped calibration would mix two calibrations' rows.
    capsys.readouterr()
    assert cli(argv) == 2
    assert "another calibration" in capsys.readouterr().err
    assert len(batch.read_rows(out)) == 2


def test_the_shipped_label_names_the_package_file():
    label = calibration_label(None)
    assert label.startswith(f"{SHIPPED}@") and len(label.split("@")[1]) == 12
    assert METHODS["pss"].calibration_label() == label
    assert METHODS["backup_cbf"].calibration_label() is None


def test_a_bad_calibration_file_stops_the_run_before_any_episode(tmp_path, monkeypatch, capsys):
    built = _fake_episodes(monkeypatch)
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "pss-drake-calibration", "version": 6')
    argv = ["benchmark", "--methods", "pss", "--cases", "stack_00", "--poses", "1"]
    argv += ["--out", str(tmp_path / "out"), "--calibration"]
    assert cli([*argv, str(bad)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert cli([*argv, str(tmp_path / "missing.json")]) == 2
    assert "no calibration file" in capsys.readouterr().err
    argv = ["benchmark", "--methods", "backup_cbf", "--out", str(tmp_path / "out")]
    assert cli([*argv, "--calibration", str(bad)]) == 2
    assert "none of ['backup_cbf'] uses one (pss do)" in capsys.readouterr().err
    assert built == []
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(bad)


def test_a_calibration_reaches_the_pss_occupancy_and_no_other_method(tmp_path):
    from pss_drake.diagrams.episode import build_episode

    case = registry.case_by_id("stack_00")
    mine = _shipped_copy(tmp_path)
    for calibration in (mine, load_calibration(mine)):
        episode = build_episode(case, METHODS["pss"].with_calibration(calibration))
        occupancy = episode.parts.perception.occupancy
        assert occupancy.calibration.q_hat == load_calibration(mine).part("stack").q_hat
    with pytest.raises(ValueError, match="'pss_no_conformal' uses no conformal calibration"):
        METHODS["pss_no_conformal"].with_calibration(mine)


def test_episode_refuses_a_calibration_for_a_method_without_one(tmp_path, capsys):
    argv = ["episode", "stack_00", "--method", "backup_cbf"]
    assert cli([*argv, "--calibration", str(_shipped_copy(tmp_path))]) == 2
    assert "method backup_cbf uses no conformal calibration" in capsys.readouterr().err


def test_a_declared_latency_reaches_the_pss_methods_only():
    from pss_drake.diagrams.cli.benchmark import with_latency

    specs = with_latency([METHODS["pss"], METHODS["backup_cbf"], METHODS["pss_no_conformal"]], 1.5)
    assert [s.occupancy.latency for s in specs if hasattr(s.occupancy, "latency")] == [1.5, 1.5]
    assert specs[1] is METHODS["backup_cbf"]
    assert METHODS["pss"].occupancy.latency != 1.5, "the registry is left as it is"


def test_a_folder_of_rows_of_another_latency_is_refused(tmp_path, monkeypatch, capsys):
    ran = _never_run(monkeypatch)
    row = {"case_id": "stack_00_p0", "base_case": "stack_00", "method": "pss", "latency": 1.5}
    (tmp_path / RESULTS_FILE).write_text(json.dumps({**row, "error": None}) + "\n")
    argv = ["benchmark", "--methods", "pss", "--cases", "stack_00", "--poses", "1"]
    assert cli([*argv, "--latency", "0.5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "another latency (pss rows with latency 1.5 s, this run's 0.5 s)" in err
    assert not ran


@pytest.mark.parametrize("value", ["-1", "inf", "nan"])
def test_a_latency_must_be_a_finite_non_negative_time(value, tmp_path, capsys):
    argv = ["benchmark", "--methods", "pss", "--latency", value, "--out", str(tmp_path)]
    assert cli(argv) == 2
    assert "--latency: must be a finite number >= 0" in capsys.readouterr().err


def test_a_latency_needs_a_method_that_asks_a_predictor(tmp_path, capsys):
    argv = ["benchmark", "--methods", "backup_cbf", "--latency", "1", "--out", str(tmp_path)]
    assert cli(argv) == 2
    assert "none of the methods asks a predictor" in capsys.readouterr().err
