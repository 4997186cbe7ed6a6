"""Packaging: the version everywhere it is shown, `python -m sc3jax`, and (slow) the wheel
built, installed into a fresh virtual environment and run from outside the repository."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from importlib import metadata
from pathlib import Path

import jax
import pytest

import sc3jax
from sc3jax import cli

REPO = Path(__file__).resolve().parents[1]


def test_version_is_the_installed_distributions():
    assert sc3jax.__version__ == metadata.version("sc3jax")
    assert sc3jax.__version__ != "0+unknown"


def test_version_flag_prints_sc3jax_and_jax_versions(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == (
        f"sc3jax {sc3jax.__version__} (jax {jax.__version__})"
    )


def test_python_dash_m_runs_the_command_line():
    done = subprocess.run([sys.executable, "-m", "sc3jax", "--version"], capture_output=True,
                          text=True, timeout=120, cwd=REPO)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"sc3jax {sc3jax.__version__}")


def test_distribution_metadata_names_the_licence():
    meta = metadata.metadata("sc3jax")
    assert meta["License-Expression"] == "MIT"
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    assert (REPO / "sc3jax" / "py.typed").exists()


def _fresh_venv_with_wheel(tmp_path: Path) -> Path:
    """A new venv holding only the built wheel; the dependencies are this interpreter's
    site-packages, reached through a .pth file (not its sc3jax: the venv's own comes
    first on sys.path, and an editable install's hooks in that directory do not run)."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels),
                    str(REPO)], check=True, timeout=600)  # fmt: skip
    (wheel,) = wheels.glob("sc3jax-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "sc3jax/py.typed" in names and "sc3jax/__main__.py" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert not any(n.startswith(("tests/", "experiments/")) for n in names)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                   check=True, timeout=600)  # fmt: skip
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], check=True, capture_output=True, text=True)  # fmt: skip
    deps = sysconfig.get_paths()["purelib"]
    (Path(site.stdout.strip()) / "sc3jax_test_deps.pth").write_text(deps + "\n")
    return venv


@pytest.mark.slow
def test_wheel_installs_into_a_fresh_venv_and_evaluates(tmp_path):
    venv = _fresh_venv_with_wheel(tmp_path)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    where = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import sc3jax; print(sc3jax.__file__, sc3jax.__version__)"],
                           cwd=outside, capture_output=True, text=True, check=True)  # fmt: skip
    path, version = where.stdout.split()
    assert Path(path).is_relative_to(venv) and version == sc3jax.__version__
    done = subprocess.run([str(venv / "bin" / "sc3jax"), "evaluate", "--episodes", "10",
                           "--schemes", "equal", "greedy", "--out", "result.json"],
                          cwd=outside, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "greedy" in done.stdout and "equal" in done.stdout
    assert (outside / "result.json").exists()
