"""The commands a hint prints (fleet/run/hints.py), as the README's quick start leaves the shell:
the project installed into ``.venv`` from its folder, the venv not activated (``fleet`` not on
PATH). Each case runs a fresh interpreter with the working folder, PATH and ``sys.argv[0]`` it
names, and checks the printed command against where the programs are on disk. Pasting the
commands into a real clean clone is the check of docs/outputs.md ("Next steps")."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the test venv's bin: its fleet and pip scripts
SYSTEM_PATH = "/usr/bin:/bin"


def hint(expr: str, *, cwd: Path, path: str, argv0: str | None = None) -> str:
    code = ("import sys\n" + (f"sys.argv[0] = {argv0!r}\n" if argv0 is not None else "")
            + f"from fleet.run import hints\nprint({expr})")
    res = subprocess.run([sys.executable, "-c", code], cwd=cwd, env={**os.environ, "PATH": path},
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


@pytest.fixture(scope="module")
def fleet_script() -> Path:
    script = BIN / "fleet"
    if not script.is_file():
        pytest.skip("the test interpreter has no fleet script beside it (not a venv with the project installed)")
    return script


def test_fleet_is_the_program_that_runs_unless_path_finds_it(fleet_script: Path, tmp_path: Path) -> None:
    typed = os.path.relpath(fleet_script, ROOT)  # .venv/bin/fleet, as the quick start types it
    assert hint("hints.fleet_command()", cwd=ROOT, path=SYSTEM_PATH, argv0=typed) == typed
    assert hint("hints.fleet_command()", cwd=ROOT, path=f"{BIN}:{SYSTEM_PATH}", argv0=typed) == "fleet"
    # run as a module or from Python: the script beside the interpreter, as a path from here
    assert hint("hints.fleet_command()", cwd=tmp_path, path=SYSTEM_PATH) == str(fleet_script)
    assert hint("hints.fleet_command()", cwd=ROOT, path=SYSTEM_PATH) == typed
    assert hint("hints.fleet_command()", cwd=ROOT, path=f"{BIN}:{SYSTEM_PATH}") == "fleet"
    # another fleet first on PATH is not this one
    other = tmp_path / "bin"
    other.mkdir()
    (other / "fleet").write_text("#!/bin/sh\n")
    (other / "fleet").chmod(0o755)
    assert hint("hints.fleet_command()", cwd=ROOT, path=f"{other}:{BIN}", argv0=typed) == typed


def test_an_extra_is_installed_from_the_folder_the_project_came_from(tmp_path: Path) -> None:
    """This venv holds the project installed from ROOT: the hint names that folder ('.' from
    inside it) with the extra, and the pip beside the interpreter; both exist and the extra is
    one the folder's pyproject.toml declares."""
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for cwd in (ROOT, tmp_path):
        words = shlex.split(hint("hints.install_hint('report')", cwd=cwd, path=SYSTEM_PATH))
        assert words[1] == "install", words
        pip = Path(cwd, words[0])
        assert pip.is_file() and os.access(pip, os.X_OK) and pip.parent == BIN, words
        spec = words[-1]
        folder, _, extra = spec.removesuffix("]").partition("[")
        assert extra == "report" and "report" in extras
        assert Path(cwd, folder).resolve() == ROOT, words
        if cwd == ROOT:
            assert folder == "."
    # and pip, once on PATH, is called by its name
    assert hint("hints.install_hint('api')", cwd=ROOT, path=f"{BIN}:{SYSTEM_PATH}").startswith("pip install ")
