"""The host loop with OptiTrack's path end to end: the emulator's payload position goes out as
NatNet frames built byte for byte (the encoder and fake Motive of test_natnet_source), over
real UDP on loopback, into the real natnet client; the loop runs on real pseudo-terminals.
When the stream stops, the loop stops the pumps."""

import threading
import time
from pathlib import Path

import pytest
from test_natnet_source import FakeMotive, Marker, frame

import bellowpair.firmware_host as fh
from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.emulator.plant import make_rig_emulator
from bellowpair.firmware_host.natnet_source import NatNetPosition
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.rig import Rig

EMULATED = Path(fh.__file__).with_name("rig_emulated.toml")
VERSION = (3, 1, 0, 0)
BASE_M = 0.100  # the markers are 100 mm apart at x = 0


class Tracker:
    """Streams the emulator's x as the distance between markers 1 and 2, at 120 Hz."""

    def __init__(self, motive: FakeMotive, emu, stop_after_s: float):
        self.motive, self.emu, self.stop_after_s = motive, emu, stop_after_s
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _run(self):
        t0 = time.monotonic()
        while not self._stop.is_set():
            t, x = self.emu.position_m()
            if time.monotonic() - t0 < self.stop_after_s and self.motive.client_addr:
                self.motive.send(frame(VERSION, self.sent + 1, t, markers=[
                    Marker(1, (0.0, 0.0, 0.0)), Marker(2, (0.0, BASE_M + x, 0.0))]))
                self.sent += 1
            self._stop.wait(1 / 120)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)


@pytest.mark.slow
def test_the_loop_reads_natnet_and_stops_the_pumps_when_the_stream_stops(tmp_path):
    config = load_config(EMULATED, {
        "position.source": "natnet", "position.server_address": "127.0.0.1",
        "position.local_address": "127.0.0.1", "position.marker_ids": [1, 2],
        "position.zero_offset_mm": BASE_M * 1e3, "position.stale_after_s": 0.1,
        "setpoint.schedule": "0:0.0005", "control.start_hold_s": 0.3})
    emu = make_rig_emulator(config, boot_s=0.05, stable_ms=200).start()
    motive = FakeMotive(VERSION)
    # Stream long enough for discovery, calibration, pre-fill, hold and ~3 s of control.
    tracker = Tracker(motive, emu, stop_after_s=9.0).start()
    try:
        source = NatNetPosition(config.position, command_port=motive.command_port)
        with Rig(config, position=source, ports=list(emu.ports.values()),
                 discovery=dict(reset_wait_s=0.05, resend_interval_s=0.1),
                 calibration_timeout_s=5.0) as rig:
            result = rig.run(tmp_path / "run.csv", duration_s=60.0)
    finally:
        tracker.close()
        motive.close()
        emu.stop()
    assert result.status == "fault" and result.fault.kind == "position", result.message
    assert "natnet" in result.message.lower() or "old" in result.message
    assert all(b"SClosed" in p.received for p in emu.pumps.values())
    data = read_log(tmp_path / "run.csv").control_only()
    assert data.n_rows > 20
    # The loop's x is the markers' distance minus the offset: the emulator's x, to within
    # the stream's float32 (~4 nm at 0.1 m) and the 120 Hz frame age (~8 ms of motion).
    assert abs(data["x"]).max() < 5e-3
    assert data["x"][-1] > 0  # on its way to x* = 0.5 mm
