"""bench/seed_checks.py without fleet runs: its reading of a sweep folder (a run stopped before it
finished, a streamed trace.csv without metrics.json, is not counted as a result) and the sweeps it asks for."""

from __future__ import annotations

import json

import pytest

import bench.seed_checks as sc
from bench.seed_checks import check, collect


def _run(folder, name, seed, cross_track, *, finished):
    d = folder / "runs" / name
    d.mkdir(parents=True)
    (d / "scenario.toml").write_text(f"[scenario]\nseed = {seed}\n")
    rows = ["t,vehicle,cross_track,e_pos,cx_hat,cy_hat"] + [f"{0.2 * i},auv1,{e},{2 * e},,"
                                                             for i, e in enumerate(cross_track)]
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
    assert abs(got[0][1]["auv1"]["e_pos_10"] - 0.02) < 1e-12  # the e_pos column, its last 10 rows
    assert "001-s2" in capsys.readouterr().err


def test_auv2_position_error_is_a_threshold():
    """AUV2's ‖p − p_ref‖ over the last 10 % (the thesis's "< 0.5 m") is checked, in 4b and in 5."""
    on_path = {"xt_mean_10": 0.05, "xt_max_20": 0.2, "current_err_20": 0.01}
    for scen in ("4b", "5"):
        assert check(scen, {"auv2": {**on_path, "e_pos_10": 0.49}}) == []
        assert check(scen, {"auv2": {**on_path, "e_pos_10": 0.51}}) == ["auv2 e_pos10 0.510"]


def test_a_variant_of_set_keys_runs_in_its_own_folders_and_resume_completes_them(tmp_path, monkeypatch):

    calls = []
    monkeypatch.setattr(sc.subprocess, "run", lambda cmd, check: calls.append(cmd))
    (tmp_path / "4b-kinematic-thesis-none").mkdir()  # a batch stopped part-way: completed with --resume
    (tmp_path / "4b-kinematic-thesis-none" / "sweep.json").write_text(json.dumps({"runs": []}))
    (tmp_path / "5-kinematic-thesis-none").mkdir()
    (tmp_path / "5-kinematic-thesis-none" / "sweep.json").write_text(json.dumps({"runs": []}))
    sc.main(["--estimator", "kinematic", "--plant", "thesis", "--set", 'vehicles.*.observer.sway="none"',
             "--tag", "none", "--out", str(tmp_path), "--resume"])
    assert [c[c.index("--out") + 1] for c in calls] == [str(tmp_path / "4b-kinematic-thesis-none"),
                                                        str(tmp_path / "5-kinematic-thesis-none")]
    sets = [c[i + 1] for c in calls[:1] for i, a in enumerate(c) if a == "--set"]
    assert sets == [*sc.KINEMATIC, "plant.sway_kinematics=false", 'vehicles.*.observer.sway="none"']
    assert all("--resume" in c for c in calls)
    with pytest.raises(SystemExit):  # a variant without a name would mix its runs with the bundled ones
        sc.main(["--set", "plant.sway_kinematics=false", "--out", str(tmp_path)])
