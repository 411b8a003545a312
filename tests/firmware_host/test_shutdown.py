"""firmware_host.shutdown: the pumps' confirmed stop (stop_all, unconfirmed_stops), Ctrl-C and
SIGTERM deferred where a stop or a log row must not be split, SIGTERM raised as Terminated."""

import logging
import os
import signal
import time
from pathlib import Path

import pytest

import bellowpair.firmware_host as fh
from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.shutdown import (Terminated, install_sigterm, interrupts_deferred,
                                              sigterm_raises,
                                               stop_all, unconfirmed_stops)

EMULATED = Path(fh.__file__).with_name("rig_emulated.toml")
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)


def _config():
    return load_config(EMULATED, {"syringe.start_steps": 200, "safety.watchdog_s": 0.3,
                                  "control.start_hold_s": 0.3, "setpoint.schedule": "0"})


def test_stop_all_tells_every_pump_before_waiting_for_any(tmp_path):
    """The order of the stop: SClosed to all, then the confirmations -- a pump that never
    confirms must not delay the other's stop; it is reported, and the ports are closed."""
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig
    from bellowpair.firmware_host.protocol import LegacyAsciiProtocol
    from bellowpair.firmware_host.discovery import discover
    from bellowpair.firmware_host.transport import SerialTransport

    config = _config()
    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200)
    proto = LegacyAsciiProtocol(config.syringe.max_steps, stop_timeout_s=3.0)
    pumps = discover(list(sim.ports.values()), ["LHS", "RHS"], proto, clock=sim.clock,
                     **DISCOVERY)
    SerialTransport.wait_calibrations(list(pumps.values()), 30.0)
    sim.pumps["LHS"].stop_answering()
    confirmed_at = []
    rhs = sim.pumps["RHS"]
    t0 = sim.now_s
    for dt in [k * 0.01 for k in range(1, 300)]:  # note when RHS is stopped, in rig time
        sim.at(t0 + dt, lambda: confirmed_at.append(sim.now_s)
               if rhs.state == "handshake" and not confirmed_at else None)
    stopped = stop_all(pumps.values())
    assert stopped == {f"LHS on {pumps['LHS'].port}": None,
                       f"RHS on {pumps['RHS'].port}": pumps["RHS"].stop_confirmation}
    assert confirmed_at and confirmed_at[0] - t0 < 0.5  # not after LHS's 3 s
    assert sim.now_s - t0 >= 3.0  # LHS was tried for its whole bound
    assert pumps["LHS"].stop_error is not None and pumps["RHS"].stop_error is None
    assert not pumps["LHS"].is_open and not pumps["RHS"].is_open
    assert unconfirmed_stops(pumps.values()) == [pumps["LHS"].stop_error]
    assert "STOP NOT CONFIRMED" in str(pumps["LHS"].stop_error)


def test_interrupts_during_the_stop_are_noted_not_raised(caplog):
    with caplog.at_level(logging.WARNING, logger="bellowpair.firmware_host.shutdown"):
        with interrupts_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
    assert "2 interrupt(s) during the stop" in caplog.text
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_interrupt_inside_a_log_write_is_raised_after_it():
    done = []
    with pytest.raises(Terminated, match="SIGTERM"):
        with interrupts_deferred(reraise=True):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            done.append("row written and counted")
    assert done == ["row written and counted"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_sigterm_raises_terminated_once_installed_and_is_restored():
    previous = install_sigterm()
    try:
        with pytest.raises(Terminated, match="SIGTERM") as err:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        assert isinstance(err.value, KeyboardInterrupt)  # stopped like Ctrl-C
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert signal.getsignal(signal.SIGTERM) is previous


def test_sigterm_raises_only_inside_the_block():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated, match="SIGTERM"):
        with sigterm_raises():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGTERM) is before  # restored, also after the raise


def test_stop_all_of_pumps_never_started_sends_nothing_and_closes_them(tmp_path):
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig
    from bellowpair.firmware_host.protocol import LegacyAsciiProtocol
    from bellowpair.firmware_host.discovery import discover

    config = _config()
    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200)
    pumps = discover(list(sim.ports.values()), ["LHS", "RHS"],
                     LegacyAsciiProtocol(config.syringe.max_steps), clock=sim.clock,
                     activate=False, **DISCOVERY)
    sent = {k: list(p.received) for k, p in sim.pumps.items()}
    assert stop_all(pumps.values()) == {f"{k} on {p.port}": None for k, p in pumps.items()}
    assert {k: list(p.received) for k, p in sim.pumps.items()} == sent
    assert unconfirmed_stops(pumps.values()) == []
    assert not any(p.is_open for p in pumps.values())
