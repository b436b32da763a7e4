"""The committed base cases, and the cases / episode commands."""

import json

from pss_drake.diagrams.cli import main as cli
from pss_drake.scenarios import registry


def test_committed_cases_are_the_seeded_generator_output():
    committed = registry.load_cases()
    assert len(committed) == 30
    for name in registry.SCENARIOS:
        mine = [c for c in committed if c.scenario == name]
        assert len(mine) == 10 and sum(not c.hazardous for c in mine) == 2
    regenerated = registry.generate_all()
    assert [c.to_json() for c in regenerated] == [c.to_json() for c in committed]


def test_cases_command_lists_and_probes(capsys):
    assert cli(["cases", "--probe", "stack_00", "stack_01"]) == 0
    out = capsys.readouterr().out
    assert out.count("stack_0") >= 4 and "ceiling_09" in out
    probe_lines = out.split("inventory")[1].splitlines()
    assert any(line.startswith("stack_00") and "never" not in line for line in probe_lines)
    assert any(line.startswith("stack_01") and "never" in line for line in probe_lines)
    assert "ball: 0.15" in out


def test_episode_command_prints_a_row_and_writes_a_replay(tmp_path, capsys):
    html = tmp_path / "episode.html"
    assert (
        cli(
            [
                "episode",
                "dominoes_00",
                "--method",
                "plain_cbf",
                "--horizon",
                "1.5",
                "--meshcat-html",
                str(html),
                "--json",
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    row = json.loads(captured.out)  # only the row on stdout
    assert "Meshcat replay" in captured.err
    assert row["case_id"] == "dominoes_00_p0" and row["method"] == "plain_cbf"
    assert row["sim_time"] == 1.5 and row["error"] is None
    assert "set_animation" in html.read_text()
