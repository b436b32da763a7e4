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
