"""``fleet export RUN``: the MCAP file of a real fleet run, read back by the libraries' own reader and
decoder (``mcap``, ``mcap_ros2.decoder.DecoderFactory``) and by a second, independent ROS 2 reader
(``rosbags``: its rosbag2 reader, its own ``.msg`` parser and CDR decoder, its Humble and Jazzy type
definitions), against the run folder's own files read here with ``csv`` and ``json``."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from procs import fleet_cmd

from fleet.run.export import EPOCH_NS, export_mcap, ros2_schema

EXPECTED_TYPES = {  # topic (after /<id>/ for a vehicle's) → ROS 2 type
    "odom": "nav_msgs/msg/Odometry", "odom_estimate": "nav_msgs/msg/Odometry",
    "odom_measured": "nav_msgs/msg/Odometry", "current_estimate": "geometry_msgs/msg/Vector3Stamped",
    "reference": "geometry_msgs/msg/PoseStamped", "path": "nav_msgs/msg/Path",
    "cmd_vel": "geometry_msgs/msg/TwistStamped", "cmd_wrench": "geometry_msgs/msg/WrenchStamped",
    "wrench_applied": "geometry_msgs/msg/WrenchStamped", "gamma": "cpf_fleet_msgs/msg/CPFGamma",
    "outer_loop": "cpf_fleet_msgs/msg/OuterLoop",
    "/tf": "tf2_msgs/msg/TFMessage", "/obstacles": "visualization_msgs/msg/MarkerArray",
    "/channel/packets": "cpf_fleet_msgs/msg/PacketFate",
}
STANDARD_TYPES = sorted({t for t in EXPECTED_TYPES.values() if not t.startswith("cpf_fleet_msgs")})


@pytest.fixture(scope="module")
def run_6c(tmp_path_factory) -> Path:
    """``fleet run 6c --duration 3``: three vehicles (one with MHE and noisy sensors), an obstacle,
    consensus packets and trajectory packets ([collision]) over the acoustic channel."""
    out = tmp_path_factory.mktemp("export") / "6c"
    res = subprocess.run(fleet_cmd("run", "6c", "--duration", "3", "--no-rrd", "-q", "--out", str(out)),
                         capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout + res.stderr
    return out


@pytest.fixture(scope="module")
def exported(run_6c) -> Path:
    res = subprocess.run(fleet_cmd("export", str(run_6c), "--format", "mcap"), capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.startswith(str(run_6c / "run.mcap")), res.stdout
    return run_6c / "run.mcap"


def trace_rows(run_dir: Path) -> dict[str, list[dict[str, str]]]:
    with open(run_dir / "trace.csv", newline="") as f:
        rows = defaultdict(list)
        for r in csv.DictReader(f):
            rows[r["vehicle"]].append(r)
    return dict(rows)


def decoded(path: Path) -> tuple[object, list[tuple[object, object, object, object]]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return reader, list(reader.iter_decoded_messages())


def expected_type(topic: str) -> str:
    return EXPECTED_TYPES[topic] if topic in EXPECTED_TYPES else EXPECTED_TYPES[topic.split("/", 2)[2]]


def stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def yaw(q) -> float:
    assert q.x == 0.0 and q.y == 0.0 and q.w >= 0.0
    return 2.0 * math.atan2(q.z, q.w)


def test_every_message_of_every_channel_decodes_with_its_ros2_schema(exported):
    from mcap.reader import make_reader

    with open(exported, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
    _, msgs = decoded(exported)
    assert len(msgs) == summary.statistics.message_count > 0
    per_channel = Counter(ch.id for _, ch, _, _ in msgs)
    assert per_channel == dict(summary.statistics.channel_message_counts)  # every channel, every message
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, schema.encoding) == ("cdr", "ros2msg")
        assert schema.name == expected_type(ch.topic), ch.topic
        assert schema.data.decode() == ros2_schema(schema.name)  # embedded with its dependencies
    topics = {ch.topic for ch in summary.channels.values()}
    assert {"/tf", "/obstacles", "/channel/packets"} <= topics
    # log time = publish time = header stamp, in order, from the epoch
    times = [m.log_time for _, _, m, _ in msgs]
    assert times == sorted(times) and times[0] == EPOCH_NS
    for _, ch, m, dec in msgs:
        assert m.publish_time == m.log_time
        if hasattr(dec, "header"):
            assert stamp(dec.header) == m.log_time, ch.topic


def test_counts_and_first_and_last_poses_equal_the_trace(run_6c, exported):
    rows = trace_rows(run_6c)
    _, msgs = decoded(exported)
    by_topic = defaultdict(list)
    for _, ch, m, dec in msgs:
        by_topic[ch.topic].append((m, dec))
    assert set(rows) == {"auv1", "auv2", "auv3"}
    for vid, rs in rows.items():
        odom = by_topic[f"/{vid}/odom"]
        assert len(odom) == len(rs) and len(by_topic[f"/{vid}/outer_loop"]) == len(rs)
        for topic, col in (("odom_estimate", "x_hat"), ("odom_measured", "x_meas"), ("reference", "x_ref"),
                           ("cmd_vel", "u_d"), ("cmd_wrench", "tau_u"), ("gamma", "gamma")):
            assert len(by_topic[f"/{vid}/{topic}"]) == sum(1 for r in rs if r[col] != "") > 0, topic
        assert len(by_topic[f"/{vid}/path"]) == 1
        for (m, o), r in ((odom[0], rs[0]), (odom[-1], rs[-1])):
            assert m.log_time == EPOCH_NS + round(float(r["t"]) * 1e9)
            p = o.pose.pose
            assert (p.position.x, p.position.y, p.position.z) == (float(r["x"]), float(r["y"]), 0.0)
            assert math.isclose(math.remainder(yaw(p.orientation) - float(r["psi"]), 2 * math.pi), 0.0,
                                abs_tol=1e-12)
            tw = o.twist.twist
            assert (tw.linear.x, tw.linear.y, tw.angular.z) == (float(r["u"]), float(r["v"]), float(r["r"]))
            assert (o.header.frame_id, o.child_frame_id) == ("map", f"{vid}/base_link")
        est = by_topic[f"/{vid}/odom_estimate"][-1][1].pose.pose
        assert (est.position.x, est.position.y) == (float(rs[-1]["x_hat"]), float(rs[-1]["y_hat"]))
        g = by_topic[f"/{vid}/gamma"][-1][1]
        assert (g.gamma, g.u_c, g.gamma_offset) == (float(rs[-1]["gamma"]), float(rs[-1]["u_c"]),
                                                    float(rs[-1]["gamma_offset"]))
        assert g.neighbour_ids == [j for j in rows if j != vid]
        assert g.gamma_hat[0] == float(rs[-1][f"gamma_hat_{g.neighbour_ids[0]}"])
    with open(run_6c / "events.csv", newline="") as f:
        events = list(csv.DictReader(f))
    packets = [d for _, d in by_topic["/channel/packets"]]
    assert len(packets) == len(events) > 0
    assert Counter((p.src, p.dst, p.seq, p.kind, p.fate) for p in packets) == Counter(
        (e["src"], e["dst"], int(e["seq"]), e["kind"], e["fate"]) for e in events)
    assert {p.kind for p in packets} == {"gamma", "trajectory"}
    (obstacles,) = by_topic["/obstacles"]
    (marker,) = obstacles[1].markers  # 6c's one obstacle, as its scenario.toml has it
    assert marker.type == 3 and marker.header.frame_id == "map"


def test_metadata_holds_the_metrics_and_the_files(run_6c, exported):
    from mcap.reader import make_reader

    with open(exported, "rb") as f:
        r = make_reader(f)
        metadata = {m.name: m.metadata for m in r.iter_metadata()}
        attachments = {a.name: a.data for a in r.iter_attachments()}
    metrics = json.loads((run_6c / "metrics.json").read_text())
    flat = metadata["metrics"]

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict) and v:
                yield from leaves(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    expected = dict(leaves(metrics))
    assert set(flat) == set(expected)
    for key, value in expected.items():
        assert (flat[key] if isinstance(value, str) else json.loads(flat[key])) == value, key
    assert flat["status"] == "completed" and float(flat["vehicles.auv2.cross_track_error_final_m"]) == \
        metrics["vehicles"]["auv2"]["cross_track_error_final_m"]
    assert metadata["cpf_fleet"]["run_id"] == metrics["run_id"]
    assert int(metadata["cpf_fleet"]["epoch_unix_ns"]) == EPOCH_NS
    assert attachments["metrics.json"] == (run_6c / "metrics.json").read_bytes()
    assert attachments["scenario.toml"] == (run_6c / "scenario.toml").read_bytes()


def test_a_second_ros2_reader_opens_the_file_as_a_bag(run_6c, exported):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    rows = trace_rows(run_6c)
    with Reader(exported) as bag:  # what `ros2 bag info` reports, by rosbags' rosbag2 reader
        counts = {c.topic: c.msgcount for c in bag.connections}
        assert bag.message_count == sum(counts.values())
        assert {c.topic: c.msgtype for c in bag.connections} == {t: expected_type(t) for t in counts}
        assert all(counts[f"/{vid}/odom"] == len(rs) for vid, rs in rows.items())
    for store in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY):  # its own definitions of the standard types
        typestore = get_typestore(store)
        n, last = 0, None
        with AnyReader([exported], default_typestore=typestore) as bag:
            for conn, _, raw in bag.messages():
                msg = bag.deserialize(raw, conn.msgtype)  # ours: by rosbags' parser of the embedded schema
                n += 1
                if conn.msgtype in STANDARD_TYPES:  # decoded and encoded again by its definitions: our bytes
                    assert typestore.serialize_cdr(typestore.deserialize_cdr(raw, conn.msgtype),
                                                   conn.msgtype).tobytes() == bytes(raw), conn.topic
                if conn.topic == "/auv3/gamma":
                    last = msg
            assert n == bag.message_count
        assert (last.vehicle_id, last.gamma) == ("auv3", float(rows["auv3"][-1]["gamma"]))


def _fields(text: str) -> dict[str, list[tuple[str, str]]]:
    """A ros2msg schema as {section: [(type, name)]}: comments, constants and defaults dropped, a type
    without a package put in its section's package."""
    out, name = {}, "main"
    for part in re.split(r"^={3,}$", text, flags=re.MULTILINE):
        lines = [ln.split("#", 1)[0].strip() for ln in part.strip().splitlines()]
        if lines and lines[0].startswith("MSG:"):
            name = lines.pop(0).split()[1].replace("/msg/", "/")
        pkg = name.split("/")[0]
        fields = []
        for ln in lines:
            if ln and "=" not in ln:
                typ, fname = ln.split()[:2]
                if "/" not in typ and re.split(r"[\[<]", typ)[0][0].isupper():
                    typ = f"{pkg}/{typ}"
                fields.append((typ, fname))
        out[name] = fields
    return out


@pytest.mark.parametrize("typename", STANDARD_TYPES)
def test_the_shipped_definitions_are_those_of_ros2_humble_and_jazzy(typename):
    from rosbags.typesys import Stores, get_typestore

    ours = _fields(ros2_schema(typename))
    for store in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY):
        theirs = _fields(get_typestore(store).generate_msgdef(typename, ros_version=2)[0])
        assert ours == theirs, store


def test_an_export_is_reproducible_and_reads_without_the_scenario(run_6c, exported, tmp_path):
    from fleet import api

    again = api.load_run(run_6c).to_mcap(tmp_path / "again.mcap")  # the API, as the command line
    assert again == tmp_path / "again.mcap" and again.read_bytes() == exported.read_bytes()
    # a folder without scenario.toml, whose auv1 is lost for its last 5 rows (the vehicle's columns empty)
    d = tmp_path / "run"
    shutil.copytree(run_6c, d, ignore=shutil.ignore_patterns("scenario.toml", "*.mcap"))
    with open(run_6c / "trace.csv", newline="") as f:
        reader = csv.DictReader(f)
        header, rows = reader.fieldnames, list(reader)
    world = {"t", "k", "vehicle", "x", "y", "psi", "u", "v", "r", "tau_u_applied", "tau_r_applied", "e_pos",
             "cross_track", "clearance", "lost"}
    auv1 = [i for i, r in enumerate(rows) if r["vehicle"] == "auv1"]
    for i in auv1[-5:]:
        rows[i] = {k: (v if k in world else "") for k, v in rows[i].items()} | {"lost": "1"}
    with open(d / "trace.csv", "w", newline="") as f:
        w = csv.DictWriter(f, header, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    _, msgs = decoded(export_mcap(d))
    n = Counter(ch.topic for _, ch, _, _ in msgs)
    assert n["/auv1/odom"] == n["/auv1/outer_loop"] == len(auv1)
    assert n["/auv1/odom_estimate"] == n["/auv1/gamma"] == n["/auv1/cmd_vel"] == len(auv1) - 5
    assert "/obstacles" not in n and n["/auv1/path"] == 1  # the path from the trace's reference points
    path = next(d_ for _, ch, _, d_ in msgs if ch.topic == "/auv1/path")
    assert len(path.poses) == len(auv1) - 5
    lost = [d_.lost for _, ch, _, d_ in msgs if ch.topic == "/auv1/outer_loop"]
    assert lost == [False] * (len(auv1) - 5) + [True] * 5


def one_error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_a_bad_run_folder_is_one_line_and_exit_2(run_6c, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    line = one_error_line(subprocess.run(fleet_cmd("export", str(empty)), capture_output=True, text=True))
    assert line == f"fleet: error: {empty}: no trace.csv here (a run folder of 'fleet run' is needed)"
    assert list(empty.iterdir()) == []
    bad = tmp_path / "bad"
    shutil.copytree(run_6c, bad, ignore=shutil.ignore_patterns("*.mcap"))
    text = (bad / "trace.csv").read_text().splitlines()
    cells = text[-1].split(",")
    cells[3] = "north"  # x of the last row
    (bad / "trace.csv").write_text("\n".join([*text[:-1], ",".join(cells)]) + "\n")
    line = one_error_line(subprocess.run(fleet_cmd("export", str(bad)), capture_output=True, text=True))
    assert line == f"fleet: error: {bad / 'trace.csv'}: column x: 'north' is not a number"
    assert not list(bad.glob("*.mcap*")) and not list(bad.glob(".*.part"))  # nothing half-written
    line = one_error_line(subprocess.run(fleet_cmd("export", str(run_6c), "--out", str(tmp_path / "no" / "x.mcap")),
                                         capture_output=True, text=True))
    assert "no folder" in line


def test_without_the_extra_it_says_what_to_install(run_6c):
    code = ("import sys; sys.modules['mcap_ros2'] = sys.modules['mcap_ros2.writer'] = None; "
            "from fleet.cli import main; sys.exit(main(['export', sys.argv[1]]))")
    line = one_error_line(subprocess.run([sys.executable, "-c", code, str(run_6c)], capture_output=True, text=True))
    assert line.endswith(".venv/bin/pip install '.[export]' (in the cpf-fleet folder)"), line
