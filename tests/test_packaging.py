"""The wheel: every subpackage and the package data ship, and an installed (not editable) copy
runs from outside the repository."""

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["-w", str(out), str(REPO)],
        check=True,
        capture_output=True,
    )
    (path,) = out.glob("pss_drake-*.whl")
    return path


def _modules(wheel: Path) -> list[str]:
    """Every module of the wheel but ``__main__`` ones (importing those runs the program)."""
    names = zipfile.ZipFile(wheel).namelist()
    return sorted(
        n.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
        for n in names
        if n.endswith(".py") and not n.endswith("__main__.py")
    )


def test_the_wheel_holds_every_folder_and_subpackage(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for package in (REPO / "pss_drake", REPO / "systems", REPO / "diagrams", REPO / "models"):
        prefix = "pss_drake" if package.name == "pss_drake" else f"pss_drake/{package.name}"
        for init in package.rglob("__init__.py"):
            inside = init.relative_to(package).as_posix()
            assert f"{prefix}/{inside}" in names, f"{init} is not in the wheel"
    for data in ("assets.json", "calibration.json", "cases.json", "flat_ground.xml"):
        assert f"pss_drake/models/{data}" in names
    assert not any(n.startswith(("systems/", "diagrams/", "tests/", "models/")) for n in names)
    modules = _modules(wheel)
    assert "pss_drake.calibration.trajectories" in modules
    assert "pss_drake.diagrams.cli.benchmark" in modules
    assert "pss_drake.predictors.world_model" in modules and "pss_drake.scenarios.stack" in modules


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Path:
    """A fresh virtual environment with the wheel installed (not editable). Its dependencies
    are the test environment's, reached through a path entry that does not run that
    environment's .pth files, so the editable install of this checkout is not visible."""
    env = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True)
    python = env / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    deps = sysconfig.get_paths()["purelib"]
    (Path(site) / "test_dependencies.pth").write_text(deps + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q"]
        + ["--no-index", str(wheel)],
        check=True,
        capture_output=True,
    )
    return env


def _run(env: Path, *argv: str, cwd: Path) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MUJOCO_GL")}
    return subprocess.run(
        list(argv), cwd=cwd, env=environ, capture_output=True, text=True, timeout=600
    )


def test_the_installed_command_runs_outside_the_repository(installed, tmp_path):
    script = installed / "bin" / "pss-drake"
    help_ = _run(installed, str(script), "--help", cwd=tmp_path)
    assert help_.returncode == 0, help_.stderr
    for command in ("benchmark", "calibrate", "episode", "cases", "summarize"):
        assert command in help_.stdout
    cases = _run(installed, str(script), "cases", cwd=tmp_path)
    assert cases.returncode == 0, cases.stderr
    assert "ceiling_00" in cases.stdout and "dominoes_09" in cases.stdout
    version = _run(installed, str(script), "--version", cwd=tmp_path)
    assert version.stdout.strip().startswith("pss-drake ")


def test_every_module_imports_from_the_installed_copy_without_side_effects(
    installed, wheel, tmp_path
):
    modules = _modules(wheel)
    code = (
        "import importlib, os, sys\n"
        "before = dict(os.environ)\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "import pss_drake\n"
        "print(pss_drake.__file__)\n"
        "print(dict(os.environ) == before)\n"
    )
    result = _run(installed, str(installed / "bin" / "python"), "-c", code, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    path, unchanged = result.stdout.split()
    assert Path(path).is_relative_to(installed), "imported from the installed copy"
    assert unchanged == "True", "importing pss_drake changed os.environ"
