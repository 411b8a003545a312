"""firmware_host.protocol: the legacy frames parse and round-trip, the stream parser
resynchronises and reports malformed bytes (never reusing old values), the encoders refuse
what the firmware would clamp, and the parser survives any bytes (hypothesis)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bellowpair.model.errors import ParameterError
from bellowpair.firmware_host import protocol as P
from bellowpair.firmware_host.errors import FrameError
from bellowpair.firmware_host.protocol import (CalibrationDone, CalibrationFrame,
                                               DisabledFrame, FrameParser, KeyReply,
                                               LimitFrame, StepReply)

# Literal bytes as the firmware sends them (facts: legacy-syringe-protocol.md).
LITERALS = [
    (b"LHS\n", KeyReply("LHS")),
    (b"RHS\r\n", KeyReply("RHS")),
    (b"3952LHS,8512,10233E", CalibrationFrame(3952, "LHS", 8512, 10233)),
    (b"0000LHS,8503,14290E", CalibrationDone(0, "LHS", 8503, 14290)),
    (b"000000RHS,8497,14291E", CalibrationDone(0, "RHS", 8497, 14291)),
    (b"0120,9100,15000E", StepReply(120, 9100, 15000)),
    (b"000120,9100,15000E", StepReply(120, 9100, 15000)),
    (b"-012,8400,15048E", StepReply(-12, 8400, 15048)),
    (b"-00012,8400,15048E", StepReply(-12, 8400, 15048)),
    (b"1234567,0,4294967295E", StepReply(1234567, 0, 4294967295)),
    (b"D LHS,8500,20000E", DisabledFrame("LHS", 8500, 20000)),
    (b"L TOP,-30526,20048E", LimitFrame("TOP", -30526, 20048)),  # 3501.0 mbar, wrapped
    # A key may contain 'E', which also ends frames: the grammar, not a split on 'E', decides.
    (b"ELB\n", KeyReply("ELB")),
    (b"0012ELE,8500,1E", CalibrationFrame(12, "ELE", 8500, 1)),
    (b"D EEE,1,2E", DisabledFrame("EEE", 1, 2)),
]


@pytest.mark.parametrize("data, frame", LITERALS)
def test_literal_frames_parse(data, frame):
    assert P.parse_frame(data) == frame
    assert FrameParser().feed(data) == [frame]


def test_si_properties():
    f = StepReply(120, 9100, 15000)
    assert f.pressure_abs_pa == 91000.0  # 910.0 mbar absolute
    assert f.time_s == 15.0
    c = CalibrationFrame(3952, "LHS", 8512, 10233)
    assert (c.remaining_s, c.pressure_abs_pa, c.time_s) == (3.952, 85120.0, 10.233)
    # The 16-bit field: 3501.0 mbar is sent as -30526; the least pressure it can mean.
    wrapped = LimitFrame("TOP", -30526, 1)
    assert wrapped.wrapped and wrapped.pressure_abs_pa == 350100.0
    assert not f.wrapped


@pytest.mark.parametrize("mbar, field", [(3276.7, 32767), (3276.8, -32768), (3300, -32536),
                                         (7000, 4464), (13000, -1072), (0, 0), (850, 8500)])
def test_the_pressure_field_wraps_as_measured(mbar, field):
    """The reference's table (measured on the running firmware): what a sensor reading
    becomes in a frame, and what the host reads back (a negative field: >= 3276.8 mbar)."""
    dmbar = round(mbar * 10)
    assert P.wrap_pressure_field(dmbar) == field
    frame = P.parse_frame(b"000400,%d,5E" % field)
    assert frame.pressure_dmbar == field
    assert frame.wrapped == (field < 0)
    if field < 0:
        assert frame.pressure_abs_pa >= 327680.0
        assert frame.pressure_abs_pa == (field + 65536) * 10.0
    else:  # an alias (7000 -> 446.4 mbar) looks plausible: a history check's business
        assert frame.pressure_abs_pa == field * 10.0


FRAMES = [f for _, f in LITERALS]


@pytest.mark.parametrize("width", [4, 6])
@pytest.mark.parametrize("frame", FRAMES, ids=repr)
def test_round_trip(frame, width):
    data = P.encode_frame(frame, step_width=width)
    assert P.parse_frame(data) == frame


def test_encoded_widths_are_the_firmwares():
    assert P.encode_frame(StepReply(12, 8500, 7), step_width=4) == b"0012,8500,7E"
    assert P.encode_frame(StepReply(12, 8500, 7), step_width=6) == b"000012,8500,7E"
    assert P.encode_frame(StepReply(-12, 8500, 7), step_width=4) == b"-012,8500,7E"  # %04d
    assert P.encode_frame(CalibrationFrame(40, "LHS", 8500, 7)) == b"0040LHS,8500,7E"
    assert P.encode_frame(CalibrationDone(0, "LHS", 8500, 7), step_width=6) == \
        b"000000LHS,8500,7E"
    assert P.encode_frame(DisabledFrame("LHS", 0, 7)) == b"D LHS,0,7E"


def test_frames_validate_their_fields():
    with pytest.raises(ValueError, match=r"pump key 'LH5' is not three ASCII letters"):
        KeyReply("LH5")
    with pytest.raises(ValueError, match=r"pressure_dmbar = 32768 is outside the signed "
                                         r"16-bit field \[-32768, 32767\]"):
        StepReply(1, 32768, 0)
    with pytest.raises(ValueError, match=r"pressure_dmbar = -32769 is outside"):
        StepReply(1, -32769, 0)
    assert StepReply(1, -1, 0).wrapped
    with pytest.raises(ValueError, match=r"a leading 0 is the done frame"):
        CalibrationFrame(0, "LHS", 1, 1)
    with pytest.raises(ValueError, match=r"zeroes its step count"):
        CalibrationDone(5, "LHS", 1, 1)


def _stream():
    frames = [KeyReply("LHS")] + [CalibrationFrame(r, "LHS", 8500 + r % 7, 1000 + r)
                                  for r in (4000, 3952, 48)]
    frames += [CalibrationDone(0, "LHS", 8500, 5000)]
    frames += [StepReply(s, 9000, 5048 + s) for s in (0, 96, -3, 123456)]
    frames += [DisabledFrame("LHS", 8500, 9000), KeyReply("LHS"), LimitFrame("LHS", -29536, 9)]
    return frames, b"".join(P.encode_frame(f, step_width=6) for f in frames)


def test_byte_at_a_time_gives_the_same_frames():
    frames, data = _stream()
    parser = FrameParser()
    got = []
    for i in range(len(data)):
        got += parser.feed(data[i:i + 1])
    assert got == frames
    assert parser.pending == b""
    assert parser.offset == len(data)


def test_partial_frame_is_kept_between_feeds():
    parser = FrameParser()
    assert parser.feed(b"0012,85") == []
    assert parser.pending == b"0012,85"
    assert parser.feed(b"00,1234E00") == [StepReply(12, 8500, 1234)]
    assert parser.pending == b"00"


MALFORMED = [
    (b"0012,85x0,1234E", r"expected a digit or b',' in the pressure field, got b'x'"),
    (b"0012,8500,12a4E", r"expected a digit or b'E' in the millis field, got b'a'"),
    (b"0012,--850,1234E", r"expected a digit in the pressure field, got b'-'"),
    (b"0012,-32769,1234E", r"implausible pressure field -32769: outside the signed 16-bit "
                           r"field \[-32768, 32767\]"),
    (b"0012,8500E", r"too few fields: expected b',' after the pressure field, got b'E'"),
    (b"0012,8500,1234,5E", r"too many fields: expected b'E' after the millis field"),
    (b"0012,32768,1234E", r"implausible pressure field 32768: outside the signed 16-bit "
                          r"field \[-32768, 32767\]"),
    (b"0012,150001,1234E", r"implausible pressure field 150001"),
    (b"0012,8500,4294967296E", r"implausible millis 4294967296 ms"),
    (b"-012LHS,8500,1E", r"negative number -12 before the key"),
    (b"0012LH5,8500,1E", r"expected a letter of the three-letter key"),
    (b"0012LHS;8500,1E", r"expected b',' after the key, got b';'"),
    (b"D LH,8500,1E", r"expected a letter of the three-letter key after 'D', got b','"),
    (b"LHSX\n", r"expected b'\\n' ending the key line, got b'X'"),
    (b",8500,1E", r"byte b',' cannot start a frame"),
    (b"\x00", r"byte b'\\x00' cannot start a frame"),
    (b"12345678901,8500,1E", r"step count field longer than 10 digits"),
]


@pytest.mark.parametrize("data, message", MALFORMED)
def test_malformed_frames_raise_with_reason_and_offset(data, message):
    with pytest.raises(FrameError, match=message) as info:
        P.parse_frame(data)
    assert info.value.offset == 0
    assert info.value.data and data.startswith(info.value.data)
    # In a stream, the offset counts from the first byte ever fed.
    parser = FrameParser()
    good = b"0001,8500,1E"
    with pytest.raises(FrameError, match=message) as info:
        parser.feed(good + data)
    assert info.value.offset == len(good)
    assert info.value.frames == (StepReply(1, 8500, 1),)  # the frame before is not lost
    assert str(info.value).startswith(f"malformed frame at byte {len(good)}: ")


def test_frame_error_is_a_value_error_with_its_bytes():
    with pytest.raises(ValueError) as info:
        P.parse_frame(b"0012,85x0,1234E")
    err = info.value
    assert isinstance(err, FrameError)
    assert err.reason.startswith("expected a digit or b','")
    assert err.data.startswith(b"0012,85")


def test_incomplete_or_several_frames_are_not_one_frame():
    with pytest.raises(FrameError, match=r"incomplete frame"):
        P.parse_frame(b"0012,8500,1234")
    with pytest.raises(FrameError, match=r"2 frames where one was expected"):
        P.parse_frame(b"1,2,3E1,2,3E")


def test_never_reuses_previous_values():
    """The original host, on a frame it could not parse, silently reused the previous
    values.  Here a malformed frame yields an error and no frame, however it is fed."""
    parser = FrameParser()
    assert parser.feed(b"0100,8500,1000E") == [StepReply(100, 8500, 1000)]
    with pytest.raises(FrameError, match="pressure field") as info:
        parser.feed(b"0200,85x0,1048E")
    assert info.value.frames == ()
    # Nothing is left that could turn into a frame with old or mixed values...
    assert parser.feed(b"") == []
    # ...and the next good frame comes with its own values.
    assert parser.feed(b"0300,8600,1096E") == [StepReply(300, 8600, 1096)]
    items = FrameParser().feed_items(b"0100,8500,1000E0200,85x0,1048E0300,8600,1096E")
    assert [type(i) for i in items] == [StepReply, FrameError, StepReply]
    assert items[2] == StepReply(300, 8600, 1096)


def test_garbage_then_a_valid_frame_resynchronises():
    garbage = b"\xff\x00garbage!"
    items = FrameParser().feed_items(garbage + b"0012LHS,8500,1234E")
    assert len(items) == 2
    err, frame = items
    assert isinstance(err, FrameError) and err.data == garbage and err.offset == 0
    assert err.reason == "byte b'\\xff' cannot start a frame"
    assert frame == CalibrationFrame(12, "LHS", 8500, 1234)
    # feed() raises at the garbage and returns the frame on the next call.
    parser = FrameParser()
    with pytest.raises(FrameError, match=r"cannot start a frame"):
        parser.feed(garbage + b"0012LHS,8500,1234E")
    assert parser.feed() == [CalibrationFrame(12, "LHS", 8500, 1234)]


@pytest.mark.parametrize("truncated, following", [
    (b"0012,85", b"0013,8500,1234E"),      # the digits glue on: "850013"
    (b"0012LHS,85", b"0011LHS,8500,1234E"),
    (b"000120,9100,150", b"000130,9100,15048E"),
    (b"0012LHS", b"0011LHS,8500,1234E"),
    (b"0012,8500,1234", b"D LHS,8500,1300E"),
])
def test_a_truncated_frame_is_an_error_not_a_wrong_frame(truncated, following):
    items = FrameParser().feed_items(truncated + following + b"0001,8500,9E")
    errors = [i for i in items if isinstance(i, FrameError)]
    frames = [i for i in items if not isinstance(i, FrameError)]
    assert errors and errors[0].offset == 0
    # Only genuine frames come out: the following one if the cut left it intact, the last.
    assert frames[-1] == StepReply(1, 8500, 9)
    assert set(frames[:-1]) <= {P.parse_frame(following)}


def test_a_number_cut_by_an_error_is_not_read_as_a_number():
    # 14 digits: after the error at the 11th, "1234,8500,1E" must not become a StepReply.
    items = FrameParser().feed_items(b"12345678901234,8500,1E")
    assert all(isinstance(i, FrameError) for i in items)
    # The same when the digits arrive after the error was reported.
    parser = FrameParser()
    first = parser.feed_items(b"123456789012")
    assert [type(i) for i in first] == [FrameError]
    rest = parser.feed_items(b"34,8500,1E0001,8500,9E")
    assert [i for i in rest if not isinstance(i, FrameError)] == [StepReply(1, 8500, 9)]


@pytest.mark.parametrize("chunks", [
    (b"0000,8", b"0100,8500,679E", b"D LHS,8500,680E"),   # cut, run into the next, a stop
    (b"0000,8", b"0100,8500,679ED LHS,8500,680E"),
    (b"0000,8", b"0100,-25536,679E", b"D LHS,8500,680E"),  # a wrapped (negative) field
    (b"0000,", b"0100,8500,679E", b"D LHS,8500,680E"),
])
def test_the_rest_of_a_cut_reply_does_not_swallow_the_next_frame(chunks):
    # A reply cut short and run into the next one is one error; the D frame after it (the
    # stop's confirmation) comes out intact.  (It was read as '679ED LHS,...', malformed,
    # and the stop looked unconfirmed.)
    parser = FrameParser()
    items = [i for chunk in chunks for i in parser.feed_items(chunk)]
    assert [type(i) for i in items] == [FrameError, DisabledFrame]
    assert items[-1] == DisabledFrame("LHS", 8500, 680) and parser.pending == b""


def test_frame_length_limit():
    parser = FrameParser(max_frame_len=12)
    with pytest.raises(FrameError, match=r"frame longer than 12 bytes without a terminator"):
        parser.feed(b"0012LHS,8500,1234E")
    assert FrameParser(max_frame_len=18).feed(b"0012LHS,8500,1234E") == \
        [CalibrationFrame(12, "LHS", 8500, 1234)]


def test_pressure_bounds_follow_from_the_field():
    """Negative fields are wrapped readings, not malformed; the upper bound may be lowered,
    never raised above what the 16-bit field can carry."""
    assert FrameParser().feed(b"1,-32768,1E1,32767,2E") == [StepReply(1, -32768, 1),
                                                           StepReply(1, 32767, 2)]
    with pytest.raises(FrameError, match=r"outside the signed 16-bit field \[-32768, 20000\]"):
        FrameParser(max_pressure_dmbar=20_000).feed(b"1,20001,1E")
    with pytest.raises(ValueError, match=r"max_pressure_dmbar = 40000 must be in \[0, 32767\]"):
        FrameParser(max_pressure_dmbar=40_000)


# ------------------------------------------------------------------------------ encoders

def test_host_encoders():
    assert P.encode_key("LHS") == b"LHS\n"
    assert P.encode_close() == b"SClosed\n"
    assert P.encode_step_target(10, max_steps=16000) == b"S0010\n"
    assert P.encode_step_target(1234, max_steps=16000) == b"S1234\n"
    assert P.encode_step_target(15999, max_steps=16000) == b"S15999\n"


@pytest.mark.parametrize("steps, message", [
    (9, r"step target 9 is outside \[10, 16000\] steps \(the firmware would clamp it\)"),
    (-5, r"step target -5 is outside \[10, 16000\]"),
    (16001, r"step target 16001 is outside \[10, 16000\]"),
])
def test_step_targets_outside_the_range_are_refused(steps, message):
    with pytest.raises(ValueError, match=message):
        P.encode_step_target(steps, max_steps=16000)


@pytest.mark.parametrize("steps", [12.0, True, "12", None])
def test_step_targets_must_be_integers(steps):
    with pytest.raises(TypeError, match=r"is not an integer"):
        P.encode_step_target(steps, max_steps=16000)


def test_encode_key_refuses_bad_keys():
    for key in ("LH", "LHSX", "LH1", "lh?", ""):
        with pytest.raises(ValueError, match=r"is not three ASCII letters"):
            P.encode_key(key)


# ------------------------------------------------------------------------------ the seam

def test_legacy_protocol_requests():
    proto = P.LegacyAsciiProtocol(max_steps=400)
    assert isinstance(proto, P.PumpProtocol)
    # The probe is the stop request: a handshake-state board answers it with its key, a live
    # one (active or calibrating) is stopped by it -- '?' would be a step request to 10.
    assert proto.probe_request() == b"SClosed\n"
    assert proto.start_request("RHS") == b"RHS\n"
    assert proto.step_request(400) == b"S0400\n"
    assert proto.stop_request() == b"SClosed\n"
    assert (proto.baudrate, proto.reset_wait_s, proto.resend_interval_s) == (115200, 2.0, 0.5)
    with pytest.raises(ValueError, match=r"step target 401 is outside \[10, 400\]"):
        proto.step_request(401)
    parser = proto.new_parser()
    assert isinstance(parser, P.StreamParser)
    assert parser.feed_items(b"RHS\n") == [KeyReply("RHS")]
    assert P.LegacyAsciiProtocol(100, reset_wait_s=0.1).reset_wait_s == 0.1


def test_legacy_protocol_refuses_a_range_the_firmware_would_clamp():
    with pytest.raises(ValueError, match=r"min_steps = 5 is below the firmware's floor of 10"):
        P.LegacyAsciiProtocol(max_steps=400, min_steps=5)
    with pytest.raises(ValueError, match=r"max_steps = 8 is below min_steps = 10"):
        P.LegacyAsciiProtocol(max_steps=8)


@pytest.mark.parametrize("kwargs, message", [
    ({"stop_timeout_s": True},
     r"stop_timeout_s = True is not allowed: expected a real number > 0 s"),
    ({"reset_wait_s": "0.5"},
     r"reset_wait_s = '0.5' is not allowed: expected a real number >= 0 s"),
    ({"resend_interval_s": 0.0}, r"resend_interval_s = 0.0 is not allowed: expected > 0 s"),
    ({"quiet_after_key_s": -1}, r"quiet_after_key_s = -1 is not allowed: expected >= 0 s"),
    ({"trailing_reply_s": float("inf")},
     r"trailing_reply_s = inf is not allowed: expected a finite real number >= 0 s"),
    ({"max_pressure_dmbar": 30000.9},
     r"max_pressure_dmbar = 30000.9 is not allowed: expected an integer in \[0, 32767\] dmbar"),
    ({"max_pressure_dmbar": 40000},
     r"max_pressure_dmbar = 40000 is not allowed: expected in \[0, 32767\] dmbar"),
    ({"max_frame_len": 64.0}, r"max_frame_len = 64.0 is not allowed: expected an integer >= 2"),
    ({"min_steps": 10.0}, r"min_steps = 10.0 is not allowed: expected an integer"),
    ({"min_steps": True}, r"min_steps = True is not allowed: expected an integer"),
])
def test_legacy_protocol_validates_its_settings_with_the_shared_validators(kwargs, message):
    with pytest.raises(ParameterError, match=message):
        P.LegacyAsciiProtocol(400, **kwargs)


def test_legacy_protocol_accepts_numpy_numbers_as_canonical_types():
    proto = P.LegacyAsciiProtocol(np.int64(400), stop_timeout_s=np.float32(0.25),
                                  max_pressure_dmbar=np.int16(20_000))
    assert (type(proto.max_steps), type(proto.stop_timeout_s),
            type(proto.max_pressure_dmbar)) == (int, float, int)
    assert (proto.max_steps, proto.stop_timeout_s) == (400, 0.25)
    with pytest.raises(ParameterError, match=r"max_steps = 400.0 is not allowed"):
        P.LegacyAsciiProtocol(400.0)


def test_the_seam_requires_every_method():
    class Half(P.PumpProtocol):
        name = "half"

        def new_parser(self):
            return FrameParser()

    with pytest.raises(TypeError, match=r"abstract"):
        Half()


# ------------------------------------------------------------------------------ properties

def _drain_raising(parser, data):
    """feed() until everything queued is out, collecting frames and errors."""
    frames, errors = [], []
    while True:
        try:
            frames += parser.feed(data)
            return frames, errors
        except FrameError as err:
            frames += err.frames
            errors.append(err)
            data = b""


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_feed_raises_only_frame_error(data):
    frames, errors = _drain_raising(FrameParser(), data)
    assert all(isinstance(f, (KeyReply, CalibrationFrame, CalibrationDone, StepReply,
                              DisabledFrame, LimitFrame)) for f in frames)
    for err in errors:
        assert err.data and 0 <= err.offset < len(data)


# Bytes that look like frames: the alphabet of the protocol, plus a little else.
_ALPHABET = st.sampled_from(list(b"0123456789,ELHSD -\r\n+xE") + [0, 255])


@settings(max_examples=400, deadline=None)
@given(st.lists(_ALPHABET, max_size=120).map(bytes),
       st.lists(st.integers(1, 30), max_size=20))
def test_fuzz_frames_do_not_depend_on_chunking(data, cuts):
    whole = [i for i in FrameParser().feed_items(data) if not isinstance(i, FrameError)]
    parser, got, pos = FrameParser(), [], 0
    for n in cuts + [len(data)]:
        got += [i for i in parser.feed_items(data[pos:pos + n])
                if not isinstance(i, FrameError)]
        pos += n
    assert got == whole


_keys = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ", min_size=3, max_size=3)
_p = st.integers(P.MIN_PRESSURE_FIELD, P.MAX_PRESSURE_DMBAR)
_t = st.integers(0, P.MAX_MILLIS_MS)
_frames = st.one_of(
    st.builds(KeyReply, _keys),
    st.builds(CalibrationFrame, st.integers(1, 9999), _keys, _p, _t),
    st.builds(CalibrationDone, st.just(0), _keys, _p, _t),
    st.builds(StepReply, st.integers(-99999, 9_999_999), _p, _t),
    st.builds(DisabledFrame, _keys, _p, _t),
    st.builds(LimitFrame, _keys, _p, _t),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_frames, max_size=12), st.sampled_from([4, 6]), st.data())
def test_valid_streams_parse_back_under_any_chunking(frames, width, data):
    stream = b"".join(P.encode_frame(f, step_width=width) for f in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    parser, got, last = FrameParser(), [], 0
    for cut in cuts + [len(stream)]:
        got += parser.feed(stream[last:cut])
        last = cut
    assert got == frames
    assert parser.pending == b""
