"""`bellowpair rig` as a separate process against the emulator's real pseudo-terminals and
UDP position stream: a kill mid-run leaves a readable log; SIGTERM stops the pumps and closes
the log; bad input exits 2 before anything moves."""

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import bellowpair.firmware_host as fh
from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.emulator.plant import make_rig_emulator
from bellowpair.firmware_host.runlog import read_log, sidecar_path
from bellowpair.firmware_host.udp_position import UdpPositionPublisher

EMULATED = Path(fh.__file__).with_name("rig_emulated.toml")
BELLOWPAIR = str(Path(sys.executable).with_name("bellowpair"))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _emulated(**firmware_options):
    """The emulated rig on ptys and its UDP position stream: ``(emulator, udp_port)``."""
    emu = make_rig_emulator(load_config(EMULATED), boot_s=0.05, **firmware_options).start()
    port = free_port()
    publisher = UdpPositionPublisher(emu.position_m, "127.0.0.1", port).start()
    try:
        yield emu, port
    finally:
        publisher.close()
        emu.stop()


@pytest.fixture
def emulated_rig():
    with _emulated(stable_ms=200) as rig:
        yield rig


def _host(emu, udp_port, log, *extra):
    cmd = [BELLOWPAIR, "rig", "--config", str(EMULATED), "--log", str(log),
           "--set", f"position.emulator_port={udp_port}", "--set", "control.start_hold_s=0.3",
           "--schedule", "0", "--duration-s", "60"]
    for port in emu.ports.values():
        cmd += ["--port", port]
    return subprocess.Popen(cmd + list(extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _rows_on_disk(path: Path) -> int:
    try:
        return max(0, path.read_text().count("\n") - 1)
    except FileNotFoundError:
        return 0


def _wait_rows(proc, path: Path, n: int, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while _rows_on_disk(path) < n:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the host exited early ({proc.returncode}): {out}\n{err}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail(f"no {n} rows within {timeout_s} s")
        time.sleep(0.05)


@pytest.mark.slow
def test_killing_the_host_mid_run_leaves_every_written_row_readable(tmp_path, emulated_rig):
    emu, udp_port = emulated_rig
    log = tmp_path / "run.csv"
    proc = _host(emu, udp_port, log)
    _wait_rows(proc, log, 60)  # well into the control phase
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    data = read_log(log)
    assert data.n_rows >= 60
    assert data.end_reason is None  # killed: the sidecar was never closed
    assert "control" in set(data["phase"])
    # Rows are consecutive cycles: the times increase by about one period.
    dt = data["t"][1:] - data["t"][:-1]
    assert (dt > 0).all() and dt.max() < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("signum, reason", [(signal.SIGTERM, "interrupted (SIGTERM)"),
                                            (signal.SIGINT, "interrupted (Ctrl-C)")])
def test_sigterm_and_ctrl_c_stop_both_pumps_and_close_the_log(tmp_path, emulated_rig,
                                                              signum, reason):
    emu, udp_port = emulated_rig
    log = tmp_path / "run.csv"
    proc = _host(emu, udp_port, log)
    _wait_rows(proc, log, 40)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=15)
    assert proc.returncode == 130, (out, err)
    assert reason in out
    for pump in emu.pumps.values():
        assert b"SClosed" in pump.received, pump.key
    meta = json.loads(sidecar_path(log).read_text())
    assert meta["end_reason"] == reason
    assert meta["rows"] == read_log(log).n_rows


def test_a_setpoint_outside_the_stroke_exits_2_before_anything_moves(tmp_path,
                                                                       emulated_rig):
    emu, udp_port = emulated_rig
    proc = _host(emu, udp_port, tmp_path / "run.csv", "--schedule", "0:0.0049")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert "setpoint.schedule" in err and "0.0049" in err
    assert all(p.steps == 0 and not p.received for p in emu.pumps.values())
    assert not (tmp_path / "run.csv").exists()


def test_bellowpair_emulate_serves_two_pumps_and_a_position_stream():
    """`bellowpair emulate` in its own process: the host side finds both pumps by key on the
    printed ptys, and the position stream arrives over UDP."""
    import re
    import select

    from bellowpair.firmware_host.protocol import DisabledFrame, LegacyAsciiProtocol
    from bellowpair.firmware_host.discovery import discover
    from bellowpair.firmware_host.transport import stop_pumps
    from bellowpair.firmware_host.udp_position import UdpPosition

    port = free_port()
    source = UdpPosition("127.0.0.1", port, stale_after_s=0.5)
    # The firmware's own calibration: a 1 s discard, the motion into 830-840 mbar, 4 s stable.
    proc = subprocess.Popen([BELLOWPAIR, "emulate", "--duration-s", "16", "--load-g", "50",
                             "--load-delay-s", "0", "--set",
                             f"position.emulator_port={port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ports = {}
        for _ in range(3):
            line = proc.stdout.readline()
            m = re.search(r"pump (\w+) \(actuator \d\) on (\S+)", line)
            if m:
                ports[m.group(1)] = m.group(2)
        assert set(ports) == {"LHS", "RHS"}
        found = discover(list(ports.values())[::-1], ["LHS", "RHS"],
                         LegacyAsciiProtocol(2526), reset_wait_s=1.2)
        try:
            assert {k: t.port for k, t in found.items()} == ports
            for t in found.values():
                t.wait_calibration(10.0)
            # Both pumps active: the emulator hangs the mass (its --load-delay-s is 0); keep
            # them active until it says so (it looks every 50 ms).
            hung, end = "", time.monotonic() + 5.0
            while "hung 50 g on the pulley" not in hung and time.monotonic() < end:
                if select.select([proc.stdout], [], [], 0.1)[0]:
                    hung += proc.stdout.readline()
            assert "hung 50 g on the pulley" in hung
            deadline = time.monotonic() + 3.0
            while source.frames < 20 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert source.frames >= 20
            sample = source.read()
            assert abs(sample.x_m) < 5e-3
        finally:
            stopped = stop_pumps(found.values())  # confirmed, or it raises
            assert all(isinstance(f, DisabledFrame) for f in stopped.values())
            for t in found.values():
                t.close(check=False)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "stopped; final state" in out
    finally:
        source.close()
        if proc.poll() is None:
            proc.kill()


def test_bad_emulator_and_plot_options_exit_2(tmp_path):
    from bellowpair.cli import main

    assert main(["emulate", "--mismatch", "Gamma0=-1", "--duration-s", "0"]) == 2
    assert main(["emulate", "--mismatch", "Nope=2", "--duration-s", "0"]) == 2
    assert main(["plot", str(tmp_path / "missing.csv")]) == 2


def test_mismatch_factors_are_validated_by_the_shared_validators():
    from bellowpair.cli.rig import _factors
    from bellowpair.model.errors import ParameterError

    assert _factors(None) is None
    assert _factors(" Gamma0=1.2, R=1.5") == {"Gamma0": 1.2, "R": 1.5}
    # Each factor by name, with the shared messages (the type in front only when wrong).
    for text, message in (
            ("Gamma0=1.2,R=-1", r"--mismatch.R = -1.0 is not allowed: expected > 0$"),
            ("R=abc", r"--mismatch.R = 'abc' is not allowed: expected a real number > 0$"),
            ("R=", r"--mismatch.R = '' is not allowed: expected a real number > 0$"),
            ("V0=nan", r"--mismatch.V0 = nan is not allowed: expected a finite real number > 0"),
            ("V0=inf", r"--mismatch.V0 = inf is not allowed: expected a finite real number > 0"),
            ("Gamma0", r"--mismatch = 'Gamma0' is not allowed: expected NAME=FACTOR pairs"),
            ("=2", r"--mismatch = '=2' is not allowed: expected NAME=FACTOR pairs")):
        with pytest.raises(ParameterError, match=message):
            _factors(text)


# Wall-clock deadlines in the child (a pty emulator, the loop's watchdog): the real-time
# pass, not beside the CPU-bound tests (a starved child misses its 0.75 s watchdog).
@pytest.mark.realtime
@pytest.mark.slow
def test_rig_demo_writes_its_log_and_figure(tmp_path):
    """`bellowpair rig-demo` end to end, shortened (the make target runs 57 s of control)."""
    proc = subprocess.run([BELLOWPAIR, "rig-demo", "--out", str(tmp_path), "--duration-s",
                           "3", "--set", "control.start_hold_s=0.3"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "completed" in proc.stdout and "settling time" in proc.stdout
    data = read_log(tmp_path / "demo.csv")
    assert data.end_reason == "completed" and "control" in set(data["phase"])
    assert data.metadata["emulator"] == {"load_g": 50.0, "mismatch": True, "seed": 0}
    png = (tmp_path / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


# Wall-clock deadlines in the child (a pty emulator, the loop's watchdog): the real-time
# pass, not beside the CPU-bound tests (a starved child misses its 0.75 s watchdog).
@pytest.mark.realtime
@pytest.mark.slow
def test_bellowpair_rig_runs_the_open_loop_table_on_the_same_loop(tmp_path, emulated_rig):
    """`--controller open_loop --table`: the lookup table, through the same loop, log and
    safety as the energy-shaping controller."""
    from bellowpair.firmware_host.analysis.experiments import calibrate
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig

    table = tmp_path / "table.json"
    calibrate(load_config(EMULATED), table, rig=EmulatedRig(seed=1), d_max_m=0.5e-3,
              n_per_side=2, dwell_s=2.0, ramp_s=0.5)
    emu, udp_port = emulated_rig
    log = tmp_path / "run.csv"
    proc = _host(emu, udp_port, log, "--controller", "open_loop", "--table", str(table),
                 "--schedule", "0.0002", "--duration-s", "3")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, (out, err)
    data = read_log(log)
    assert data.metadata["controller"] == "open_loop"
    control = data.control_only()
    # The plungers sit at the table's targets for x* = 0.2 mm: plunger 2 forward, 1 back.
    assert control["steps2_target"][-1] > 200 > control["steps1_target"][-1]
    assert abs(control["x"][-1] - 2e-4) < 0.05e-3  # no load: the table is accurate
    assert (control["F_hat"] == 0).all()


def test_an_open_loop_table_from_another_start_exits_2_before_anything_moves(tmp_path,
                                                                            emulated_rig):
    """The table is relative to syringe.start_steps: a rig pre-filled elsewhere is refused
    before a board is opened (exit 2, no log), not found out mid-run."""
    from bellowpair.firmware_host.analysis.experiments import calibrate
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig

    table = tmp_path / "table.json"
    calibrate(load_config(EMULATED), table, rig=EmulatedRig(seed=1), d_max_m=0.5e-3,
              n_per_side=2, dwell_s=2.0, ramp_s=0.5)
    start = load_config(EMULATED).syringe.start_steps
    emu, udp_port = emulated_rig
    log = tmp_path / "run.csv"
    proc = _host(emu, udp_port, log, "--controller", "open_loop", "--table", str(table),
                 "--set", f"syringe.start_steps={start + 400}")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert "plunger 1 position at the start" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert all(p.steps == 0 and not p.received for p in emu.pumps.values())
    assert not log.exists()


def test_open_loop_without_a_table_is_refused():
    from bellowpair.cli import main

    assert main(["rig", "--config", str(EMULATED), "--controller", "open_loop"]) == 2


@pytest.mark.parametrize("extra, message", [
    (["--controller", "pid"], "--controller pid needs --pid FILE"),
    (["--controller", "open_loop", "--table", "t.json", "--law", "floor"],
     "--law is for --controller energy_shaping, not open_loop"),
    (["--pid", "pid.json"], "--pid is for --controller pid"),
    (["--law", "cocontraction", "--k-c", "-1"], "control.k_c = -1.0"),
    (["--law", "cocontraction", "--common-mode-pa", "3e5"], "control.common_mode_pa = "
                                                           "300000.0"),
])
def test_bad_controller_options_exit_2_naming_them(extra, message, capsys):
    from bellowpair.cli import main

    assert main(["rig", "--config", str(EMULATED), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_the_law_options_become_the_config_s_control_keys():
    from bellowpair.cli import build_parser
    from bellowpair.cli.rig import config_from_args

    args = build_parser().parse_args(["rig", "--config", str(EMULATED), "--law", "floor",
                                      "--pressure-floor-pa", "350", "--k-c", "2"])
    control = config_from_args(args).control
    assert (control.law, control.law_inputs) == ("floor", (350.0, 2.0, 50.0))
    plain = config_from_args(build_parser().parse_args(["rig", "--config", str(EMULATED)]))
    assert plain.control.law == "shipped"  # the file's


def test_bad_run_options_are_refused_before_the_boards_are_touched(tmp_path, emulated_rig):
    emu, udp_port = emulated_rig
    existing = tmp_path / "old.csv"
    existing.write_text("t\n")
    for extra, message in ((["--duration-s", "nan"], "--duration-s = nan"),
                           (["--calibration-timeout-s", "-1"], "--calibration-timeout-s = -1"),
                           ([], "a file that does not exist yet")):
        log = existing if not extra else tmp_path / "new.csv"
        proc = _host(emu, udp_port, log, *extra)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (extra, out, err)
        assert message in err
    assert all(not p.received for p in emu.pumps.values())  # no board was even opened
    assert existing.read_text() == "t\n"


# ------------------------------------------------ stops confirmed on the real firmware's terms

def _confirmed_stop(pump) -> bool:
    """The emulated pump sent its D frame and is back in its handshake state, driver off (a
    port close does not stop the newer firmware: only a confirmed SClosed does)."""
    return (pump.state == "handshake" and not pump.driver_enabled
            and any(b"D " + pump.key.encode() in s for s in pump.sent))


def _wait(condition, timeout_s, proc):
    end = time.monotonic() + timeout_s
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the host exited early ({proc.returncode}): {out}\n{err}")
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.005)


@pytest.fixture
def slow_calibration_rig():
    """The emulated rig with a calibration long enough to be interrupted (20 s stable)."""
    with _emulated(stable_ms=20_000) as rig:
        yield rig


@pytest.mark.slow
@pytest.mark.parametrize("when", ["in the discard window", "while calibrating"])
def test_sigterm_during_calibration_stops_both_pumps_confirmed(tmp_path, slow_calibration_rig,
                                                               when):
    """The issue's defect: SIGTERM right after the handshake, when the firmware swallows
    what it reads, used to leave both boards calibrating and then active."""
    emu, udp_port = slow_calibration_rig
    proc = _host(emu, udp_port, tmp_path / "run.csv")
    pumps = list(emu.pumps.values())
    if when == "in the discard window":
        _wait(lambda: all(p.firmware.discarding for p in pumps), 30, proc)
    else:
        _wait(lambda: all(p.state == "calibrating" and not p.firmware.discarding
                          for p in pumps), 30, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, (out, err)
    assert "pumps stopped (confirmed)" in err
    assert all(_confirmed_stop(p) for p in pumps), [(p.key, p.state) for p in pumps]
    assert not (tmp_path / "run.csv").exists()  # no run started


@pytest.mark.slow
def test_a_pump_that_never_confirms_exits_3_naming_it(tmp_path, emulated_rig):
    emu, udp_port = emulated_rig
    log = tmp_path / "run.csv"
    proc = _host(emu, udp_port, log, "--set", "firmware.stop_timeout_s=2.0")
    _wait_rows(proc, log, 40)
    emu.pumps[1].stop_answering()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, (out, err)
    lhs = emu.pumps[1]
    assert f"pump {lhs.key} on {lhs.port}: STOP NOT CONFIRMED" in err
    assert "its driver may still be enabled -- cut its power" in err
    assert _confirmed_stop(emu.pumps[2])
    meta = json.loads(sidecar_path(log).read_text())
    assert "STOP NOT CONFIRMED" in meta["end_reason"] and "watchdog fault" in meta["end_reason"]


# ---------------------------------------------------------------------- --model FILE

THREE = Path(fh.__file__).with_name("rig_emulated_three.toml")
EXAMPLES = Path(fh.__file__).resolve().parents[1] / "model" / "examples"


def test_model_option_overrides_the_config_and_is_checked_before_anything_moves(
        tmp_path, capsys):
    from bellowpair.cli import main

    # The pair's rig file with another model: its pumps are not that model's actuators.
    code = main(["rig", "--config", str(EMULATED), "--model",
                 str(EXAMPLES / "three_on_one_axis.toml"), "--log", str(tmp_path / "r.csv"),
                 "--port", "/dev/null"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == (f"bellowpair rig: {EMULATED}: pumps[1].key = 'LHS' is not allowed: "
                   "expected the name of an actuator of the model three_pistons: AAA, BBB, "
                   "CCC (each pump's key is its actuator's name)\n")
    code = main(["emulate", "--model", str(tmp_path / "nope.toml"), "--duration-s", "0"])
    assert code == 2 and "model = " in capsys.readouterr().err
    assert not (tmp_path / "r.csv").exists()


# Wall-clock deadlines in the child (a pty emulator, the loop's watchdog): the real-time
# pass, not beside the CPU-bound tests (a starved child misses its 0.75 s watchdog).
@pytest.mark.realtime
def test_bellowpair_emulate_serves_one_pump_per_actuator_each_by_its_name():
    """`bellowpair emulate` of three pistons in its own process: three ptys, each pump
    found by its actuator's name, each calibrating."""
    import re

    from bellowpair.firmware_host.discovery import discover
    from bellowpair.firmware_host.protocol import DisabledFrame, LegacyAsciiProtocol
    from bellowpair.firmware_host.transport import stop_pumps

    proc = subprocess.Popen([BELLOWPAIR, "emulate", "--config", str(THREE), "--duration-s",
                             "12", "--set", f"position.emulator_port={free_port()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ports = {}
        for _ in range(4):
            m = re.search(r"pump (\w+) \(actuator (\d)\) on (\S+)", proc.stdout.readline())
            if m:
                ports[m.group(1)] = (int(m.group(2)), m.group(3))
        assert ports.keys() == {"AAA", "BBB", "CCC"}
        assert [ports[k][0] for k in ("AAA", "BBB", "CCC")] == [1, 2, 3]
        found = discover([p for _, p in ports.values()][::-1], ["AAA", "BBB", "CCC"],
                         LegacyAsciiProtocol(2526), reset_wait_s=1.2)
        try:
            assert {k: t.port for k, t in found.items()} == {k: p for k, (_, p) in
                                                             ports.items()}
            for t in found.values():
                t.wait_calibration(10.0)
        finally:
            stopped = stop_pumps(found.values())
            assert all(isinstance(f, DisabledFrame) for f in stopped.values())
            for t in found.values():
                t.close(check=False)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert re.search(r"stopped; final state x = \S+ mm, P1 = .* Pa, P2 = .* Pa, P3 = .* Pa",
                         out), out
    finally:
        if proc.poll() is None:
            proc.kill()
