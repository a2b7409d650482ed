# ruff: noqa: E501  (a table of cases: one case per entry reads better than wrapped)
"""The bad inputs and faults of docs/reliability.md, as data: one list the tests run and the table
is rendered from (``python tests/contract_cases.py`` prints the table; ``test_contract.py`` checks
that the document holds exactly that table and runs every case).

A bad input is ``fleet ARGS…`` (the files it names written first into an empty working folder)
that must exit 2 with one line on stderr naming the file or option, the key and the reason, with
nothing started and nothing written. A fault is a failure injected into a real fleet; its row names
the test that injects it and what the run must report.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SC = "sc.toml"  # the scenario file of a case (1b's text with one change, unless the case writes its own)
GOOD = """\
[scenario]
name = "c1"
duration_s = 2.0
[[vehicles]]
id = "asc1"
model = "medusa"
start = [35.0, 35.0, 0.0]
controller = "flc"
[vehicles.path]
type = "circle"
center = [0.0, 0.0]
radius = 30.0
[vehicles.speed]
mps = 1.0
"""


def with_lines(*extra: str, vehicle: tuple[str, ...] = ()) -> bytes:
    """GOOD with ``extra`` top-level tables appended and ``vehicle`` lines added to the vehicle."""
    text = GOOD.replace('controller = "flc"\n', 'controller = "flc"\n' + "".join(f"{v}\n" for v in vehicle))
    return (text + "".join(f"{e}\n" for e in extra)).encode()


@dataclass(frozen=True)
class BadInput:
    id: str
    what: str  # the input, for the table
    args: tuple[str, ...]
    where: tuple[str, ...]  # texts the one error line must contain (file or option, key)
    files: dict[str, bytes] = field(default_factory=dict)
    dirs: tuple[str, ...] = ()
    main_before: str = "ok"  # what main did before this work (for the table): "ok" or what broke
    links: dict[str, str] = field(default_factory=dict)  # symbolic links to make: name → target


def _sc(content: bytes) -> dict[str, bytes]:
    return {SC: content}


def _with_name(name: str) -> bytes:
    return GOOD.replace('name = "c1"', f"name = {name}").encode()


HUGE = GOOD.encode() + b"#" * (2 << 20) + b"\n"  # 2 MiB: past the 1 MiB cap of a scenario file
DEEP = "[" * 10_000 + "]" * 10_000  # an array nested 10 000 deep: past the cap of 32
LONG = "x" * 100_000  # a string of 100 000 characters: past the cap of 4096


BAD_INPUTS: tuple[BadInput, ...] = (
    # -- the scenario file itself
    BadInput("file-not-utf8", "a scenario file that is not UTF-8 (Latin-1 bytes)", ("show", SC), (SC, "UTF-8"),
             _sc(GOOD.encode() + "# caf\xe9\n".encode("latin-1")), main_before="traceback"),
    BadInput("file-bad-toml", "a file that is not TOML", ("show", SC), (SC, "invalid TOML"), _sc(b"[scenario\nname=")),
    BadInput("file-missing", "a .toml path that does not exist", ("show", "nope.toml"), ("nope.toml", "no such")),
    BadInput("file-unknown-name", "neither a bundled name nor a file", ("show", "nope"), ("nope", "not a bundled")),
    BadInput("file-is-folder", "a folder named x.toml", ("show", "d.toml"), ("d.toml", "no such"), dirs=("d.toml",)),
    BadInput("file-empty", "an empty file", ("show", SC), (SC, "scenario.name", "missing"), _sc(b"")),
    BadInput("file-nul-arg", "a scenario argument with a NUL byte", ("show", "a\0b"), ("NUL",)),
    BadInput("key-unknown", "an unknown key", ("show", SC), (SC, "bogus", "unknown key"), _sc(with_lines("bogus = 1"))),
    BadInput("key-wrong-type", "a string for a number", ("show", SC), (SC, "scenario.duration_s", "expected a number"),
             _sc(GOOD.replace("duration_s = 2.0", 'duration_s = "long"').encode())),
    BadInput("key-nan", "duration_s = nan", ("show", SC), (SC, "scenario.duration_s", "finite"),
             _sc(GOOD.replace("duration_s = 2.0", "duration_s = nan").encode())),
    BadInput("key-inf", "radius = inf", ("show", SC), (SC, "vehicles[0].path.radius", "finite"),
             _sc(GOOD.replace("radius = 30.0", "radius = inf").encode())),
    BadInput("name-nul", "a NUL in the scenario name", ("show", SC), (SC, "scenario.name", "\\x00"),
             _sc(_with_name('"a\\u0000b"')), main_before="ok (the brief: invalid resolved TOML; fixed before)"),
    BadInput("name-dotdot", 'name = "../../x" (a run folder outside runs/)', ("run", SC), (SC, "scenario.name", "'/'"),
             _sc(_with_name('"../../x"')), main_before="ok (the brief: a folder outside runs/; fixed before)"),
    BadInput("name-unicode", "a non-ASCII name", ("show", SC), (SC, "scenario.name", "ASCII"), _sc(_with_name('"ünï"'))),
    BadInput("name-empty", "an empty name", ("show", SC), (SC, "scenario.name", "non-empty"), _sc(_with_name('""'))),
    BadInput("vehicle-id-slash", "a vehicle id with '/'", ("show", SC), (SC, "vehicles[0].id", "'/'"),
             _sc(GOOD.replace('id = "asc1"', 'id = "a/b"').encode())),
    BadInput("vehicle-none", "no vehicle", ("show", SC), (SC, "vehicles", "at least one"),
             _sc(b'vehicles = []\n[scenario]\nname = "x"\nduration_s = 1.0\n')),
    BadInput("duration-zero", "duration_s = 0", ("show", SC), (SC, "scenario.duration_s", "positive"),
             _sc(GOOD.replace("duration_s = 2.0", "duration_s = 0.0").encode())),
    # -- hostile files: refused before they cost anything (the caps of fleet/scenario/schema.py)
    BadInput("file-huge", "a scenario file of 2 MiB (cap 1 MiB, checked before reading)", ("show", SC),
             (SC, "at most 1048576 bytes"), _sc(HUGE), main_before="a 50 MB file: no answer in 120 s"),
    BadInput("file-deep", "an array nested 10 000 deep (cap 32, checked before parsing)", ("show", SC),
             (SC, "nested more than 32 deep"), _sc(with_lines(f"deep = {DEEP}")),
             main_before="RecursionError, a 3 000-line traceback"),
    BadInput("file-deep-tables", "tables nested 100 000 deep by one dotted key (its dots counted before parsing)",
             ("show", SC), (SC, "nested more than 32 deep"), _sc(with_lines("a" + ".a" * 100_000 + " = 1")),
             main_before="parsed: 10 000 deep took 49 s (quadratic in the dots)"),
    BadInput("extends-huge", "a file extending a base of 2 MiB", ("show", SC), ("base.toml", "at most 1048576 bytes"),
             {SC: b'[scenario]\nextends = "base.toml"\n', "base.toml": HUGE}, main_before="—"),
    BadInput("extends-deep", "a file extending a base nested 10 000 deep", ("show", SC),
             ("base.toml", "nested more than 32 deep"),
             {SC: b'[scenario]\nextends = "base.toml"\n', "base.toml": with_lines(f"deep = {DEEP}")}, main_before="—"),
    BadInput("string-huge", "a description of 100 000 characters (cap 4096)", ("show", SC),
             (SC, "scenario.description", "at most 4096"),
             _sc(GOOD.replace('name = "c1"', f'name = "c1"\ndescription = "{LONG}"').encode()),
             main_before="a 50 MB description accepted and echoed"),
    BadInput("key-huge", "an unknown key of 100 000 characters", ("show", SC), (SC, "unknown key"),
             _sc(with_lines(f"{LONG} = 1")), main_before="an error line of 100 000 characters"),
    BadInput("set-string-huge", "--set a description of 100 000 characters", ("show", SC, "--set",
             f"scenario.description={LONG}"), (SC, "scenario.description", "at most 4096"), _sc(GOOD.encode()),
             main_before="accepted"),
    BadInput("set-deep", "--set a value nested 10 000 deep", ("show", SC, "--set", f"scenario.description={DEEP}"),
             ("--set", "nested more than 32 deep"), _sc(GOOD.encode()), main_before="RecursionError traceback"),
    BadInput("faults-min-vehicles", "faults.min_vehicles above the number of vehicles", ("show", SC),
             (SC, "faults.min_vehicles", "more than"), _sc(with_lines("[faults]", "min_vehicles = 2")), main_before="—"),
    # -- physics of plant_overrides
    BadInput("plant-mass-zero", "plant_overrides m = 0", ("show", SC), (SC, "plant_overrides.m", "positive"),
             _sc(with_lines(vehicle=("plant_overrides = {m = 0.0}",))), main_before="accepted; world traceback, 30 s"),
    BadInput("plant-mass-negative", "plant_overrides m = −5", ("show", SC), (SC, "plant_overrides.m", "positive"),
             _sc(with_lines(vehicle=("plant_overrides = {m = -5.0}",))), main_before="accepted"),
    BadInput("plant-added-mass", "m − X_u̇ = 0 (m = 17, X_u̇ = 17)", ("show", SC),
             (SC, "plant_overrides.Xu_dot", "m − X_u̇"), _sc(with_lines(vehicle=("plant_overrides = {Xu_dot = 17.0}",))),
             main_before="accepted; singular M"),
    BadInput("plant-inertia", "I_z = 0", ("show", SC), (SC, "plant_overrides.Iz", "positive"),
             _sc(with_lines(vehicle=("plant_overrides = {Iz = 0.0}",))), main_before="accepted"),
    BadInput("plant-singular", "a singular sway–yaw mass block (Y_ṙ N_v̇ = (m − Y_v̇)(I_z − N_ṙ))", ("show", SC),
             (SC, "plant_overrides.Yr_dot", "singular"),
             _sc(with_lines(vehicle=("plant_overrides = {Yr_dot = 47.0, Nv_dot = 9.69}",))),
             main_before="accepted; world traceback, 30 s"),
    BadInput("plant-damping-sign", "X_u = +1 (feeds energy in)", ("show", SC), (SC, "plant_overrides.Xu", "≤ 0"),
             _sc(with_lines(vehicle=("plant_overrides = {Xu = 1.0}",))), main_before="accepted"),
    BadInput("plant-quad-damping-sign", "N_|r|r = +6", ("show", SC), (SC, "plant_overrides.Nrr", "≤ 0"),
             _sc(with_lines(vehicle=("plant_overrides = {Nrr = 6.0}",))), main_before="accepted"),
    BadInput("plant-unknown", "an unknown coefficient", ("show", SC), (SC, "plant_overrides", "unknown hydrodynamic"),
             _sc(with_lines(vehicle=("plant_overrides = {Zw = 1.0}",)))),
    BadInput("plant-not-number", "a string coefficient", ("show", SC), (SC, "plant_overrides.m", "expected a number"),
             _sc(with_lines(vehicle=('plant_overrides = {m = "heavy"}',)))),
    # -- sizes that would never progress
    BadInput("horizon-huge", "mpc.horizon = 100000", ("show", SC), (SC, "vehicles[0].mpc.horizon", "at most 200"),
             _sc(with_lines(vehicle=("mpc = {horizon = 100000}",))), main_before="accepted, never progresses"),
    BadInput("horizon-zero", "mpc.horizon = 0", ("show", SC), (SC, "vehicles[0].mpc.horizon", "at least 1"),
             _sc(with_lines(vehicle=("mpc = {horizon = 0}",)))),
    BadInput("window-huge", "mhe.window = 100000", ("show", SC), (SC, "vehicles[0].mhe.window", "at most 200"),
             _sc(with_lines(vehicle=("mhe = {enabled = true, window = 100000}",))), main_before="accepted"),
    BadInput("max-iter-huge", "mpc.max_iter = 10⁹", ("show", SC), (SC, "vehicles[0].mpc.max_iter", "at most 10000"),
             _sc(with_lines(vehicle=("mpc = {max_iter = 1000000000}",))), main_before="accepted"),
    BadInput("plant-step-tiny", "time.plant_step_s = 1e-7", ("show", SC), (SC, "time.plant_step_s", "never progress"),
             _sc(with_lines("[time]", "plant_step_s = 1e-7")), main_before="accepted, never progresses"),
    BadInput("tick-tiny", "time.tick_s = 1e-5", ("show", SC), (SC, "time.tick_s", "never progress"),
             _sc(with_lines("[time]", "tick_s = 1e-5", "plant_step_s = 1e-6", "control_step_s = 1e-5")),
             main_before="accepted"),
    BadInput("control-step-huge", "time.control_step_s = 2000 × tick", ("show", SC), (SC, "time.control_step_s", "1000"),
             _sc(with_lines("[time]", "control_step_s = 100.0")), main_before="accepted"),
    BadInput("tick-not-multiple", "tick_s not a multiple of plant_step_s", ("show", SC), (SC, "time.tick_s", "multiple"),
             _sc(with_lines("[time]", "plant_step_s = 0.03"))),
    BadInput("duration-huge", "--duration 1e12 (10¹³ ticks)", ("show", SC, "--duration", "1e12"),
             (SC, "scenario.duration_s", "ticks"), _sc(GOOD.encode()), main_before="accepted"),
    # -- command-line options
    BadInput("opt-duration-nan", "--duration nan", ("show", SC, "--duration", "nan"),
             (SC, "scenario.duration_s", "finite"), _sc(GOOD.encode())),
    BadInput("opt-duration-negative", "--duration -5", ("show", SC, "--duration", "-5"),
             (SC, "scenario.duration_s", "positive"), _sc(GOOD.encode())),
    BadInput("opt-seed-negative", "--seed -1", ("show", SC, "--seed", "-1"), (SC, "scenario.seed", "non-negative"),
             _sc(GOOD.encode())),
    BadInput("opt-seed-text", "--seed abc", ("show", SC, "--seed", "abc"), ("--seed", "invalid int"), _sc(GOOD.encode())),
    BadInput("opt-controller", "--controller pid", ("show", SC, "--controller", "pid"), ("--controller", "unknown"),
             _sc(GOOD.encode())),
    BadInput("opt-solver", "--solver nope", ("show", SC, "--solver", "nope"), (SC, "mpc.solver", "unknown solver"),
             _sc(GOOD.encode())),
    BadInput("set-no-equals", "--set foo", ("show", SC, "--set", "foo"), ("--set", "KEY=VALUE"), _sc(GOOD.encode())),
    BadInput("set-unknown-key", "--set time.bogus=1", ("show", SC, "--set", "time.bogus=1"),
             (SC, "time.bogus", "unknown key"), _sc(GOOD.encode())),
    BadInput("set-unknown-vehicle", "--set vehicles.nope.gamma0=1", ("show", SC, "--set", "vehicles.nope.gamma0=1"),
             (SC, "vehicles.nope.gamma0", "no vehicle"), _sc(GOOD.encode())),
    BadInput("set-not-table", "--set scenario=5", ("show", SC, "--set", "scenario=5"), (SC, "scenario", "table"),
             _sc(GOOD.encode())),
    BadInput("set-nan", "--set time.tick_s=nan", ("show", SC, "--set", "time.tick_s=nan"), (SC, "time.tick_s", "finite"),
             _sc(GOOD.encode())),
    BadInput("set-malformed-key", "--set a..b=1", ("show", SC, "--set", "a..b=1"), (SC, "a..b", "malformed"),
             _sc(GOOD.encode())),
    BadInput("set-plant-mass", "--set vehicles.asc1.plant_overrides={m=0}",
             ("show", SC, "--set", "vehicles.asc1.plant_overrides={m=0.0}"), (SC, "plant_overrides.m", "positive"),
             _sc(GOOD.encode()), main_before="accepted; world traceback, 30 s"),
    BadInput("set-name-dotdot", '--set scenario.name="../../x"', ("run", SC, "--set", 'scenario.name="../../x"'),
             (SC, "scenario.name", "'/'"), _sc(GOOD.encode())),
    BadInput("opt-out-is-file", "--out an existing file", ("run", SC, "--out", "f"), ("--out", "f", "is a file"),
             {SC: GOOD.encode(), "f": b"x"}, main_before="traceback"),
    BadInput("opt-out-under-file", "--out under a file", ("run", SC, "--out", "f/run"), ("--out", "f/run", "a file"),
             {SC: GOOD.encode(), "f": b"x"}, main_before="traceback after 'running'"),
    BadInput("opt-out-unwritable", "--out where no folder can be made (/sys)", ("run", SC, "--out", "/sys/fleet-run"),
             ("--out", "/sys/fleet-run", "cannot create"), _sc(GOOD.encode()), main_before="traceback after 'running'"),
    BadInput("opt-out-dangling", "--out a dangling symbolic link", ("run", SC, "--out", "ln"),
             ("--out", "ln", "symbolic link", "does not exist"), _sc(GOOD.encode()), links={"ln": "nowhere/x"},
             main_before="described as “a file”"),
    BadInput("opt-out-not-empty", "--out a folder with files", ("run", SC, "--out", "d"), ("--out", "d", "not empty"),
             {SC: GOOD.encode(), "d/x": b"x"}),
    BadInput("opt-out-empty-text", "--out ''", ("run", SC, "--out", " "), ("--out", "must name a folder"),
             _sc(GOOD.encode()), main_before="accepted: ran into a folder named ' '"),
    BadInput("opt-out-long", "--out a 300-byte folder name", ("run", SC, "--out", "x" * 300),
             ("--out", "longer than 255"), _sc(GOOD.encode()), main_before="traceback"),
    BadInput("opt-web-port", "--web-port 99999", ("run", SC, "--web-port", "99999"), ("--web-port", "99999"),
             _sc(GOOD.encode()), main_before="accepted; with --view a traceback, empty run folder left"),
    BadInput("opt-web-port-negative", "--web-port -1", ("run", SC, "--web-port", "-1"), ("--web-port", "-1"),
             _sc(GOOD.encode()), main_before="accepted"),
    BadInput("opt-realtime-nan", "--realtime nan", ("run", SC, "--realtime", "nan"), ("--realtime", "nan"),
             _sc(GOOD.encode()), main_before="accepted"),
    BadInput("opt-realtime-inf", "--realtime inf", ("run", SC, "--realtime", "inf"), ("--realtime", "inf"),
             _sc(GOOD.encode()), main_before="accepted"),
    BadInput("opt-realtime-zero", "--realtime 0", ("run", SC, "--realtime", "0"), ("--realtime", "positive"),
             _sc(GOOD.encode())),
    BadInput("opt-unknown", "an unknown option", ("run", SC, "--bogus"), ("unrecognized arguments", "--bogus"),
             _sc(GOOD.encode())),
    BadInput("compare-out-is-file", "fleet compare --out an existing file", ("compare", SC, "--out", "f"),
             ("--out", "f", "is a file"), {SC: GOOD.encode(), "f": b"x"}, main_before="traceback"),
    BadInput("compare-controllers", "fleet compare --controllers flc,pid", ("compare", SC, "--controllers", "flc,pid"),
             ("--controllers", "pid"), _sc(GOOD.encode())),
)


@dataclass(frozen=True)
class Fault:
    id: str
    what: str
    test: str  # the test (tests/FILE::NAME) that injects it
    outcome: str
    main_before: str


FAULTS: tuple[Fault, ...] = (
    Fault("recorder-killed", "the recorder killed (SIGKILL) mid-run", "test_contract.py::test_killed_recorder_is_the_reason",
          "exit 1; reason “recorder was killed by SIGKILL … the world aborted at tick K: recorder recorder disappeared”; metrics.json `ticks` = K (the world's count)",
          "“channel exited with code 1”; then “0 tick(s) = 0 s simulated”"),
    Fault("channel-killed", "the channel killed (SIGKILL) mid-run", "test_contract.py::test_killed_channel_is_the_reason",
          "exit 1; reason “channel was killed by SIGKILL …”", "“channel exited with code -9”"),
    Fault("vehicle-paused", "a vehicle paused (SIGSTOP) mid-run", "test_contract.py::test_paused_vehicle_is_the_reason",
          "exit 1; reason “vehicle-auv2 stopped responding: the world lost it at tick K (stopped (SIGSTOP) …)”",
          "“vehicle-auv1 exited”"),
    Fault("plant-nan", "a plant that blows up to NaN (X_|u|u = −10⁷: RK4 unstable)",
          "test_contract.py::test_nan_plant_names_vehicle_and_tick",
          "exit 1; reason “world at tick K: non-finite plant state of vehicle asc1 at tick K (x=nan, …)”",
          "a channel exit"),
    Fault("world-dies-at-start", "the world dies during start-up",
          "test_contract.py::test_world_dying_at_start_up_is_reported_at_once",
          "exit 1 at once (< 10 s); reason “world exited with code 3 during start-up: …”",
          "a 30 s wait, “did not open tcp/…”"),
    Fault("vehicle-dies-at-start", "a vehicle dies during start-up",
          "test_contract.py::test_vehicle_dying_at_start_up_is_reported_at_once",
          "exit 1 at once (< 30 s); reason “vehicle-asc1 exited with code 3: …”", "~46 s (the recorder's 30 s and the others' 10 s waits)"),
    Fault("launcher-killed-mid-solve", "the launcher killed (SIGKILL) while a vehicle is in a never-ending solve",
          "test_contract.py::test_no_orphan_when_the_launcher_is_killed_mid_solve",
          "every child gone within 5 s (PR_SET_PDEATHSIG = SIGKILL)", "the vehicle left at 100 % CPU under PID 1"),
    Fault("same-folder-twice", "two runs into one --out folder at once",
          "test_contract.py::test_two_runs_into_one_folder_one_fails_with_exit_2",
          "exactly one runs; the other exits 2 (“another run is using this folder”), nothing of it written",
          "both wrote the folder"),
    Fault("same-second-default", "two runs started within one second, default folder",
          "test_contract.py::test_default_folders_of_runs_in_one_second_differ",
          "the second gets …-2 (claimed atomically)", "they collided on one folder"),
    Fault("all-vehicles-lost", "every vehicle lost (a scheduled crash of each; fewer left than `faults.min_vehicles`)",
          "test_faults_fleet.py::test_losing_every_vehicle_fails_the_verdict_whatever_the_timing",
          "the run completes, the verdict fails “no vehicle left: auv1, asc1, auv2 lost …” (`--strict`: exit 3), the same bytes and outcome twice; no row at t = duration",
          "verdict ok, exit 0 or 1 by timing; a row at t = duration"),
    Fault("forkserver-killed", "the vehicles' fork server killed (SIGKILL) mid-run",
          "test_contract.py::test_killed_fork_server_is_the_reason",
          "exit 1; reason “forkserver was killed by SIGKILL …”; the verdict fails", "exit 0, verdict ok, reason empty"),
    Fault("disk-full", "`--out` on a 500 KiB tmpfs: the disk fills mid-run",
          "test_contract.py::test_a_full_disk_is_named_and_tears_no_row",
          "exit 1; reason “recorder: No space left on device (RUN/trace.csv) …”; every CSV ends with a whole row, as many as metrics.json `files` says",
          "torn rows; “vehicle-auv1 exited with code 4”"),
    Fault("disk-full-report", "`fleet report` of that folder, on that full disk",
          "test_contract.py::test_report_on_a_full_disk_is_one_line",
          "exit 1, one line “cannot write the report: No space left on device (…png)”; with `--out` elsewhere: the figures, no warning",
          "an ENOSPC traceback"),
    Fault("disk-full-at-start", "`--out` on a 120 KiB tmpfs: no room to record a run",
          "test_contract.py::test_a_disk_too_full_to_start_is_named_at_once",
          "exit 1 at once; reason “recorder: No space left on device (RUN): … KiB free, at least … KiB needed …”; the CSV headers",
          "“recorder exited with code 1”, its log empty"),
    Fault("disk-filled", "the device filled by something else while the run records (its log refused too)",
          "test_contract.py::test_a_disk_filled_under_the_run_still_names_the_recorder",
          "exit 1; reason “recorder: No space left on device (RUN/…csv)” from the launcher's memory of its output; whole rows",
          "—"),
    Fault("disk-full-wrapper", "a device that refuses a write part-way (ENOSPC, EIO, EDQUOT; any user)",
          "test_storage.py::test_a_refused_write_keeps_whole_rows_and_names_the_file",
          "the file cut back to its last whole row, StorageError naming it; the recorder's run `failed`, metrics.json `files` counts the rows",
          "—"),
    Fault("recorder-paused-in-lease", "the recorder paused (SIGSTOP) 3 s, lease 5 s",
          "test_contract.py::test_a_recorder_paused_within_the_lease_costs_nothing",
          "exit 0, completed, trace.csv byte-identical to an unpaused run (the world waits for the recorder's Ack)",
          "8 s of 10: once exit 1, the ticks of the stall never recorded"),
    Fault("recorder-paused", "the recorder paused beyond the lease (2 s)",
          "test_contract.py::test_a_paused_process_beyond_the_lease_is_the_reason",
          "exit 1; reason “recorder stopped responding: the world lost it at tick K (stopped (SIGSTOP); …)”",
          "“vehicle-auv2 exited with code 4”"),
    Fault("channel-paused", "the channel paused beyond the lease",
          "test_contract.py::test_a_paused_process_beyond_the_lease_is_the_reason",
          "exit 1; reason “channel stopped responding: the world lost it at tick K (stopped (SIGSTOP); …)”",
          "“channel exited with code 1”"),
    Fault("world-paused", "the world paused beyond the lease",
          "test_contract.py::test_a_paused_process_beyond_the_lease_is_the_reason",
          "exit 1; reason “world stopped responding: vehicle-… lost it (stopped (SIGSTOP); …)”",
          "a vehicle's exit code"),
    Fault("ctrl-c-any-moment", "Ctrl-C at 0, 0.1, 0.4, 1, 2, 3 s after `fleet`'s first line (its signal handlers; the interpreter's start before it is Python's own), when the folder is claimed (the world's port not open), the world started, the headers written, mid-run",
          "test_contract.py::test_ctrl_c_at_any_moment_exits_130_within_3_s",
          "exit 130 within 3 s, no traceback anywhere; before the folder: “nothing was written”; after: every CSV with its header, metrics.json `interrupted`, `reason` = `launcher.reason` = “interrupted (SIGINT)”, `ticks`",
          "exit 1 ~29 s later, 0-byte CSVs; at 0.4 s a traceback (exit −2)"),
    Fault("sigterm", "SIGTERM mid-run", "test_contract.py::test_sigterm_exits_143_and_says_so",
          "exit 143 within 3 s; “interrupted (SIGTERM): stopped at tick K of N …”; whole rows", "exit 1"),
    Fault("sweep-ctrl-c", "Ctrl-C of `fleet sweep` started with SIGINT ignored (a background job without job control)",
          "test_experiments.py::test_sweep_ctrl_c_stops_cleanly",
          "the running fleet interrupted (exit 130), the next `not_started`, exit 1",
          "SIGINT ignored: the batch ran on, started its second run"),
    Fault("folder-cut", "a run folder cut: a torn last row, a trace cut in half, a broken metrics.json",
          "test_contract.py::test_readers_say_a_folder_is_cut_short",
          "`fleet report`, `load_run`: the whole rows, a warning naming the file (“its last row is cut short”, “N rows, the recorder wrote M”); metrics.json named in the error",
          "read silently (`0.` as 0.0); a bare JSONDecodeError"),
    Fault("fuzz", "≥ 300 generated scenario files and --set values (hypothesis), some megabytes long or nested deep",
          "test_fuzz.py::test_fuzzed_scenarios_validate_or_fail_in_one_line",
          "exit 0 or 2, one line, no traceback", "—"),
)


def render_table() -> str:
    """The two tables of docs/reliability.md."""
    lines = ["| id | bad input | command | exit 2 names | on main before |", "|---|---|---|---|---|"]
    for c in BAD_INPUTS:
        cmd = " ".join(a if len(a) < 40 else a[:20] + "…" for a in c.args).replace("\0", "\\0").replace("|", "\\|")
        where = ", ".join(w.replace("|", "\\|") for w in c.where)
        lines.append(f"| `{c.id}` | {c.what.replace('|', chr(92) + '|')} | `fleet {cmd}` | {where} | {c.main_before} |")
    lines += ["", "| id | fault | test | outcome | on main before |", "|---|---|---|---|---|"]
    for f in FAULTS:
        lines.append(f"| `{f.id}` | {f.what} | `tests/{f.test}` | {f.outcome.replace('|', chr(92) + '|')} | "
                     f"{f.main_before} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(render_table(), end="")
