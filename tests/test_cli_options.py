"""The command line's edge (fleet/cli.py): a command line becomes the frozen options its handler
takes, written out here by hand; and below the command line no function takes argparse's
Namespace (argparse only in fleet/cli.py and in the ``main`` of a module's own ``python -m`` entry)."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest

from fleet.analysis.cluster import SchedulerOptions, WorkerOptions
from fleet.analysis.experiments import BatchOptions, SensitivityOptions, SweepOptions
from fleet.cli import COMMANDS, CompareOptions, ReportOptions, RunOptions, build_parser, options_of
from fleet.run.options import ScenarioOptions
from fleet.run.viewer import ViewOptions
from fleet.scenario.config import load_scenario
from fleet.scenario.schema import ScenarioError

ROOT = Path(__file__).resolve().parents[1]


def test_run_options() -> None:
    got = options_of(["run", "1b", "--seed", "3", "--set", "channel.loss_probability=0.3", "--set", "a.b=x",
                      "--duration", "2.5", "--controller", "lmpc", "--solver", "rti", "--out", "o", "--no-rrd",
                      "--realtime", "1", "--view", "--web-port", "0", "--strict", "--restart-lost", "-v"])
    assert got == RunOptions(
        scenario=ScenarioOptions("1b", set=("channel.loss_probability=0.3", "a.b=x"), seed=3, duration_s=2.5,
                                 controller="lmpc", solver="rti"),
        out="o", realtime=1.0, rrd=False, view="auto", web_port=0, strict=True, restart_lost=True,
        log_level="INFO", verbose=True)
    quiet = options_of(["-q", "run", "x.toml", "--compile", "--hosts", "h.toml", "--close-viewer", "--view", "web"])
    assert quiet == RunOptions(scenario=ScenarioOptions("x.toml"), compile=True, hosts="h.toml", close_viewer=True,
                               view="web", log_level="ERROR", quiet=True)
    assert options_of(["run", "1b", "-q", "-v"]).verbose is False  # quiet wins


def test_batch_options() -> None:
    got = options_of(["sweep", "1b", "--grid", "channel.extra_delay_s=0,0.5", "--grid", "a=[1,2]", "--seeds", "3",
                      "--jobs", "2", "--out", "b", "--run-timeout", "60", "--rrd", "--resume",
                      "--log-level", "debug", "--cluster", "tls://h:1", "--cluster-tls", "certs"])
    assert got == SweepOptions(
        scenario=ScenarioOptions("1b"), grid=("channel.extra_delay_s=0,0.5", "a=[1,2]"), seeds=3,
        batch=BatchOptions(jobs=2, out="b", run_timeout_s=60.0, rrd=True, resume=True, log_level="DEBUG",
                           cluster="tls://h:1", cluster_tls="certs"))
    got = options_of(["sensitivity", "5", "--samples", "s.csv", "--samples-only", "1-5,19", "--seed", "4"])
    assert got == SensitivityOptions(scenario=ScenarioOptions("5", seed=4), samples="s.csv", samples_only="1-5,19",
                                     batch=BatchOptions())


def test_the_other_commands() -> None:
    assert options_of(["compare", "2a", "--controllers", "flc,lmpc", "--out", "c"]) == CompareOptions(
        ScenarioOptions("2a"), controllers="flc,lmpc", out="c")
    assert options_of(["report", "runs/x"]) == ReportOptions("runs/x")
    assert options_of(["show", "1b", "--duration", "7"]) == ScenarioOptions("1b", duration_s=7.0)
    assert options_of(["view", "d", "--view", "web"]) == ViewOptions("d", view="web")
    assert options_of(["list"]) is None
    assert all(dataclasses.is_dataclass(t) and t.__dataclass_params__.frozen  # type: ignore[attr-defined]
               for t in (RunOptions, CompareOptions, ReportOptions, ScenarioOptions, SweepOptions,
                         SensitivityOptions, BatchOptions, ViewOptions, SchedulerOptions, WorkerOptions))


def test_every_command_is_in_the_one_tree() -> None:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert list(sub.choices) == list(COMMANDS)


def test_scenario_options_resolve_as_load_scenario() -> None:
    opts = ScenarioOptions("1b", set=("vehicles.asc1.flc.delta_m=-0.2",), seed=9, duration_s=3.0,
                           controller="mpc", solver="ipopt")
    assert opts.load() == load_scenario("1b", overrides=(("vehicles.asc1.flc.delta_m", -0.2),
                                                         ("vehicles.*.mpc.solver", "ipopt")),
                                        seed=9, duration_s=3.0, controller="mpc")
    with pytest.raises(ScenarioError, match="--set: oops: expected KEY=VALUE"):
        ScenarioOptions("1b", set=("oops",)).load()


def _argparse_uses(f: Path) -> list[tuple[str, int]]:
    """(enclosing function, line) of every use of argparse in f outside its imports."""
    tree = ast.parse(f.read_text(), str(f))
    out: list[tuple[str, int]] = []

    def visit(node: ast.AST, func: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            if isinstance(child, ast.Name) and child.id == "argparse":
                out.append((func, child.lineno))
            elif isinstance(child, ast.Constant) and isinstance(child.value, str) and "Namespace" in child.value \
                    and "argparse" in child.value:
                out.append((func, child.lineno))  # a string annotation (from __future__ import annotations)
            visit(child, name)

    visit(tree, "<module>")
    return out


@pytest.mark.parametrize("part", ["analysis", "run", "api.py", "cli.py"])
def test_argparse_stays_at_the_edge(part: str) -> None:
    files = [ROOT / "fleet" / part] if part.endswith(".py") else sorted((ROOT / "fleet" / part).rglob("*.py"))
    tree_from = math.inf
    if part == "cli.py":  # the command tree, at the end of the module: the parser and the reading of its result
        lines = files[0].read_text().splitlines()
        tree_from = next(i for i, ln in enumerate(lines, start=1) if ln.startswith("# -- the command tree"))
    bad = [(str(f.relative_to(ROOT)), fn, line) for f in files for fn, line in _argparse_uses(f)
           if fn not in ("main", "parse_args", "<module>") and line < tree_from]  # a module's own `python -m` entry
    assert not bad, f"argparse below the command line: {bad}"
    assert _argparse_uses(ROOT / "fleet" / "analysis" / "cluster.py")  # the scan sees its entry's parser
    assert all(c.handler.__name__.startswith("cmd_") for c in COMMANDS.values())
