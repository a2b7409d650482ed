"""bench/seed_checks.py's reading of a sweep folder (no fleet runs): a run stopped before it
finished (streamed trace.csv, no metrics.json) is not counted as a result."""

from __future__ import annotations

import json

from bench.seed_checks import check, collect


def _run(folder, name, seed, cross_track, *, finished):
    d = folder / "runs" / name
    d.mkdir(parents=True)
    (d / "scenario.toml").write_text(f"[scenario]\nseed = {seed}\n")
    rows = ["t,vehicle,cross_track,cx_hat,cy_hat"] + [f"{0.2 * i},auv1,{e},," for i, e in enumerate(cross_track)]
    (d / "trace.csv").write_text("\n".join(rows) + "\n")
    if finished:
        (d / "metrics.json").write_text("{}")
    return {"folder": f"runs/{name}"}


def test_collect_leaves_out_an_unfinished_run(tmp_path, capsys):
    far = [5.0] * 10  # the start of a run, still far from the path when the batch stopped
    runs = [_run(tmp_path, "000-s1", 1, far + [0.01] * 90, finished=True),
            _run(tmp_path, "001-s2", 2, far, finished=False)]
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": runs}))
    got = collect(tmp_path)
    assert [seed for seed, _ in got] == [1]
    # the finished run's tails are its last 10 / 20 rows (all on the path)
    assert abs(got[0][1]["auv1"]["xt_mean_10"] - 0.01) < 1e-12 and check("4b", got[0][1]) == []
    assert "001-s2" in capsys.readouterr().err
