"""The emulator's position stream over real UDP on loopback: publisher -> source."""

import socket
import time

import numpy as np
import pytest

from bellowpair.model.errors import ParameterError
from bellowpair.firmware_host.position import PositionSample, PositionUnavailable
from bellowpair.firmware_host.udp_position import (DATAGRAM, PositionStaleError, UdpPosition,
                                                   UdpPositionPublisher, decode_position,
                                                   encode_position)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def test_datagram_round_trip_and_refusals():
    data = encode_position(7, 1.25, -3e-4)
    assert len(data) == DATAGRAM.size == 32
    assert decode_position(data) == (7, 1.25, -3e-4)
    with pytest.raises(ValueError, match="31 bytes: expected 32"):
        decode_position(data[:-1])
    with pytest.raises(ValueError, match="expected b'BPPS'"):
        decode_position(b"XXXX" + data[4:])
    with pytest.raises(ValueError, match="finite"):
        encode_position(1, float("nan"), 0.0)


def test_a_published_position_arrives_with_its_timestamp():
    port = free_port()
    state = {"t": 0.0}

    def read():
        state["t"] += 0.01
        return state["t"], 1e-3 * state["t"]

    source = UdpPosition("127.0.0.1", port, stale_after_s=0.5)
    try:
        with pytest.raises(PositionUnavailable, match="no position frame received yet"):
            source.read()
        with UdpPositionPublisher(read, "127.0.0.1", port, rate_hz=200):
            assert wait_for(lambda: source.frames >= 10)
            s1 = source.read()
            assert s1.x_m == pytest.approx(1e-3 * s1.t_s)
            assert wait_for(lambda: source.read().t_s > s1.t_s)
            assert source.read().frame > s1.frame
    finally:
        source.close()


def test_stale_and_malformed():
    port = free_port()
    source = UdpPosition("127.0.0.1", port, stale_after_s=0.05)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sender.sendto(b"garbage", ("127.0.0.1", port))
        sender.sendto(encode_position(1, 10.0, 2e-4), ("127.0.0.1", port))
        assert wait_for(lambda: source.frames == 1 and source.malformed == 1)
        assert "7 bytes" in source.last_malformed
        assert source.read().x_m == 2e-4
        # An older timestamp is not taken as news.
        sender.sendto(encode_position(2, 9.0, 5e-4), ("127.0.0.1", port))
        time.sleep(0.02)
        assert source.read().x_m == 2e-4
        time.sleep(0.08)
        with pytest.raises(PositionStaleError, match=r"is 0\.\d+ s old \(limit 0\.05 s\)"):
            source.read()
    finally:
        sender.close()
        source.close()
    # The port is free again.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))


def test_datagrams_from_another_sender_are_refused():
    port = free_port()
    source = UdpPosition("127.0.0.1", port, stale_after_s=1.0, sender="127.0.0.2")
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(("127.0.0.1", 0))
    expected = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    expected.bind(("127.0.0.2", 0))  # the whole 127/8 is loopback on Linux
    try:
        stray.sendto(encode_position(1, 5.0, 9e-4), ("127.0.0.1", port))
        assert wait_for(lambda: source.malformed == 1)
        assert source.last_malformed == "a datagram from 127.0.0.1, not from 127.0.0.2"
        with pytest.raises(PositionUnavailable):
            source.read()
        expected.sendto(encode_position(1, 1.0, 2e-4), ("127.0.0.1", port))
        assert wait_for(lambda: source.frames == 1)
        assert source.read().x_m == 2e-4
    finally:
        stray.close()
        expected.close()
        source.close()


@pytest.mark.parametrize("value, message", [
    (True, r"stale_after_s = True is not allowed: expected a real number > 0 s"),
    ("0.1", r"stale_after_s = '0.1' is not allowed: expected a real number > 0 s"),
    (0, r"stale_after_s = 0 is not allowed: expected > 0 s"),
    (float("inf"), r"stale_after_s = inf is not allowed: expected a finite real number > 0 s"),
])
def test_stale_after_s_is_validated_by_the_shared_validators(value, message):
    with pytest.raises(ParameterError, match=message):
        UdpPosition("127.0.0.1", free_port(), stale_after_s=value)


def test_stale_after_s_accepts_a_numpy_float_as_a_float():
    source = UdpPosition("127.0.0.1", free_port(), stale_after_s=np.float32(0.5))
    try:
        assert type(source.stale_after_s) is float and source.stale_after_s == 0.5
    finally:
        source.close()


@pytest.mark.parametrize("args, message", [
    ((True, False, True), r"PositionSample.t_s = True is not allowed: expected a real number"),
    ((0.0, "1e-3", 0.0), r"PositionSample.x_m = '1e-3' is not allowed: expected a real number"),
    ((0.0, 0.0, float("nan")),
     r"PositionSample.received_s = nan is not allowed: expected a finite real number"),
])
def test_position_sample_refuses_what_is_not_a_finite_real(args, message):
    with pytest.raises(ParameterError, match=message):
        PositionSample(*args)


def test_position_sample_takes_numpy_reals_as_floats():
    sample = PositionSample(np.float32(1.5), np.float64(2e-4), np.int64(3), frame=7)
    assert (sample.t_s, sample.x_m, sample.received_s, sample.frame) == (1.5, 2e-4, 3.0, 7)
    assert {type(sample.t_s), type(sample.x_m), type(sample.received_s)} == {float}
