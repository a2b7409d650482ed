"""The scenario a command runs, as the command line names and changes it (typed, without argparse).

Where it sits: between the command line (fleet/cli.py, which parses ``SCENARIO --preset NAME --set KEY=VALUE …
--seed --duration --controller --solver`` into a :class:`ScenarioOptions`) and the commands that
take it: ``fleet run``, ``show`` and ``compare`` (fleet/cli.py) and the batches
(fleet/analysis/experiments.py), which hand the same options on to each of their ``fleet run``s.
:meth:`ScenarioOptions.load` resolves the scenario exactly as every one of them does.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fleet.scenario.schema import ScenarioError

if TYPE_CHECKING:
    from fleet.scenario.config import Scenario
    from fleet.scenario.presets import Change, Preset

SOLVER_KEY = "vehicles.*.mpc.solver"  # what --solver sets, after every --set


@dataclass(frozen=True)
class Setting:
    """One ``KEY=VALUE`` as given (``raw``, passed on to ``fleet run --set``) and as parsed."""

    key: str
    raw: str
    value: Any

    @property
    def arg(self) -> str:
        return f"{self.key}={self.raw}"


def parse_settings(items: Iterable[str], option: str = "--set") -> tuple[Setting, ...]:
    """``KEY=VALUE`` items (the value in TOML syntax, else a bare string); bad input: ScenarioError."""
    from fleet.scenario.config import parse_value

    out = []
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(option, item, "expected KEY=VALUE")
        out.append(Setting(key.strip(), raw.strip(), parse_value(raw.strip())))
    return tuple(out)


@dataclass(frozen=True)
class ScenarioOptions:
    """A bundled scenario name or a .toml file, and what the command line changes in it.

    ``set``: the ``--set KEY=VALUE`` items as given (parsed by :meth:`settings` when the scenario
    is loaded, so a bad one is reported where a bad scenario is); ``preset``: ``--preset``, a
    preset's name in place of the file's (fleet/scenario/presets.py; applied before every ``--set``);
    ``solver``: ``--solver``, the solver of every receding-horizon loop (applied after every ``--set``)."""

    scenario: str
    set: tuple[str, ...] = ()
    preset: str | None = None
    seed: int | None = None
    duration_s: float | None = None
    controller: str | None = None
    solver: str | None = None

    def settings(self) -> tuple[Setting, ...]:
        return parse_settings(self.set)

    def solver_settings(self) -> tuple[Setting, ...]:
        return (Setting(SOLVER_KEY, json.dumps(self.solver), self.solver),) if self.solver else ()

    def load(self, extra: Sequence[Setting] = ()) -> Scenario:
        """The resolved, validated scenario: the preset's keys, the ``--set`` items, then ``extra`` (a batch's grid
        point or plant), then ``--solver``; ``--seed``, ``--duration`` and ``--controller`` over
        the file's values (bad input: ScenarioError)."""
        from fleet.scenario.config import load_scenario

        overrides = tuple((s.key, s.value) for s in (*self.settings(), *extra, *self.solver_settings()))
        return load_scenario(self.scenario, preset=self.preset, overrides=overrides, seed=self.seed,
                             duration_s=self.duration_s, controller=self.controller)

    def preset_changes(self) -> tuple[Preset | None, list[Change]]:
        """The preset this load applies and each key it changes (old → new, why), the rest as in :meth:`load`."""
        from fleet.scenario.config import preset_changes

        overrides = tuple((s.key, s.value) for s in (*self.settings(), *self.solver_settings()))
        return preset_changes(self.scenario, preset=self.preset, overrides=overrides, seed=self.seed,
                              duration_s=self.duration_s, controller=self.controller)
