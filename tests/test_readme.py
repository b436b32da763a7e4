"""The README is a user's page: its quick start runs as written, it stays short, and it names
no path of a development machine."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
WORD_LIMIT = 1500
TEXT = (".py", ".md", ".ipynb", ".toml", ".json", ".cfg", ".txt", ".xml")


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_quick_start_runs_as_written(capsys):
    (quick_start,) = _python_blocks(README)
    assert len([line for line in quick_start.splitlines() if line.strip()]) <= 10
    exec(compile(quick_start, "README.md", "exec"), {})
    safe, goal, clearance = capsys.readouterr().out.split()
    assert safe in ("True", "False") and goal in ("True", "False")
    float(clearance)


def test_the_readme_is_short():
    words = len(re.findall(r"\S+", README))
    assert words <= WORD_LIMIT, f"README has {words} words"


def test_no_development_machine_paths_in_the_repository():
    pattern = re.compile(r"(?<![\w.])/(work|tmp|root|home)/")
    offenders = []
    for path in REPO.rglob("*"):
        if any(p in path.parts for p in (".git", ".venv", "build", "out", "__pycache__")):
            continue
        if path.suffix not in TEXT and path.name != "Makefile":
            continue
        if path.name == "test_readme.py":
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if pattern.search(line):
                offenders.append(f"{path.relative_to(REPO)}:{number}")
    assert offenders == []
