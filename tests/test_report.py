"""``fleet report``'s engine (fleet/analysis/report.py): the figures drawn from a real run folder's files."""

from __future__ import annotations

import csv
import json
import re
import shutil
import struct
import subprocess
import sys
import warnings
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from fleet.analysis import report
from fleet.analysis.report import ReportError, make_report, sweep_figure
from fleet.run.hints import install_hint
from fleet.scenario.config import dump_scenario, load_scenario

pytestmark = pytest.mark.timeout(180)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SINGLE_FIGURES = {"paths.png", "error.png", "controls.png", "vdot.png", "gamma.png"}


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from the IHDR chunk, after checking the signature."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def assert_png(path: Path, *, min_bytes: int = 15_000) -> tuple[int, int]:
    assert path.is_file(), path
    size = path.stat().st_size
    assert min_bytes < size < 3_000_000, f"{path.name}: implausible size {size} B"
    w, h = png_size(path)
    assert 600 <= w <= 1600 and 400 <= h <= 1600, f"{path.name}: {w}×{h} px"
    return w, h


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short real fleet run of scenario 1b (one Medusa, L-MPC, on a circle): ~3 s."""
    out = tmp_path_factory.mktemp("report") / "r"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", "1b", "--duration", "10", "--out", str(out)],
                         capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "trace.csv").is_file()
    return out


@contextmanager
def no_warnings():
    """Every warning an error (matplotlib's "constrained_layout not applied" among them)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


UNIT = re.compile(r"\[[^\]]+\]")


def drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    with no_warnings():
        fig.canvas.draw()
    return fig.canvas.get_renderer()


def data_points(ax) -> np.ndarray:
    """Display coordinates of every vertex of the axes' lines and scatter points (NaN-free)."""
    pts = []
    for line in ax.get_lines():
        xy = np.column_stack([np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)])
        if xy.size:
            pts.append(line.get_transform().transform(xy))
    for coll in ax.collections:
        off = coll.get_offsets()
        if len(off):
            pts.append(coll.get_offset_transform().transform(off))
    a = np.vstack(pts) if pts else np.zeros((0, 2))
    return a[np.isfinite(a).all(axis=1)]


def check_figure(fig, *, units: bool = True) -> None:
    """The structure every report figure must have: each visible panel has axis labels (with a
    unit in brackets on the numeric axes), a legend inside a panel covers none of its data, a
    figure legend covers no panel, and drawing raises no warning."""
    renderer = drawn(fig)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert axes
    for ax in axes:
        if ax.get_xlabel():
            assert not units or UNIT.search(ax.get_xlabel()) or "." in ax.get_xlabel(), ax.get_xlabel()
        assert ax.get_ylabel() or ax.get_title(), "a panel with neither a y label nor a title"
        if units and ax.get_ylabel() and not ax.get_ylabel().startswith("link"):
            assert UNIT.search(ax.get_ylabel()), ax.get_ylabel()
        leg = ax.get_legend()
        if leg is not None:
            box = leg.get_window_extent(renderer)
            if box.overlaps(ax.get_window_extent(renderer)):
                pts = data_points(ax)
                inside = ((pts[:, 0] > box.x0) & (pts[:, 0] < box.x1) & (pts[:, 1] > box.y0) & (pts[:, 1] < box.y1))
                assert not inside.any(), f"the legend of {ax.get_title()!r} covers {int(inside.sum())} data points"
    # the sweep's x label is the --grid key; every other panel shares the bottom row's t [s]
    for leg in fig.legends:
        box = leg.get_window_extent(renderer)
        for ax in axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), f"a figure legend covers {ax.get_title()!r}"


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report", "run.rrd", "logs"))
    return dst


def rewrite_trace(run: Path, edit) -> None:
    """Apply ``edit(row: dict) -> list[dict]`` to every row of run/trace.csv."""
    with open(run / "trace.csv", newline="") as f:
        reader = csv.DictReader(f)
        header, rows = reader.fieldnames, list(reader)
    out = [r2 for r in rows for r2 in edit(r)]
    with open(run / "trace.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, lineterminator="\n")
        w.writeheader()
        w.writerows(out)


# -- one real run ------------------------------------------------------------------------------------
def test_single_run_figures_in_the_default_out_dir(run_dir: Path, tmp_path: Path) -> None:
    """Without an out dir the figures go to RUN/report (an explicit one: test_fleet_figures,
    test_compare_folder, …), and drawing them raises no warning."""
    run = copy_run(run_dir, tmp_path / "r")
    with no_warnings():
        written = make_report(run)
    assert {p.name for p in written} == SINGLE_FIGURES  # u_c ≡ 0, no packets, no estimator: skipped
    assert all(p.parent == run / "report" for p in written)
    for p in written:
        w, h = assert_png(p)
        if p.name not in ("vdot.png", "controls.png"):  # one vehicle: the standard 8 × 5 in at 120 dpi
            assert (w, h) == (960, 600), p.name
    assert sorted(p.name for p in (run / "report").iterdir()) == sorted(SINGLE_FIGURES)


def test_vdot_counts_match_the_metrics(run_dir: Path) -> None:
    """The V̇ panel's count of steps above the bound is the recorder's metric, from the same rows."""
    from matplotlib.figure import Figure

    run = report.load_run(run_dir)
    fig = report.fig_vdot(run, Figure)
    metrics = json.loads((run_dir / "metrics.json").read_text())["vehicles"]["asc1"]
    title = fig.axes[0].get_title(loc="left")
    assert title.startswith("asc1 (lmpc): V̇ ")
    assert f"above the enforced bound at {int(metrics['vdot_above_bound_steps'])} steps" in title
    assert f"above (4.21) at {int(metrics['vdot_above_ref_steps'])} steps" in title
    assert "vdot_bound" not in title + " ".join(t.get_text() for t in fig.legends[0].get_texts())


def test_run_data_reads_empty_cells_as_nan(run_dir: Path) -> None:
    run = report.load_run(run_dir)
    assert run.ids == ["asc1"]
    s = run.series["asc1"]
    assert s["t"][0] == 0.0 and (s["t"][1:] > s["t"][:-1]).all()
    assert run.col("asc1", "u_hat") is None  # no MHE: the column is empty
    assert run.col("asc1", "e_pos") is not None
    assert run.scenario is not None and run.scenario.scenario.name == "1b"


# -- bad folders -----------------------------------------------------------------------------------
def test_folder_without_trace_is_a_clear_error(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path / "r")
    (run / "trace.csv").unlink()
    with pytest.raises(ReportError, match=r"r: no trace\.csv here"):
        make_report(run, tmp_path / "fig")
    assert not (tmp_path / "fig").exists()
    with pytest.raises(RuntimeError, match="no such run folder"):  # ReportError is a RuntimeError
        make_report(tmp_path / "nowhere")


def test_trace_with_header_only_is_a_clear_error(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path / "r")
    rewrite_trace(run, lambda r: [])
    with pytest.raises(ReportError, match="no rows"):
        make_report(run, tmp_path / "fig")


def test_missing_matplotlib_says_how_to_install(run_dir: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    with pytest.raises(RuntimeError) as exc:
        make_report(run_dir, tmp_path / "fig")
    # the command that installs the extra into this interpreter from the project's folder (test_hints.py)
    assert str(exc.value) == f"fleet report needs matplotlib: {install_hint('report')}"
    assert "[report]" in str(exc.value) and "cpf-fleet[" not in str(exc.value)  # not from an index


def test_importing_the_module_does_not_import_matplotlib() -> None:
    code = "import sys, fleet.analysis.report; assert 'matplotlib' not in sys.modules, 'imported eagerly'"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def test_scenario_that_no_longer_loads_still_draws(run_dir: Path, tmp_path: Path) -> None:
    run = copy_run(run_dir, tmp_path / "r")
    (run / "scenario.toml").write_text("[scenario]\nname = 1\n")
    written = make_report(run, tmp_path / "fig")
    assert {p.name for p in written} == SINGLE_FIGURES  # reference path from x_ref/y_ref, default bounds


# -- multi-vehicle, cooperation, channel and estimators, on a doctored copy --------------------------
@pytest.fixture()
def fleet_of_two(run_dir: Path, tmp_path: Path) -> Path:
    """The 1b run as two vehicles (asc2 = asc1 shifted) with γ packets, ũ_c ≠ 0 and a noisy x̂."""
    run = copy_run(run_dir, tmp_path / "two")
    sc = load_scenario(str(run / "scenario.toml"))
    v = sc.vehicles[0]
    asc2 = replace(v, id="asc2", start=(v.start[0] + 5.0, v.start[1], v.start[2]),
                   path=replace(v.path, radius=35.0))
    (run / "scenario.toml").write_text(dump_scenario(replace(sc, vehicles=(v, asc2))))

    def edit(r: dict) -> list[dict]:
        t = float(r["t"])
        r1 = dict(r, u_c=repr(-0.01 * (1 - t / 10)), gamma_offset="0.0")
        r2 = dict(r, vehicle="asc2", x=repr(float(r["x"]) + 5.0), gamma=repr(float(r["gamma"]) + 0.05 + 0.2),
                  gamma_offset="0.2", u_c=repr(0.01 * (1 - t / 10)), x_hat=repr(float(r["x"]) + 5.0 + 0.1))
        return [r1, r2]

    rewrite_trace(run, edit)
    with open(run / "events.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["t_sent", "t_delivered", "src", "dst", "seq", "fate", "delay_s", "detail"])
        for i in range(20):
            t = 0.5 * i
            for src, dst in (("asc1", "asc2"), ("asc2", "asc1")):
                fate = "lost" if i % 5 == 4 else "delivered"
                ok = fate == "delivered"
                w.writerow([t, t + 0.01 if ok else "", src, dst, i, fate, 0.01 if ok else "", ""])
    return run


def test_fleet_figures(fleet_of_two: Path, tmp_path: Path) -> None:
    with no_warnings():
        written = make_report(fleet_of_two, tmp_path / "fig")
    assert {p.name for p in written} == SINGLE_FIGURES | {"u_c.png", "comms.png", "estimates.png", "separation.png"}
    assert all(p.parent == tmp_path / "fig" for p in written)
    for p in written:
        assert_png(p)


def test_fleet_figure_contents(fleet_of_two: Path) -> None:
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    run = report.load_run(fleet_of_two)
    assert run.ids == ["asc1", "asc2"]
    from fleet.run.rrlog import PALETTE

    pal = ["#{:02x}{:02x}{:02x}".format(*c) for c in PALETTE]
    assert report._colours(run) == {"asc1": pal[0], "asc2": pal[1]}
    # γ − s: s is taken off, and the disagreement panel shows the 0.05 lead of asc2 as ±0.025
    fig = report.fig_gamma(run, Figure)
    assert len(fig.axes) == 3
    lines = {ln.get_label(): ln for ln in fig.axes[2].get_lines() if not ln.get_label().startswith("_")}
    assert lines["asc2"].get_ydata() == pytest.approx([0.025] * len(lines["asc2"].get_ydata()), abs=1e-9)
    assert lines["asc1"].get_ydata() == pytest.approx([-0.025] * len(lines["asc1"].get_ydata()), abs=1e-9)
    # comms: one row per directed link, a legend entry per fate with its count
    fig = report.fig_comms(run, Figure)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["asc1 → asc2", "asc2 → asc1"]
    assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == ["delivered (32)", "lost (8)"]
    # estimates: only asc2's x̂ differs from the truth
    fig = report.fig_estimates(run, Figure)
    assert len(fig.axes) == 1
    assert [ln.get_label() for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")] == ["asc2 x"]
    # paths: both references, trajectories, and the formation joined at a few instants
    fig = report.fig_paths(run, Figure, Circle)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:2] == ["asc1 (lmpc)", "asc2 (lmpc)"]
    assert "formation (positions joined)" in labels


# -- fleet compare -----------------------------------------------------------------------------------
def test_compare_folder(run_dir: Path, tmp_path: Path) -> None:
    cmp_dir = tmp_path / "cmp"
    cmp_dir.mkdir()
    for c in ("flc", "lmpc"):
        copy_run(run_dir, cmp_dir / c)
    with open(cmp_dir / "compare.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["vehicle", "status", "controller", "reach_time_s"])
        w.writerow(["asc1", "completed", "flc", "5.0"])
        w.writerow(["asc1", "completed", "lmpc", "4.0"])
    written = make_report(cmp_dir, tmp_path / "fig")
    names = {str(p.relative_to(tmp_path / "fig")) for p in written}
    assert names == {"compare.png"} | {f"{c}/{n}" for c in ("flc", "lmpc") for n in SINGLE_FIGURES}
    w, h = assert_png(tmp_path / "fig" / "compare.png")
    assert (w, h) == (1320, 600)
    runs = report.compare_runs(cmp_dir)
    assert [name for name, _ in runs] == ["flc", "lmpc"]


def test_compare_folder_without_runs_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "compare.csv").write_text("vehicle,status,controller\nasc1,completed,flc\n")
    with pytest.raises(ReportError, match="no run folder"):
        make_report(tmp_path)


# -- sweep hook --------------------------------------------------------------------------------------
def test_sweep_figure(tmp_path: Path) -> None:
    summary = tmp_path / "summary.csv"
    with open(summary, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["channel.loss_probability", "cooperation.epsilon", "seed", "status", "converge_time_s",
                    "messages_delivered", "empty_metric"])
        for p in (0.0, 0.2, 0.4):
            for eps in (0.01, 0.02):
                for seed in (1, 2):
                    w.writerow([p, eps, seed, "completed", 30 + 20 * p + seed, int(300 * (1 - p)), ""])
    png = sweep_figure(summary, tmp_path / "out" / "sweep.png")
    assert png == tmp_path / "out" / "sweep.png"
    assert_png(png, min_bytes=10_000)
    # a sweep folder: make_report finds summary.csv
    assert [p.name for p in make_report(tmp_path, tmp_path / "fig")] == ["sweep.png"]
    # nothing numeric to plot: no figure
    (tmp_path / "bare.csv").write_text("name,status\na,ok\n")
    assert sweep_figure(tmp_path / "bare.csv", tmp_path / "bare.png") is None


# -- the structure of every figure kind -------------------------------------------------------------
def figures_of(run) -> dict:
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    with no_warnings(), report._style():
        figs = {"paths": report.fig_paths(run, Figure, Circle), "error": report.fig_error(run, Figure),
                "controls": report.fig_controls(run, Figure), "vdot": report.fig_vdot(run, Figure),
                "gamma": report.fig_gamma(run, Figure), "u_c": report.fig_u_c(run, Figure),
                "comms": report.fig_comms(run, Figure), "estimates": report.fig_estimates(run, Figure)}
    return {k: f for k, f in figs.items() if f is not None}


def test_single_run_figure_structure(run_dir: Path) -> None:
    figs = figures_of(report.load_run(run_dir))
    assert set(figs) == {n[:-4] for n in SINGLE_FIGURES}
    for name, fig in figs.items():
        check_figure(fig)
        assert fig.axes[0].get_title() or fig.get_suptitle(), name


def test_fleet_figure_structure(fleet_of_two: Path) -> None:
    run = report.load_run(fleet_of_two)
    figs = figures_of(run)
    assert set(figs) == {n[:-4] for n in SINGLE_FIGURES | {"u_c.png", "comms.png", "estimates.png"}}
    for fig in figs.values():
        check_figure(fig)
    colours = report._colours(run)
    # controls: one row per vehicle (u, r); a panel shows one vehicle's command and its actual speed
    axes = figs["controls"].axes
    assert len(axes) == 4 and [ax.get_ylabel() for ax in axes] == ["u [m/s]", "r [rad/s]"] * 2
    for row, vid in enumerate(run.ids):
        for ax in axes[2 * row: 2 * row + 2]:
            coloured = {ln.get_color() for ln in ax.get_lines() if ln.get_color() in colours.values()}
            assert coloured == {colours[vid]}, (vid, coloured)
    assert axes[0].get_title(loc="left") == "asc1 (lmpc)"
    # V̇: at most a handful of labelled ticks per panel, the legend below the panels, no code names
    for ax in figs["vdot"].axes:
        labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
        assert len(labels) <= 11, labels
    assert len(figs["vdot"].legends) == 1
    # γ of a fleet: common progress, offsets s_i, coordination error; never the γ_i on top of each other
    g = figs["gamma"].axes
    assert len(g) == 3
    assert [ln.get_label() for ln in g[0].get_lines() if not ln.get_label().startswith("_")] == ["mean of γ_i − s_i"]
    offsets = {ln.get_label(): ln.get_ydata() for ln in g[1].get_lines() if not ln.get_label().startswith("_")}
    assert set(offsets) == {"asc1", "asc2"} and offsets["asc2"] == pytest.approx([0.2] * len(offsets["asc2"]))
    styles = {ln.get_linestyle() for ln in g[2].get_lines() if not ln.get_label().startswith("_")}
    assert len(styles) == 2  # equal errors of two vehicles stay apart
    # paths: no formation snapshot at t = 0, whose label would sit on the start markers
    texts = [t.get_text() for t in figs["paths"].axes[0].texts]
    assert texts and "0 s" not in texts


def sweep_folder(run_dir: Path, root: Path) -> Path:
    """A sweep folder as `fleet sweep` writes it: summary.csv (per-vehicle columns with dots), sweep.json."""
    root.mkdir()
    copy_run(run_dir, root / "runs" / "000-a")
    header = ["run", "channel.loss_probability", "seed", "exit_code", "status", "reason", "folder",
              "gamma_error_final", "messages_sent", "ticks", "auv1.cross_track_error_final_m",
              "auv2.cross_track_error_final_m", "auv1.converge_time_s", "auv2.converge_time_s", "auv1.samples"]
    rows, i = [], 0
    for p in (0.0, 0.3, 0.6):
        for seed in (1, 2):
            rows.append([i, p, seed, 0, "completed", "", f"runs/{i:03d}", 0.01 + p * seed, 20 + 30 * p, 100,
                         0.02 + 0.01 * p, 0.03 + 0.02 * p * seed, 10 + 5 * p, 12 + seed, 50])
            i += 1
    with open(root / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    (root / "sweep.json").write_text(json.dumps({"grid": {"channel.loss_probability": ["0", "0.3", "0.6"]},
                                                 "runs": []}))
    return root


def test_sweep_folder_figure(run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-vehicle columns (auv1.…) are metrics, not parameters: one line through the three
    loss probabilities per panel, titles with units, the worst vehicle's cross-track error."""
    folder = sweep_folder(run_dir, tmp_path / "sw")
    with no_warnings():
        written = make_report(folder, tmp_path / "fig")  # the parameter from sweep.json
    assert [p.name for p in written] == ["sweep.png"]
    assert_png(written[0], min_bytes=10_000)
    captured = {}
    save = report._save

    def keep(fig, path, written):
        captured["fig"] = fig
        save(fig, path, written)

    monkeypatch.setattr(report, "_save", keep)
    (folder / "sweep.json").unlink()
    with no_warnings():
        report.sweep_figure(folder / "summary.csv", tmp_path / "again.png",  # found in summary.csv's layout
                            scenario=report.batch_scenario_name(folder))  # its runs' scenario: 1b
    fig = captured["fig"]
    check_figure(fig)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    titles = [ax.get_title() for ax in axes]
    assert titles == ["γ disagreement at the end [γ-units]", "broadcasts [packets]",
                      "worst vehicle: cross-track error, final [m]", "worst vehicle: time to converge [s]"]
    for ax in axes:
        assert ax.get_xlabel() == "channel.loss_probability"
        means = [ln for ln in ax.get_lines() if ln.get_label() == "mean over seeds"]
        assert len(means) == 1 and list(means[0].get_xdata()) == [0.0, 0.3, 0.6]
    # the scenario and the statistics drawn: the worst vehicle here, the mean in summary.md's table
    assert fig.get_suptitle().splitlines() == [
        "1b: metrics against channel.loss_probability",
        "lines: mean over seeds, dots: single runs; worst vehicle: the largest over the vehicles (summary.md's "
        "table: their mean)"]
    worst = next(ax for ax in axes if ax.get_title().startswith("worst vehicle: cross-track"))
    mean_line = next(ln for ln in worst.get_lines() if ln.get_label() == "mean over seeds")
    expected = [np.mean([max(0.02 + 0.01 * p, 0.03 + 0.02 * p * s) for s in (1, 2)]) for p in (0.0, 0.3, 0.6)]
    assert list(mean_line.get_ydata()) == pytest.approx(expected)


def sensitivity_folder(run_dir: Path, root: Path) -> Path:
    """A sensitivity folder: the nominal run, a sample like it and one whose cross-track is 3× larger."""
    root.mkdir()
    for name in ("nominal", "sample-1", "sample-2"):
        copy_run(run_dir, root / "runs" / name)
    rewrite_trace(root / "runs" / "sample-2", lambda r: [dict(r, cross_track=repr(3 * float(r["cross_track"]) + 1))])
    with open(root / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sample", "converged", "exit_code", "status", "reason", "asc1.cross_track_error_final_m", "folder"])
        w.writerow(["nominal", 1, 0, "completed", "", 0.01, "runs/nominal"])
        w.writerow([1, 1, 0, "completed", "", 0.01, "runs/sample-1"])
        w.writerow([2, 0, 0, "completed", "", 1.2, "runs/sample-2"])
    return root


def test_sensitivity_folder_figure(run_dir: Path, tmp_path: Path) -> None:
    """sensitivity.png draws the quantity of its verdict (the cross-track distance) against the
    verdict's 0.5 m, and marks the plant that did not converge."""
    from matplotlib.figure import Figure

    folder = sensitivity_folder(run_dir, tmp_path / "sens")
    with no_warnings():
        written = make_report(folder, tmp_path / "fig")
    assert [p.name for p in written] == ["sensitivity.png"]
    assert_png(written[0])
    runs = [report.SensitivityRun(s, folder / "runs" / n, c) for s, n, c in
            (("nominal", "nominal", True), ("1", "sample-1", True), ("2", "sample-2", False))]
    with no_warnings(), report._style():
        fig = report.fig_sensitivity(runs, ["asc1"], Figure, title="t", threshold_m=0.5)
    check_figure(fig)
    ax = fig.axes[0]
    assert "cross-track" in ax.get_ylabel() and ax.get_yscale() == "log"
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "verdict: final cross-track < 0.5 m" in labels and "sampled plant, not converged" in labels
    threshold = next(ln for ln in ax.get_lines() if ln.get_label().startswith("verdict"))
    assert list(threshold.get_ydata()) == [0.5, 0.5]
    assert [t.get_text() for t in ax.texts] == ["sample 2"]
    # the nominal line is the run's |cross-track|, read independently of the report's reader
    with open(folder / "runs" / "nominal" / "trace.csv", newline="") as f:
        ct = [abs(float(r["cross_track"])) for r in csv.DictReader(f)]
    nominal = next(ln for ln in ax.get_lines() if ln.get_label() == "nominal plant")
    assert list(nominal.get_ydata()) == pytest.approx(ct)


# -- each figure's artists, where a style can hide what it should show -------------------------------
def _labelled(ax) -> dict:
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def test_compare_draws_coinciding_paths_so_that_each_shows(run_dir: Path, tmp_path: Path) -> None:
    """Three controllers with the very same trajectory (the MPC and the L-MPC of 1b nearly are):
    each drawn in its own colour and line style, each narrower than the one under it."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    runs = [(c, report.load_run(copy_run(run_dir, tmp_path / c))) for c in ("flc", "mpc", "lmpc")]
    with no_warnings(), report._style():
        fig = report.fig_compare(runs, Figure, Circle)
    drawn(fig)
    for ax in fig.axes:
        lines = _labelled(ax)
        got = [lines[c] for c in ("flc", "mpc", "lmpc")]
        assert all(np.array_equal(a.get_xydata(), got[0].get_xydata(), equal_nan=True) for a in got)  # the same data
        assert len({ln.get_color() for ln in got}) == 3
        assert len({str(ln.get_linestyle()) + str(ln._dash_pattern) for ln in got}) == 3
        by_z = sorted(got, key=lambda ln: ln.get_zorder())
        assert [ln.get_zorder() for ln in by_z] == sorted({ln.get_zorder() for ln in got})  # one above the other
        widths = [ln.get_linewidth() for ln in by_z]
        assert widths == sorted(widths, reverse=True) and len(set(widths)) == 3  # the one on top is narrower


def contrast(a, b) -> float:
    """The WCAG 2.1 contrast ratio of two colours (1: the same luminance … 21: black on white)."""
    from matplotlib.colors import to_rgb

    def luminance(c) -> float:
        lin = [x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4 for x in to_rgb(c)]
        return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]

    hi, lo = sorted((luminance(a), luminance(b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def test_vdot_bounds_can_be_told_apart(run_dir: Path) -> None:
    """(4.21) and (4.31) coincide wherever the reference control is not saturated: apart in colour
    and style, the one on top broken (its gaps show the other), each in the legend."""
    from matplotlib.figure import Figure

    with no_warnings(), report._style():
        fig = report.fig_vdot(report.load_run(run_dir), Figure)
    lines = _labelled(fig.axes[0])
    flc = next(ln for lab, ln in lines.items() if "(4.21)" in lab)
    enforced = next(ln for lab, ln in lines.items() if "(4.31)" in lab)
    assert contrast(flc.get_color(), enforced.get_color()) >= 3.0  # WCAG 2.1's minimum for graphics
    assert flc._dash_pattern != enforced._dash_pattern
    top = max((flc, enforced), key=lambda ln: ln.get_zorder())
    assert top.get_zorder() != min(flc.get_zorder(), enforced.get_zorder()) and top.get_linestyle() != "-"
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("(4.21)" in t for t in legend) and any("(4.31)" in t for t in legend)


def test_paths_draw_the_reference_on_top_of_the_trajectories(fleet_of_two: Path) -> None:
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    run = report.load_run(fleet_of_two)
    with no_warnings(), report._style():
        fig = report.fig_paths(run, Figure, Circle)
    ax = fig.axes[0]
    colours = report._colours(run)
    lines = ax.get_lines()
    trajectories = [ln for ln in lines if ln.get_label() in ("asc1 (lmpc)", "asc2 (lmpc)")]
    references = [ln for ln in lines if ln.get_label().startswith("_") and len(ln.get_xdata()) >= 400]
    assert len(trajectories) == 2 and len(references) == 2
    for ref in references:
        assert ref.get_color() not in colours.values()  # not the colour of the trajectory under it
        for tr in trajectories:
            assert ref.get_zorder() > tr.get_zorder() and ref.get_linewidth() < tr.get_linewidth()


def test_comms_counts_what_the_run_summary_counts(fleet_of_two: Path) -> None:
    """events.csv has a row per message and receiver: with two receivers a message, the title says
    how many messages were sent (the summary's messages_sent) and how many pairs were delivered."""
    from matplotlib.figure import Figure

    events = fleet_of_two / "events.csv"
    with open(events, newline="") as f:
        rows = list(csv.DictReader(f))
    extra = [dict(r, dst="auv9") for r in rows if r["src"] == "asc1"]  # asc1's messages reach a second receiver
    with open(events, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows + extra)
    sent = len({(r["src"], r["seq"]) for r in rows})
    pairs = rows + extra
    delivered = sum(1 for r in pairs if r["fate"] == "delivered")
    with no_warnings(), report._style():
        fig = report.fig_comms(report.load_run(fleet_of_two), Figure)
    title = fig.axes[0].get_title()
    assert f"{sent} γ messages sent; of their {len(pairs)} (message, receiver) pairs {delivered} delivered" in title
    assert (sent, len(pairs)) == (40, 60)


def test_estimates_say_which_vehicles_they_leave_out(fleet_of_two: Path) -> None:
    from matplotlib.figure import Figure

    run = report.load_run(fleet_of_two)
    v = run.vehicle_cfg("asc1")
    assert not v.mhe.enabled and not any(getattr(v.sensors, f) for f in vars(v.sensors))  # 1b's: exact, no MHE
    with no_warnings(), report._style():
        fig = report.fig_estimates(run, Figure)
    assert fig.get_suptitle().startswith("1b: estimation errors")
    assert fig.axes[0].get_title(loc="left") == ("asc1 not drawn: exact sensors and no MHE: their pose and speed "
                                                 "estimates are the truth")
