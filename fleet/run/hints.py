"""What to type next: the ``fleet`` and ``pip`` commands a hint prints, spelled so that they work
when pasted as printed.

Where it sits: in the run layer, below everything that prints a hint — ``fleet run``'s ``next:``
line and ``fleet compare``'s (fleet/cli.py, fleet/analysis/compare.py), the batches, the
missing-extra errors of ``fleet report`` and of fleet.api. The README's quick start installs into
``.venv`` and never activates it, so ``fleet`` is not on PATH there: a hint names the program that
is running (``.venv/bin/fleet``) unless that very program is what PATH finds. The project is
installed from its source folder, not from a package index, so an extra is installed from that
folder (``.venv/bin/pip install '.[report]'``), as pip recorded it in the installation.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import sys
from importlib import metadata
from pathlib import Path
from urllib.parse import unquote, urlparse

DISTRIBUTION = "cpf-fleet"


def _same(a: str | Path, b: str | Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _short(path: str | Path) -> str:
    """A path as typed from here: relative when it lies under the working folder, else absolute
    (symbolic links kept: a venv's ``bin/python`` is a link whose target is another interpreter)."""
    p = Path(os.path.abspath(path))
    cwd = Path(os.path.abspath(os.getcwd()))
    if p == cwd:
        return "."
    if cwd in p.parents:
        return str(p.relative_to(cwd))
    return str(p)


def _on_path_is(name: str, program: str | Path) -> bool:
    found = shutil.which(name)
    return found is not None and _same(found, program)


def fleet_command() -> str:
    """How to call the ``fleet`` that is running: ``fleet`` when that name on PATH is this very
    program; else the program as it was typed (``.venv/bin/fleet``); run as a module (``python -m
    fleet``) or from Python (fleet.api), the ``fleet`` script beside the interpreter, else
    ``<python> -m fleet``."""
    argv0 = sys.argv[0] if sys.argv else ""
    if Path(argv0).name == "fleet" and os.path.isfile(argv0):  # the console script
        if _on_path_is("fleet", argv0):
            return "fleet"
        return shlex.quote(argv0 if os.sep in argv0 else os.path.abspath(argv0))
    script = Path(sys.executable).with_name("fleet")
    if script.is_file():
        return "fleet" if _on_path_is("fleet", script) else shlex.quote(_short(script))
    return f"{shlex.quote(_short(sys.executable))} -m fleet"


def pip_command() -> str:
    """The pip of the running interpreter: ``pip`` when that is what PATH finds, else its path
    (``.venv/bin/pip``), else ``<python> -m pip``."""
    pip = Path(sys.executable).with_name("pip")
    if pip.is_file():
        return "pip" if _on_path_is("pip", pip) else shlex.quote(_short(pip))
    return f"{shlex.quote(_short(sys.executable))} -m pip"


def _source_folder() -> tuple[Path, bool] | None:
    """The folder the project was installed from and whether the install is editable (pip's
    ``direct_url.json``); else, when this code runs from a source tree, that tree (editable)."""
    # every installation of the name on sys.path (a source tree's own *.egg-info may come first)
    for dist in metadata.distributions(name=DISTRIBUTION):
        try:
            info = json.loads(dist.read_text("direct_url.json") or "null")
        except ValueError:
            continue
        if isinstance(info, dict) and isinstance(info.get("dir_info"), dict):
            url = urlparse(str(info.get("url", "")))
            folder = Path(unquote(url.path))
            if url.scheme == "file" and (folder / "pyproject.toml").is_file():
                return folder, bool(info["dir_info"].get("editable"))
    tree = Path(__file__).resolve().parents[2]
    if (tree / "pyproject.toml").is_file() and (tree / "fleet" / "cli.py").is_file():
        return tree, True
    return None


def _requirements(extra: str) -> list[str]:
    """The requirements of an extra, as the installed metadata lists them."""
    try:
        reqs = metadata.requires(DISTRIBUTION) or []
    except metadata.PackageNotFoundError:
        return []
    out = []
    for r in reqs:
        req, _, marker = r.partition(";")
        if re.search(r"""extra\s*==\s*["']""" + re.escape(extra) + """["']""", marker):
            out.append(req.strip())
    return out


def install_hint(extra: str) -> str:
    """The command that installs the optional extra ``extra`` into the running interpreter: from
    the folder the project was installed from (``.venv/bin/pip install '.[report]'``, with ``-e``
    for an editable install), else the extra's requirements themselves."""
    pip = pip_command()
    source = _source_folder()
    if source is not None:
        folder, editable = source
        return f"{pip} install {'-e ' if editable else ''}{shlex.quote(f'{_short(folder)}[{extra}]')}"
    reqs = _requirements(extra)
    if reqs:
        return f"{pip} install " + " ".join(shlex.quote(r) for r in reqs)
    return f"{pip} install {shlex.quote(f'{DISTRIBUTION}[{extra}]')}"
