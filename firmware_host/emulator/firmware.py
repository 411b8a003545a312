"""A protocol-level emulator of one legacy syringe-pump firmware: the firmware's state machine
(:class:`LegacyFirmware`, driven by explicit times) and its pseudo-terminal host
(:class:`LegacyFirmwareEmulator`, real time, in a thread).

:class:`LegacyFirmware` is the firmware's side of the protocol byte for byte (see
:mod:`~bellowpair.firmware_host.protocol`), as measured on the running newer firmware
(version 2 of the protocol reference: the firmware built unchanged and run on a simulated
ATmega2560, every byte on its serial line logged with its time).  It does no I/O and reads
no clock: whoever drives it says what time it is (:meth:`~LegacyFirmware.on_open`,
:meth:`~LegacyFirmware.on_bytes`, :meth:`~LegacyFirmware.advance`, ...) and receives its output
through a sink, with the time the bytes are fully on the wire (115200 baud, 10 bits a byte:
the UART's timing is a delivery delay, not a pause of the firmware).  Two drivers use it:

- :class:`LegacyFirmwareEmulator` -- a real pseudo-terminal and a thread on the monotonic
  clock; a host opens :attr:`~LegacyFirmwareEmulator.port` with pyserial as it would open
  ``/dev/ttyACM0``;
- :mod:`~bellowpair.firmware_host.emulator.world` -- simulated time, in-process ports.

There is no physics here: the pressure is whatever :attr:`~LegacyFirmware.pressure_dmbar` is
set to.  The firmware has two positions: its printed step count (:attr:`~LegacyFirmware.steps`)
and the plunger's physical position (:meth:`~LegacyFirmware.plunger_steps`, on a fixed axis:
continuous across the count's resets, and apart from the count once pulses were sent with
the driver off), which a physics coupling reads.

The two firmware versions differ as :data:`EARLIER` and :data:`NEWER` say (see
:class:`FirmwareVariant`).  What the board does on the port, as emulated:

- Opening the port resets the board (DTR; ``reset_on_open``): for ``boot_s`` it drops every
  byte (the bootloader and the sensor set-up), then waits for its handshake.  With
  ``reset_on_open=False`` (an adapter that does not pulse DTR, a host restarted after a
  crash) the board boots once, at ``t0_s``, and an opening finds it as it is: live.
- Closing the port is not noticed: the firmware carries on (the newer firmware's "port
  closed" check is always false on these boards), its driver enabled; what it sends while
  the port is shut is lost.
- Handshake state: any non-empty line is answered with ``KEY\\n`` at once; the line equal to
  the key enables the driver.  The newer firmware then reads and discards one more line,
  waiting up to ``discard_s`` (1 s, Arduino's per-byte ``Stream`` timeout) for it: a repeated
  key or an ``SClosed`` sent in that second is swallowed unanswered; bytes after that line
  stay queued.  With nothing sent, the first calibration frame comes about 1.015 s after the
  echo (measured: 1.014 s), then one per tick.
- Calibration (newer, measured): on every 20.83 Hz tick the firmware reads the pressure ``P``
  and moves the plunger at ``calibration_rate_steps_per_s`` (41.7 steps/s, ~2 steps a tick,
  whatever the source asks for): the count decreases (fluid out) while ``P >= 840 mbar``,
  increases while ``P <= 830 mbar``, and stops while ``830 < P < 840 mbar``.  The stable
  countdown (``stable_ms``) starts the first time ``P`` is in that stop band and from then
  counts down, by the time since the previous tick, on every tick with ``P <= 860 mbar``;
  it is never restarted (it pauses above 860 mbar).  ``RRRRKEY,PPPP,TTTTE`` per tick
  (``RRRR`` the remaining ms, ``4000`` until the countdown starts); at 0 the count is set to
  0 and ``SSSSKEY,PPPP,TTTTE`` sent (``000000LHS,8398,25707E``).  Serial input is consumed one
  byte a tick; a completed ``SClosed`` is answered with the tick's calibration frame then
  ``D KEY,PPPP,TTTTE`` (``4000LHS,9893,3681ED LHS,9893,3682E``), the driver is disabled and
  the firmware is back in its handshake state; other lines are ignored.  The count may go
  negative (``-00400``).
  Earlier firmware (as documented before the measurements): no motion; the countdown runs
  while ``|P - set_point_dmbar| <= band_dmbar`` and restarts when it leaves; lines are read
  at once.
- Active (newer): one line serviced a tick, the reply written ``reply_delay_s`` (15 ms, after
  the pressure reading) after the tick; now and then (``slip_probability``, measured 13 of
  2665 cycles) a tick is missed and the line waits a tick more.  ``S<n>`` (Arduino's
  ``String.toInt``: the leading integer, else 0) is clamped to ``[min_steps, max_steps]``
  (``maxSteps`` 2526: ``S9999`` -> ``002526,...``) and answered ``%06d,P,TE`` with the count
  *before* the new move; so is any other non-empty line (target: ``toInt`` of the text after
  its first character, ``M`` -> 10).  An empty line is answered with the count (the target
  unchanged) and makes the next line be lost, unanswered.  ``SClosed`` disables the driver
  and is answered ``D KEY,P,TE`` followed at once by a step reply
  (``D LHS,9398,48220E000400,9398,48220E``); then the handshake state.  The count moves
  towards its target spread over one tick, at most ``max_step_rate_hz`` (62 steps a tick,
  ~1300 steps/s: ``S1000`` from 500 is at ~810 after 5 ticks).
  Earlier: lines answered as soon as read, ``%04d`` counts, non-``S`` lines ignored.
- Pressure field: the sensor value (clamped to ``[0, 14 bar]``) times 10, printed as a signed
  16-bit integer (:func:`~bellowpair.firmware_host.protocol.wrap_pressure_field`: 3300 mbar
  -> ``-32536``, 7000 mbar -> ``4464``), both variants.
- Faults.  Earlier firmware: above 3500 mbar absolute (the sensor value), or on
  :meth:`~LegacyFirmware.trigger_limit`, it enters its fault state, sends nothing more on
  its own and answers every line with ``L KEY,...E``.  Newer firmware (measured): no
  over-pressure check; a limit switch (seen once the output of a tick in progress is out)
  freezes the board for ``limit_freeze_s`` (0.43 s: no serial service, no frames, no ticks;
  what arrives meanwhile is kept) with its ``millis()`` stopped (it falls
  ``limit_clock_loss_s``, 0.41 s, behind), backs the plunger ``limit_backoff_steps`` (800
  steps, 2 mm) off meanwhile, disables the driver, and then sends the count back up to its
  target with the driver off: the count returns to the target, the plunger stays 2 mm back
  (a reply right after the freeze shows the count 800 back, ``-00400`` from 400).

Fault injection (both drivers): ``send_raw`` (garbage), ``truncate_next_frame``,
``stop_answering``/``resume_answering`` (a hung board), ``trigger_limit``, the pressure, and
``close_port`` (the device vanishes: the firmware is ``"stopped"``).

Not emulated: a partial line is serviced only once its newline has arrived (the firmware's
read would wait for it); what the sensor reads beyond 14 bar is taken as 14 bar.

The pty driver is POSIX only (``os.openpty``); the core is not.
"""

from __future__ import annotations

import collections
import errno
import heapq
import itertools
import math
import os
import random
import re
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import flag, integer, real
from bellowpair.firmware_host.protocol import (BAUDRATE, FIRMWARE_MIN_STEPS, CalibrationDone,
                                               CalibrationFrame, DisabledFrame, KeyReply,
                                               LimitFrame, StepReply, check_key, encode_frame,
                                               wrap_pressure_field)

__all__ = ["FirmwareView", "FirmwareVariant", "EARLIER", "NEWER", "VARIANTS", "TICK_HZ",
           "SENSOR_MAX_DMBAR", "TIMING_RECORDS", "FIRMWARE_OPTIONS", "resolve_variant",
           "LegacyFirmware", "LegacyFirmwareEmulator"]

#: The firmware's sample rate: a 125 Hz timer divided by 6 (a 48 ms tick).
TICK_HZ = 125.0 / 6.0
#: The MS5803-14BA's full scale, 14 bar [0.1 mbar absolute]: the emulated sensor saturates
#: there (the field it is printed in wraps far below, at 3276.8 mbar).
SENSOR_MAX_DMBAR = 140_000
#: How many of its latest reads and writes a :class:`LegacyFirmwareEmulator` keeps in its
#: :attr:`~LegacyFirmwareEmulator.timing` (27 s of a 300 Hz loop's exchanges, ~2 MB).
TIMING_RECORDS = 16_384


@dataclass(frozen=True)
class FirmwareVariant:
    """What distinguishes one firmware version from the other.

    Attributes
    ----------
    name : str
    step_width : int
        Zero-padded width of printed step counts (``%04d`` / ``%06d``).
    max_step_rate_hz : float
        Step-rate limit [steps/s] (newer, measured: 62 steps a tick, 1291.7 steps/s).
    serial_on_tick : bool
        Once started, serial input is serviced on the tick only: one byte a tick during
        calibration, one line a tick in the active phase (the newer firmware); else lines are
        serviced as soon as they are read.
    over_pressure_dmbar : int or None
        Fault above this absolute sensor value [0.1 mbar]; None: the check is disabled.
    limit_faults : bool
        A limit switch enters the fault state (``L`` frames); else it freezes the board and
        backs the plunger off (``limit_*`` options of :class:`LegacyFirmware`).
    max_steps : int
        The firmware's ``maxSteps`` [steps] (newer, measured: 2526).
    handshake_discard_s : float
        After the key echo, read and discard one line, waiting this long for it [s]
        (0: no discard).
    calibration_band_dmbar : tuple of int, or None
        ``(low, high)`` [0.1 mbar absolute]: the calibration motion stops while
        ``low < P < high`` and the stable countdown starts there; None: the earlier
        set-point band (``set_point_dmbar`` +- ``band_dmbar``, restarted when left).
    calibration_count_max_dmbar : int or None
        Once started, the countdown runs on ticks with ``P <=`` this [0.1 mbar absolute] and
        is never restarted (with ``calibration_band_dmbar``).
    calibration_rate_steps_per_s : float
        Calibration motion [steps/s] (newer, measured: 125/3, ~2 steps a tick); 0: the
        calibration does not move the plunger.
    calibrated_pressure_dmbar : int
        Default sensor reading [0.1 mbar absolute]: one at which calibration completes
        without motion.
    reply_delay_s : float
        A tick's output is written this long after the tick [s] (the pressure reading).
    slip_probability : float
        Chance that a tick with a line to service misses it (the line waits a tick).
    any_line_is_step_request : bool
        Any non-empty line in the active phase is answered as ``S<n>`` (else ignored).
    empty_line_loses_next : bool
        An empty line in the active phase is answered with a step reply and the next line
        is dropped.
    step_reply_after_d : bool
        ``SClosed`` in the active phase is answered with ``D`` and then a step reply.
    """

    name: str
    step_width: int
    max_step_rate_hz: float
    serial_on_tick: bool
    over_pressure_dmbar: int | None
    limit_faults: bool
    max_steps: int = 16_000
    handshake_discard_s: float = 0.0
    calibration_band_dmbar: tuple | None = None
    calibration_count_max_dmbar: int | None = None
    calibration_rate_steps_per_s: float = 0.0
    calibrated_pressure_dmbar: int = 8500
    reply_delay_s: float = 0.0
    slip_probability: float = 0.0
    any_line_is_step_request: bool = False
    empty_line_loses_next: bool = False
    step_reply_after_d: bool = False


EARLIER = FirmwareVariant("earlier", step_width=4, max_step_rate_hz=1500.0,
                          serial_on_tick=False, over_pressure_dmbar=35_000, limit_faults=True)
NEWER = FirmwareVariant("newer", step_width=6, max_step_rate_hz=62 * TICK_HZ,
                        serial_on_tick=True, over_pressure_dmbar=None, limit_faults=False,
                        max_steps=2526, handshake_discard_s=1.0,
                        calibration_band_dmbar=(8300, 8400), calibration_count_max_dmbar=8600,
                        calibration_rate_steps_per_s=125.0 / 3.0, calibrated_pressure_dmbar=8350,
                        reply_delay_s=0.015, slip_probability=13 / 2665,
                        any_line_is_step_request=True, empty_line_loses_next=True,
                        step_reply_after_d=True)
VARIANTS = {v.name: v for v in (EARLIER, NEWER)}

#: The firmware settings a driver may pass on to :class:`LegacyFirmware`.
FIRMWARE_OPTIONS = ("variant", "max_steps", "min_steps", "tick_hz", "stable_ms",
                    "set_point_dmbar", "band_dmbar", "pressure_dmbar", "boot_s", "baud_timing",
                    "baudrate", "max_step_rate_hz", "discard_s",
                    "calibration_rate_steps_per_s", "reply_delay_s", "slip_probability",
                    "seed", "reset_on_open", "limit_freeze_s", "limit_clock_loss_s",
                    "limit_backoff_steps")

_RUNNING = ("calibrating", "active")
_TOINT = re.compile(rb"\s*([+-]?[0-9]+)")


def resolve_variant(variant: str | FirmwareVariant) -> FirmwareVariant:
    """The :class:`FirmwareVariant` named ``variant`` (``"newer"``, ``"earlier"``) or
    ``variant`` itself."""
    if isinstance(variant, FirmwareVariant):
        return variant
    if isinstance(variant, str):
        if variant not in VARIANTS:
            raise ValueError(f"firmware variant = {variant!r} is not allowed: expected "
                             f"one of {sorted(VARIANTS)}")
        return VARIANTS[variant]
    raise TypeError(f"firmware variant must be a name or a FirmwareVariant, got {variant!r}")


def _to_int(text: bytes) -> int:
    """Arduino ``String.toInt()``: the leading integer, or 0 if there is none."""
    match = _TOINT.match(text)
    return int(match.group(1)) if match else 0


def _sign(value) -> int:
    return (value > 0) - (value < 0)


class LegacyFirmware:
    """One legacy pump firmware as a state machine driven by explicit times.

    Every entry point takes ``now`` [s] on the driver's time base (monotonic or simulated;
    calls must come with non-decreasing ``now``).  A driver

    - calls :meth:`on_open` / :meth:`on_close` when the host opens / closes the port,
    - hands the bytes the host sent to :meth:`on_bytes` when they have arrived,
    - calls :meth:`advance` at :meth:`next_event_s` (the end of the boot or of the
      post-handshake discard, the next tick, a delayed write, the end of a limit freeze) or
      later, after :meth:`on_bytes` for bytes that arrived by then,
    - delivers what the firmware sends: ``sink(data, t_s)`` with ``t_s`` the time the last
      byte is on the wire.

    Parameters
    ----------
    key : str
        The pump's three-letter key.
    variant : {"newer", "earlier"} or FirmwareVariant
    max_steps : int, optional
        The firmware's ``maxSteps`` [steps]; targets are clamped to ``[min_steps,
        max_steps]``.  Default: the variant's (newer 2526, earlier 16000).
    min_steps : int
        The firmware's floor [steps] (10).
    tick_hz : float
        Sample rate [Hz] (20.83); faster in tests if wanted.
    stable_ms : int
        Stable time calibration counts down [ms] (4000; less in tests).
    set_point_dmbar, band_dmbar : int, optional
        The earlier firmware's calibration set point and band [0.1 mbar] (default 850 mbar,
        +-10 mbar).  Refused for a variant with a fixed ``calibration_band_dmbar`` (newer).
    pressure_dmbar : int, optional
        Initial sensor reading [0.1 mbar absolute]; a settable attribute.  Default: the
        variant's ``calibrated_pressure_dmbar`` (newer 835 mbar, earlier 850 mbar), at which
        calibration completes without motion.
    boot_s : float
        Time after a reset during which the board drops input [s].
    baud_timing : bool
        Give every write its duration at ``baudrate`` (10 bits per byte) before it is
        delivered.
    baudrate : int
        [bit/s]
    max_step_rate_hz : float, optional
        Step-rate limit [steps/s]; default: the variant's (newer 62 steps a tick).
    discard_s : float, optional
        After the key echo, the wait for the line the firmware discards [s] (Arduino's
        per-byte timeout: every byte that arrives restarts it); 0: no discard.  Default: the
        variant's (newer 1.0, earlier 0).
    calibration_rate_steps_per_s : float, optional
        Calibration motion [steps/s] (newer 125/3, ~2 steps a tick); default: the
        variant's.  Refused (unless 0) for a variant whose calibration does not move.
    reply_delay_s : float, optional
        A tick's output (frames, replies) is written this long after the tick [s], >= 0;
        default: the variant's (newer 0.015, earlier 0).
    slip_probability : float, optional
        Chance in [0, 1) that a tick with a line to service misses it, so the line waits one
        tick more; 0 disables slips.  Default: the variant's (newer 13/2665, earlier 0).
    seed : int
        Seed of the slips' ``random.Random`` (>= 0): the same seed, the same slips.
    reset_on_open : bool
        Opening the port resets the board (DTR), default.  False: the board boots once, at
        ``t0_s``, and keeps its state across openings (a live board).
    limit_freeze_s : float
        Newer firmware: how long a limit switch freezes the board [s] (0.43): no serial
        service, no frames, no ticks; the plunger backs off meanwhile.
    limit_clock_loss_s : float
        Newer firmware: how far ``millis()`` falls behind over a freeze [s] (0.41), at most
        ``limit_freeze_s``.
    limit_backoff_steps : int
        Newer firmware: the back-off after a limit switch [steps] (800: 2 mm at 400
        steps/mm); the count jumps back by as much and then returns to its target with the
        driver off.
    sink : callable, optional
        ``sink(data: bytes, t_s: float)``: what the firmware sends, with the time [s] it is
        fully on the wire.  Without one the output is only recorded (:attr:`sent`).
    on_state : callable, optional
        ``on_state(state: str)``, called on every state change (a driver's waiters).
    t0_s : float
        Time origin of ``millis()`` until the first reset [s]; with ``reset_on_open=False``
        the board boots then.

    Attributes
    ----------
    slipped_ticks : int
        Ticks that missed the line they should have serviced.

    Notes
    -----
    :meth:`plunger_steps` and :attr:`pressure_dmbar` may be used from another thread than
    the driver's (a physics thread): the motion state is read and changed under a lock.
    """

    def __init__(self, key: str, *, variant: str | FirmwareVariant = "newer",
                 max_steps: int | None = None, min_steps: int = FIRMWARE_MIN_STEPS,
                 tick_hz: float = TICK_HZ, stable_ms: int = 4000,
                 set_point_dmbar: int | None = None, band_dmbar: int | None = None,
                 pressure_dmbar: int | None = None, boot_s: float = 1.0,
                 baud_timing: bool = True, baudrate: int = BAUDRATE,
                 max_step_rate_hz: float | None = None, discard_s: float | None = None,
                 calibration_rate_steps_per_s: float | None = None,
                 reply_delay_s: float | None = None, slip_probability: float | None = None,
                 seed: int = 0, reset_on_open: bool = True, limit_freeze_s: float = 0.43,
                 limit_clock_loss_s: float = 0.41, limit_backoff_steps: int = 800,
                 sink: Callable[[bytes, float], None] | None = None,
                 on_state: Callable[[str], None] | None = None, t0_s: float = 0.0):
        self.key = check_key(key)
        self.variant = variant = resolve_variant(variant)
        self.min_steps = integer("min_steps", min_steps, lambda v: v >= 0, "an integer >= 0")
        if max_steps is None:
            max_steps = max(variant.max_steps, self.min_steps)
        self.max_steps = integer("max_steps", max_steps, lambda v: v >= self.min_steps,
                                  f"an integer >= min_steps = {self.min_steps}")
        real("tick_hz", tick_hz, lambda v: v > 0, "> 0 Hz")
        self.period_s = 1.0 / float(tick_hz)
        self.stable_ms = integer("stable_ms", stable_ms, lambda v: v >= 0, "an integer >= 0 ms")
        fixed_band = variant.calibration_band_dmbar is not None
        for name, value, default in (("set_point_dmbar", set_point_dmbar, 8500),
                                     ("band_dmbar", band_dmbar, 100)):
            if value is not None and fixed_band:
                lo, hi = variant.calibration_band_dmbar
                raise ParameterError(name, value, f"None (the {variant.name} firmware's "
                                     f"calibration band is fixed: {lo} < P < {hi} dmbar)")
            value = default if value is None else value
            setattr(self, name, None if fixed_band else integer(
                name, value, lambda v: v >= 0, "an integer >= 0 (0.1 mbar)"))
        if pressure_dmbar is None:
            pressure_dmbar = variant.calibrated_pressure_dmbar
        self.pressure_dmbar = integer("pressure_dmbar", pressure_dmbar, lambda v: True,
                                       "an integer (0.1 mbar absolute)")
        real("boot_s", boot_s, lambda v: v >= 0, ">= 0 s")
        self.boot_s = float(boot_s)
        real("baudrate", baudrate, lambda v: v > 0, "> 0 bit/s")
        self.byte_time_s = 10.0 / baudrate if baud_timing else 0.0  # 8N1: 10 bits a byte
        rate = variant.max_step_rate_hz if max_step_rate_hz is None else max_step_rate_hz
        real("max_step_rate_hz", rate, lambda v: v > 0, "> 0 steps/s")
        self.max_step_rate_hz = float(rate)
        discard = variant.handshake_discard_s if discard_s is None else discard_s
        real("discard_s", discard, lambda v: v >= 0, ">= 0 s")
        self.discard_s = float(discard)
        if calibration_rate_steps_per_s is None:
            calibration_rate_steps_per_s = variant.calibration_rate_steps_per_s
        moves = fixed_band and variant.calibration_rate_steps_per_s > 0
        self.calibration_rate_steps_per_s = real(
            "calibration_rate_steps_per_s", calibration_rate_steps_per_s,
            (lambda v: v >= 0) if moves else (lambda v: v == 0),
            ">= 0 steps/s" if moves else
            f"0 (the {variant.name} firmware's calibration does not move the plunger)")
        delay = variant.reply_delay_s if reply_delay_s is None else reply_delay_s
        real("reply_delay_s", delay, lambda v: v >= 0, ">= 0 s")
        self.reply_delay_s = float(delay)
        slip = variant.slip_probability if slip_probability is None else slip_probability
        real("slip_probability", slip, lambda v: 0 <= v < 1, "a probability in [0, 1)")
        self.slip_probability = float(slip)
        self.seed = integer("seed", seed, lambda v: v >= 0, "an integer >= 0")
        self.reset_on_open = flag("reset_on_open", reset_on_open)
        real("limit_freeze_s", limit_freeze_s, lambda v: v >= 0, ">= 0 s")
        self.limit_freeze_s = float(limit_freeze_s)
        self.limit_clock_loss_s = real(
            "limit_clock_loss_s", limit_clock_loss_s, lambda v: 0 <= v <= self.limit_freeze_s,
            f"in [0, limit_freeze_s = {self.limit_freeze_s!r}] s")
        self.limit_backoff_steps = integer("limit_backoff_steps", limit_backoff_steps,
                                            lambda v: v >= 0, "an integer >= 0 steps")
        real("t0_s", t0_s, None, "a finite time in s")
        self.sink = sink
        self._on_state = on_state
        self._rng = random.Random(self.seed)
        self.slipped_ticks = 0

        # Guards the plunger's motion state (and what decides it) and the logs, so that
        # another thread (the rig physics, a test) can read them between the driver's calls.
        self._lock = threading.RLock()
        self._state = "closed"  # until a host opens the port (and resets the board)
        self._host_open = False
        self._t0 = float(t0_s)
        self._boot_end = 0.0
        self._next_tick = math.inf
        self._rx = bytearray()  # received, not yet read by the firmware
        self._cal_line = bytearray()  # read a byte a tick in calibration, no newline yet
        self._drop_next = False  # an empty line loses the next one
        self._discard_until: float | None = None  # waiting for the line to discard
        self._busy_until = -math.inf  # a tick's output is not out yet: no serial service
        self._pending: list = []  # heap of (t_s, order, kind, pressure field, fields)
        self._order = itertools.count()
        # Motion: the count, the plunger (= count + offset), how the count moves.
        self._steps = 0
        self._offset = 0
        self._target = 0
        self._rate = 0.0
        self._acc = 0.0
        self._cal_dir = 0
        self._backoff_target: int | None = None
        self._backoff_rate = 0.0
        self._frozen_until: float | None = None
        self._limit_at: float | None = None  # a limit switch seen once the tick's output is out
        self._last_advance = self._t0
        self._driver = False
        # Calibration countdown.
        self._stable_since: float | None = None  # earlier
        self._stable_left_ms: int | None = None  # newer
        self._last_tick_ms = 0
        self._silent = False
        self._truncate: int | None = None
        self._tx_free_s = -math.inf  # when the UART has sent everything so far
        self._received: list[bytes] = []
        self._sent: list[bytes] = []
        if not self.reset_on_open:  # powered from t0_s, never reset by an opening
            self._reset(self._t0)

    def __repr__(self) -> str:
        return (f"LegacyFirmware({self.key!r}, variant={self.variant.name!r}, "
                f"state={self._state!r})")

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> str:
        """``"closed"`` (never reset yet: no host has opened the port), ``"booting"``,
        ``"handshake"``, ``"calibrating"`` (from the key echo on, the post-handshake discard
        included: :attr:`discarding`), ``"active"``, ``"fault"`` or ``"stopped"`` (powered
        off: :meth:`power_off`)."""
        return self._state

    @property
    def discarding(self) -> bool:
        """Whether the firmware waits for the line it discards after the handshake."""
        return self._discard_until is not None

    @property
    def frozen(self) -> bool:
        """Whether a limit switch freezes the board (newer firmware)."""
        return self._frozen_until is not None

    @property
    def host_open(self) -> bool:
        """Whether the host has the port open."""
        return self._host_open

    @property
    def steps(self) -> int:
        """The step count [steps], as the firmware prints it."""
        return self._steps

    @property
    def target(self) -> int:
        """The (clamped) step target [steps]."""
        return self._target

    @property
    def driver_enabled(self) -> bool:
        return self._driver

    @property
    def silent(self) -> bool:
        """Whether the board is hung (:meth:`stop_answering`)."""
        return self._silent

    @property
    def received(self) -> list[bytes]:
        """The lines the firmware has read (answered, ignored, discarded or dropped), without
        their newline."""
        with self._lock:
            return list(self._received)

    @property
    def sent(self) -> list[bytes]:
        """Every write to the port, in order."""
        with self._lock:
            return list(self._sent)

    def next_event_s(self) -> float:
        """When :meth:`advance` has something to do [s]: the end of the boot, of the discard
        or of a limit freeze, the next tick, or a delayed write; ``inf`` if nothing happens
        until the host does something."""
        state = self._state
        if state == "stopped":
            return math.inf
        if self._frozen_until is not None:
            return self._frozen_until  # everything else waits for the thaw
        t = self._pending[0][0] if self._pending else math.inf
        if self._limit_at is not None:
            t = min(t, self._limit_at)
        if state == "booting":
            t = min(t, self._boot_end)
        elif self._discard_until is not None:
            t = min(t, self._discard_until)
        elif state in _RUNNING:
            t = min(t, self._next_tick)
        # (Lines held back while a tick's output is not out yet wait for that write: an
        # event of its own.)
        return t

    def millis(self, now: float) -> int:
        """The firmware's ``millis()`` at ``now`` [ms] (32-bit, from the last reset, minus
        the time its clock stood still)."""
        return int((now - self._t0) * 1000.0) & 0xFFFFFFFF

    def plunger_steps(self, now: float) -> float:
        """The plunger's physical position [steps] at ``now`` [s], on a fixed axis: the count
        plus an offset that changes when the count does without the plunger (its reset to 0
        at the end of calibration or at a board reset, pulses sent with the driver off),
        plus the motion since the last whole step at the current rate.  What a physics model
        of the syringe needs (a float, continuous in time)."""
        with self._lock:
            position = float(self._steps + self._offset)
            heading = self._heading()
            if heading is None or not self._driver:
                return position
            direction, rate, distance = heading
            moved = self._acc + rate * max(0.0, now - self._last_advance)
            return position + direction * min(moved, distance)

    # ------------------------------------------------------------------ the port

    def on_open(self, now: float) -> None:
        """The host opened the port: DTR resets the board, everything starts over (unless
        ``reset_on_open`` is False: then the board carries on as it is)."""
        if self._state == "stopped":
            return
        self._host_open = True
        if self.reset_on_open:
            self._reset(now)

    def on_close(self, now: float) -> None:
        """The host closed the port: the firmware does not notice (what it sends is lost)."""
        if self._state == "stopped":
            return
        self._host_open = False

    def on_bytes(self, data: bytes, now: float) -> None:
        """Bytes from the host, arrived by ``now``: into the board's input buffer; what is
        read at once (the handshake, the earlier firmware's lines) is handled now, the rest
        waits for the tick."""
        if self._state in ("booting", "stopped", "closed") or self._silent:
            return  # the bootloader (or a hung board) swallows it
        self._rx += data
        self._service_input(now)
        if self._discard_until is not None and data:
            # Arduino's Stream timeout is per byte: every byte restarts the wait.
            self._discard_until = max(self._discard_until, now + self.discard_s)

    def advance(self, now: float) -> None:
        """Bring the firmware to ``now``: the plunger's motion, the end of the boot, the
        discard or a freeze, the delayed writes due, and the tick if one is due.

        One tick per call: a driver that calls late (a loaded machine) gets one tick at
        ``now`` and the next one a period later: the firmware keeps its rate, not its phase.
        """
        if self._state == "stopped":
            return
        if self._limit_at is not None and now >= self._limit_at:
            t, self._limit_at = self._limit_at, None
            self._move(t)
            self._fire_pending(t)
            self._freeze(t)
        if self._frozen_until is not None:
            if now < self._frozen_until:
                self._move(now)
                return
            self._thaw(self._frozen_until)
        self._move(now)
        self._fire_pending(now)
        if self._state == "booting" and now >= self._boot_end:
            self._set_state("handshake")
        if self._discard_until is not None and now >= self._discard_until:
            self._begin_calibration(self._discard_until)  # the read timed out
        if (self._state in _RUNNING and self._discard_until is None
                and now >= self._next_tick):
            self._next_tick += self.period_s
            if self._next_tick <= now:  # fell behind: keep the rate, not the phase
                self._next_tick = now + self.period_s
            self.tick(now)
        self._fire_pending(now)
        self._service_input(now)

    def tick(self, now: float) -> None:
        """The firmware's 20.83 Hz service at ``now`` (a queued serial line of the newer
        firmware, the over-pressure check, the calibration); :meth:`advance` calls it when a
        tick is due."""
        if self._silent:
            return
        self._move(now)
        if self._state == "active" and self.variant.serial_on_tick:
            self._service_line_on_tick(now)
        if self._state not in _RUNNING:
            return
        limit = self.variant.over_pressure_dmbar
        if limit is not None and self._sensor_dmbar() > limit:
            self._enter_fault(now)
            return
        if self._state == "calibrating":
            self._calibration_tick(now)

    # ------------------------------------------------------------------ fault injection

    def send_raw(self, data: bytes, now: float) -> None:
        """Write ``data`` as is (garbage, a hand-made frame): neither truncated nor silenced."""
        self._write(bytes(data), now, raw=True)

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        if keep is not None:
            keep = integer("keep", keep, lambda v: v >= 0, "an integer >= 0 bytes or None")
        self._truncate = -1 if keep is None else keep

    def stop_answering(self, now: float) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self._move(now)
        with self._lock:
            self._silent = True

    def resume_answering(self, now: float) -> None:
        self._move(now)
        with self._lock:
            self._silent = False

    def trigger_limit(self, now: float) -> None:
        """A limit switch.  Earlier firmware: the fault state.  Newer: once the output of a
        tick in progress is out, the board freezes for ``limit_freeze_s`` (its clock stopped
        for ``limit_clock_loss_s``) while the plunger backs off ``limit_backoff_steps``; then
        the driver is off and the count returns to its target (the plunger does not)."""
        if self._state in ("stopped", "closed", "booting"):
            return
        if self.variant.limit_faults:
            if self._state in _RUNNING:
                self._enter_fault(now)
            return
        if self._frozen_until is not None or self._limit_at is not None:
            return  # already frozen: the switch is being handled
        # The loop looks at its switches between its jobs: a tick's output on its way (the
        # pressure reading, then the reply) goes out first, with the clock still running.
        start = max([now] + [t for t, *_ in self._pending])
        if start > now:
            self._limit_at = start
        else:
            self._freeze(now)

    def _freeze(self, now: float) -> None:
        """The newer firmware's limit switch handling, from ``now``."""
        self._move(now)
        freeze = self.limit_freeze_s
        with self._lock:
            if self._state in _RUNNING and self._driver:
                self._backoff_target = self._steps - self.limit_backoff_steps
                self._backoff_rate = (self.limit_backoff_steps / freeze) if freeze > 0 else 0.0
                self._acc = 0.0
            self._frozen_until = now + freeze
        # Everything the board was about to do waits for the freeze.
        self._pending = [(t + freeze, *rest) for t, *rest in self._pending]
        heapq.heapify(self._pending)
        if self._discard_until is not None:
            self._discard_until += freeze
        if self._busy_until > -math.inf:
            self._busy_until += freeze
        if freeze == 0:
            self._thaw(now)

    def power_off(self, now: float) -> None:
        """The board loses power (its USB link vanished): nothing moves or answers again."""
        self._move(now)
        with self._lock:
            self._driver = False
            self._frozen_until = self._backoff_target = self._discard_until = None
        self._limit_at = None
        self._pending.clear()
        self._rx.clear()
        self._next_tick = math.inf
        self._host_open = False
        self._set_state("stopped")

    # ------------------------------------------------------------------ internals

    def _set_state(self, state: str) -> None:
        with self._lock:
            self._state = state
        if self._on_state is not None:
            self._on_state(state)

    def _reset(self, now: float) -> None:
        """The board resets (DTR, or power-up): a boot, then the handshake state."""
        self._move(now)
        with self._lock:
            self._offset += self._steps  # the count restarts at 0, the plunger stays put
            self._steps = self._target = 0
            self._t0 = self._last_advance = now
            self._acc = 0.0
            self._cal_dir = 0
            self._driver = False
            self._frozen_until = self._backoff_target = self._discard_until = None
        self._limit_at = None
        self._rx.clear()
        self._cal_line.clear()
        self._pending.clear()
        self._drop_next = False
        self._busy_until = -math.inf
        self._next_tick = math.inf
        self._stable_since = self._stable_left_ms = None
        self._boot_end = now + self.boot_s
        self._set_state("booting" if self.boot_s > 0 else "handshake")

    def _sensor_dmbar(self) -> int:
        """The sensor's value [0.1 mbar absolute]: never below 0, saturated at 14 bar."""
        return min(max(0, int(self.pressure_dmbar)), SENSOR_MAX_DMBAR)

    def _serviced_at_once(self, state: str) -> bool:
        """Whether complete lines are read as soon as they are in, in ``state``."""
        if state in ("handshake", "fault") or self._discard_until is not None:
            return True
        return state in _RUNNING and not self.variant.serial_on_tick

    def _service_input(self, now: float) -> None:
        """Read and handle the complete lines that the firmware reads at once."""
        while (self._rx and not self._silent and self._frozen_until is None
               and now >= self._busy_until and self._serviced_at_once(self._state)):
            end = self._rx.find(b"\n")
            if end < 0:
                return
            line = bytes(self._rx[:end])
            del self._rx[:end + 1]
            if self._discard_until is not None:
                self._record(line)  # read and thrown away
                self._begin_calibration(now)
            else:
                self._handle(line, now, now)

    def _service_line_on_tick(self, now: float) -> None:
        """The newer firmware's active phase: one line a tick, unless the tick slips."""
        end = self._rx.find(b"\n")
        if end < 0:
            return
        if self.slip_probability > 0 and self._rng.random() < self.slip_probability:
            self.slipped_ticks += 1
            return
        line = bytes(self._rx[:end])
        del self._rx[:end + 1]
        self._handle(line, now, now + self.reply_delay_s)

    def _calibration_tick(self, now: float) -> None:
        variant = self.variant
        pressure = self._sensor_dmbar()
        t_out = now + self.reply_delay_s
        if variant.calibration_band_dmbar is None:
            # Earlier: stable while within the band around the set point, restarted outside.
            if abs(pressure - self.set_point_dmbar) > self.band_dmbar:
                self._stable_since = None
                remaining, started = self.stable_ms, False
            else:
                if self._stable_since is None:
                    self._stable_since = now
                remaining = math.ceil(self.stable_ms - (now - self._stable_since) * 1000.0)
                started = True
        else:
            low, high = variant.calibration_band_dmbar
            in_band = low < pressure < high
            ms = self.millis(now)
            if self._stable_left_ms is None:
                if in_band:
                    self._stable_left_ms = self.stable_ms
            elif pressure <= variant.calibration_count_max_dmbar:
                self._stable_left_ms -= (ms - self._last_tick_ms) & 0xFFFFFFFF
            self._last_tick_ms = ms
            direction = 0 if in_band else (-1 if pressure >= high else 1)
            with self._lock:
                if direction != self._cal_dir:  # a stop or a reversal: the step phase restarts
                    self._acc = 0.0
                self._cal_dir = direction
            started = self._stable_left_ms is not None
            remaining = self._stable_left_ms if started else self.stable_ms
        if started and remaining <= 0:
            with self._lock:
                self._offset += self._steps  # a new origin for the count, not a motion
                self._steps = self._target = 0
                self._cal_dir = 0
                self._acc = 0.0
            self._rx[:0] = self._cal_line  # a line begun during calibration goes on
            self._cal_line.clear()
            self._emit(CalibrationDone, now, t_out, steps=0)
            self._set_state("active")
            return
        self._emit(CalibrationFrame, now, t_out, remaining_ms=int(remaining))
        if variant.serial_on_tick and self._rx:  # one byte a tick
            byte = self._rx[0]
            del self._rx[0]
            if byte == ord("\n"):
                line = bytes(self._cal_line)
                self._cal_line.clear()
                self._handle(line, now, t_out)
            else:
                self._cal_line.append(byte)

    def _handle(self, line: bytes, now: float, t_out: float) -> None:
        """Handle one line read at ``now``; its answer is written at ``t_out``."""
        self._record(line)
        state = self._state
        if state == "handshake":
            if line:
                self._emit(KeyReply, now, t_out)
                if line == self.key.encode("ascii"):
                    self._start(now)
            return
        if state == "fault":
            if line:
                self._emit(LimitFrame, now, t_out)
            return
        if state == "active" and self._drop_next:
            self._drop_next = False  # lost after an empty line
            return
        variant = self.variant
        if line == b"SClosed":
            self._move(now)
            self._emit(DisabledFrame, now, t_out)
            if state == "active" and variant.step_reply_after_d:
                self._emit(StepReply, now, t_out, steps=self._steps)
            self._disable(now, t_out)
        elif state == "active":
            if line[:1] == b"S" or (line and variant.any_line_is_step_request):
                self._move(now)
                before = self._steps
                target = min(max(_to_int(line[1:]), self.min_steps), self.max_steps)
                with self._lock:
                    self._target = target
                    # Spread the steps over one sample period, never faster than the limit.
                    self._rate = min(abs(target - self._steps) / self.period_s,
                                     self.max_step_rate_hz)
                    self._acc = 0.0
                self._emit(StepReply, now, t_out, steps=before)
            elif not line and variant.empty_line_loses_next:
                self._drop_next = True
                self._emit(StepReply, now, t_out, steps=self._steps)
        # Anything else is ignored, as the firmware does.

    def _record(self, line: bytes) -> None:
        with self._lock:
            self._received.append(line)

    def _start(self, now: float) -> None:
        """The key matched: the driver is enabled; the discard, then the calibration."""
        self._move(now)
        with self._lock:
            self._driver = True
            self._cal_dir = 0
        self._stable_since = self._stable_left_ms = None
        self._next_tick = math.inf
        self._set_state("calibrating")
        if self.discard_s > 0:
            with self._lock:
                self._discard_until = now + self.discard_s
        else:
            self._next_tick = now + self.period_s

    def _begin_calibration(self, t: float) -> None:
        """The discard is over (a line was read, or the read timed out) at ``t``: the
        calibration loop starts with a tick."""
        self._move(t)
        with self._lock:
            self._discard_until = None
        self._next_tick = t
        self._last_tick_ms = self.millis(t)

    def _disable(self, now: float, t_out: float) -> None:
        """``SClosed``: driver off, back to the handshake state once the answer is out."""
        self._move(now)
        with self._lock:
            self._driver = False
            self._cal_dir = 0
        self._rx[:0] = self._cal_line
        self._cal_line.clear()
        self._drop_next = False
        self._next_tick = math.inf
        self._busy_until = t_out
        self._set_state("handshake")

    def _enter_fault(self, now: float) -> None:
        # Driver off and plunger backed off 2 mm (not emulated: the L frames carry no steps).
        self._move(now)
        with self._lock:
            self._driver = False
        self._next_tick = math.inf
        self._set_state("fault")

    def _thaw(self, t: float) -> None:
        """The end of a limit freeze at ``t``: the back-off is done, the driver off, the
        count on its way back to its target, the clock behind."""
        self._move(t)
        with self._lock:
            if self._backoff_target is not None:
                self._steps = self._backoff_target  # the driver is still on: so is the plunger
                self._backoff_target = None
                self._driver = False
                self._rate = min(abs(self._target - self._steps) / self.period_s,
                                 self.max_step_rate_hz)
                self._acc = 0.0
            self._frozen_until = None
        self._t0 += self.limit_clock_loss_s
        if self._next_tick < t:
            self._next_tick = t  # a tick due during the freeze comes at once
        self._service_input(t)

    def _heading(self):
        """How the count moves now: ``(direction, rate [steps/s], distance [steps])``, or
        None.  (Under the lock.)"""
        if self._silent:
            return None
        if self._backoff_target is not None:
            distance = self._steps - self._backoff_target
            return (-1, self._backoff_rate, distance) if distance > 0 else None
        if self._frozen_until is not None:
            return None
        state = self._state
        if state == "calibrating" and self._discard_until is None and self._cal_dir:
            return (self._cal_dir, self.calibration_rate_steps_per_s, math.inf)
        if state == "active" and self._steps != self._target:
            delta = self._target - self._steps
            return (_sign(delta), self._rate, abs(delta))
        return None

    def _move(self, now: float) -> None:
        """The whole steps done by ``now`` at the current heading (the fraction is kept); a
        step with the driver off moves the count, not the plunger."""
        with self._lock:
            dt, self._last_advance = max(0.0, now - self._last_advance), max(now,
                                                                            self._last_advance)
            heading = self._heading()
            if heading is None:
                self._acc = 0.0
                return
            direction, rate, distance = heading
            self._acc += rate * dt
            # The tick's time is a sum of float periods: rate * dt lands a hair below the
            # whole step the spreading owes at the tick's end, which int() would drop.
            n = int(self._acc + 1e-9)
            if n:
                done = min(n, distance)
                self._acc = self._acc - n if done == n else 0.0
                self._steps += direction * done
                if not self._driver:
                    self._offset -= direction * done

    def _emit(self, kind, now: float, t_out: float, **fields) -> None:
        """Write a frame of ``kind`` at ``t_out``: the pressure read at ``now``, ``millis()``
        at the write."""
        field = wrap_pressure_field(self._sensor_dmbar())
        if t_out <= now:
            self._write(self._frame(kind, field, now, fields), now)
        else:
            heapq.heappush(self._pending, (t_out, next(self._order), kind, field, fields))

    def _fire_pending(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            t, _, kind, field, fields = heapq.heappop(self._pending)
            self._write(self._frame(kind, field, t, fields), t)

    def _frame(self, kind, field: int, t: float, fields: dict) -> bytes:
        if kind is KeyReply:
            return encode_frame(KeyReply(self.key))
        if kind is CalibrationFrame:
            # Printed as the firmware does, whatever the value (with stable_ms = 0 and the
            # countdown not started, 0000: a frame a host cannot tell from the done frame).
            return (f"{fields['remaining_ms']:04d}{self.key},{field:d},{self.millis(t):d}E"
                    .encode("ascii"))
        sample = dict(pressure_dmbar=field, millis_ms=self.millis(t))
        if kind in (DisabledFrame, LimitFrame, CalibrationFrame, CalibrationDone):
            sample["key"] = self.key
        return encode_frame(kind(**fields, **sample), step_width=self.variant.step_width)

    def _write(self, data: bytes, now: float, raw: bool = False) -> None:
        if self._silent and not raw:
            return
        if not self._host_open:
            return  # nobody is listening; a USB-serial link drops it too
        if self._truncate is not None and not raw:
            keep = len(data) // 2 if self._truncate < 0 else self._truncate
            data, self._truncate = data[:keep], None
        # The UART sends one write after the other: this one is on the wire when the
        # previous ones are, plus its own bytes.
        done_s = max(now, self._tx_free_s) + len(data) * self.byte_time_s
        self._tx_free_s = done_s
        with self._lock:
            self._sent.append(data)
        if self.sink is not None:
            self.sink(data, done_s)


def _from_firmware(name: str, doc: str) -> property:
    return property(lambda self: getattr(self.firmware, name), doc=doc)


class FirmwareView:
    """What an emulated pump shows of its :class:`LegacyFirmware` (``self.firmware``): shared
    by the pty emulator and the in-process rig's pumps."""

    firmware: LegacyFirmware

    @property
    def steps(self) -> int:
        return self.firmware.steps

    @property
    def target(self) -> int:
        return self.firmware.target

    @property
    def driver_enabled(self) -> bool:
        return self.firmware.driver_enabled

    @property
    def slipped_ticks(self) -> int:
        """Ticks that missed the line they should have serviced."""
        return self.firmware.slipped_ticks

    @property
    def received(self) -> list[bytes]:
        """The lines the firmware has read and processed, without their newline."""
        return self.firmware.received

    @property
    def sent(self) -> list[bytes]:
        """Every write of the firmware, in order."""
        return self.firmware.sent


class LegacyFirmwareEmulator(FirmwareView):
    """One legacy pump firmware on a pseudo-terminal, in real time.

    A thread runs a :class:`LegacyFirmware` against the pty's master side on the monotonic
    clock.  A pty has no baud rate: the thread holds each write until the time the firmware
    says it is on the wire, and hands the host's bytes to the firmware only once they
    would have crossed the wire (``baud_timing``: 10 bits a byte, one byte after another,
    from when the host wrote them), as the in-process world does: the earlier firmware
    answers as soon as it has read a command, which is after its last byte arrived.

    Parameters
    ----------
    key : str
        The pump's three-letter key.
    closed_poll_s : float
        How often the thread looks for the host opening the port [s].
    **firmware_options
        :class:`LegacyFirmware`'s settings (:data:`FIRMWARE_OPTIONS`: ``variant``,
        ``max_steps``, ``stable_ms``, ``boot_s``, ``discard_s``, ``reply_delay_s``,
        ``slip_probability``, ``seed``, ``reset_on_open``, ``limit_freeze_s``, ...).

    Attributes
    ----------
    port : str
        The pseudo-terminal's path, to open with pyserial.
    firmware : LegacyFirmware
        The state machine (its settings are also readable here: ``key``, ``variant``,
        ``max_steps``, ``period_s``, ...).
    dropped_bytes : int
        Bytes not written because the host did not read them.
    timing : collections.deque
        The thread's latest :data:`TIMING_RECORDS` reads and writes on the pty, on the
        monotonic clock [s], to tell the modelled wire from the emulator's own lateness
        (``make bench`` does):

        - ``("read", read_s, arrives_s, n)``: ``n`` of the host's bytes read at
          ``read_s``; on the modelled wire their last arrives at ``arrives_s``;
        - ``("write", due_s, write_s, n)``: ``n`` bytes whose last is on the modelled
          wire at ``due_s``, written at ``write_s`` (the thread's lateness:
          ``write_s - due_s``).
    """

    def __init__(self, key: str, *, closed_poll_s: float = 0.01, **firmware_options):
        unknown = set(firmware_options) - set(FIRMWARE_OPTIONS)
        if unknown:
            raise TypeError(f"unknown firmware option(s) {sorted(unknown)}: expected some of "
                            f"{', '.join(FIRMWARE_OPTIONS)}")
        real("closed_poll_s", closed_poll_s, lambda v: v > 0, "> 0 s")
        self._cond = threading.Condition()
        self.firmware = LegacyFirmware(key, **firmware_options, sink=self._deliver,
                                       on_state=self._state_changed, t0_s=time.monotonic())
        self.closed_poll_s = float(closed_poll_s)

        import fcntl  # POSIX only, as the pty: the core above needs neither

        master, slave = os.openpty()
        self.port = os.ttyname(slave)
        # Only the host holds the slave side: when it closes the port, reads on the master
        # fail with EIO, which is how the board "sees" the port close (and open: EAGAIN).
        os.close(slave)
        fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self._master: int | None = master
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.dropped_bytes = 0
        self.timing: collections.deque = collections.deque(maxlen=TIMING_RECORDS)
        # The host's bytes on their way over the wire: (when the last arrives, bytes).
        self._inbound: collections.deque = collections.deque()
        self._rx_free_s = -math.inf  # when the wire to the board is free again
        self._actions: list = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"legacy-emulator-{self.key}",
                                        daemon=True)

    key = _from_firmware("key", "The pump's three-letter key.")
    variant = _from_firmware("variant", "The :class:`FirmwareVariant`.")
    max_steps = _from_firmware("max_steps", "The firmware's maxSteps [steps].")
    min_steps = _from_firmware("min_steps", "The firmware's floor [steps].")
    period_s = _from_firmware("period_s", "The tick period [s].")
    stable_ms = _from_firmware("stable_ms", "The calibration's stable time [ms].")
    set_point_dmbar = _from_firmware("set_point_dmbar", "Earlier firmware: calibration set "
                                     "point [0.1 mbar] (None: the newer's fixed band).")
    band_dmbar = _from_firmware("band_dmbar", "Earlier firmware: calibration band [0.1 mbar].")
    boot_s = _from_firmware("boot_s", "Boot time after a reset [s].")
    byte_time_s = _from_firmware("byte_time_s", "Wire time of one byte [s] (0: untimed).")
    max_step_rate_hz = _from_firmware("max_step_rate_hz", "Step-rate limit [steps/s].")
    discard_s = _from_firmware("discard_s", "Wait for the line discarded after the "
                               "handshake [s] (0: none).")
    calibration_rate_steps_per_s = _from_firmware("calibration_rate_steps_per_s",
                                                  "Calibration motion [steps/s].")
    reply_delay_s = _from_firmware("reply_delay_s", "A tick's output comes this long after "
                                   "the tick [s].")
    slip_probability = _from_firmware("slip_probability", "Chance that a tick misses its "
                                      "line.")
    reset_on_open = _from_firmware("reset_on_open", "Whether opening the port resets the "
                                   "board.")
    limit_freeze_s = _from_firmware("limit_freeze_s", "Freeze after a limit switch [s].")
    limit_backoff_steps = _from_firmware("limit_backoff_steps", "Back-off after a limit "
                                         "switch [steps].")

    @property
    def pressure_dmbar(self) -> int:
        """The sensor reading the firmware reports [0.1 mbar absolute]; settable."""
        return self.firmware.pressure_dmbar

    @pressure_dmbar.setter
    def pressure_dmbar(self, value: int) -> None:
        self.firmware.pressure_dmbar = value

    # ------------------------------------------------------------------ life cycle

    def __repr__(self) -> str:
        return (f"LegacyFirmwareEmulator({self.key!r}, variant={self.variant.name!r}, "
                f"port={self.port!r}, state={self.state!r})")

    def start(self) -> LegacyFirmwareEmulator:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the pseudo-terminal; raise if the thread does not end."""
        self._stopping = True
        if self._thread.is_alive():
            self._wake()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"{self!r}: emulator thread did not stop within {timeout_s} s")
        self._close_fds()

    def __enter__(self) -> LegacyFirmwareEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> str:
        """``"closed"`` (no host yet), ``"booting"``, ``"handshake"``, ``"calibrating"``,
        ``"active"``, ``"fault"`` or ``"stopped"`` (the thread has ended)."""
        return self.firmware.state

    def wait_for_state(self, state: str, timeout_s: float = 2.0) -> bool:
        """Block until the firmware is in ``state``; False at the timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self.firmware.state == state, timeout_s)

    def plunger_steps(self, now: float | None = None) -> float:
        """The plunger's physical position [steps] at ``now`` (monotonic s, default: now);
        see :meth:`LegacyFirmware.plunger_steps`.  Safe from any thread."""
        return self.firmware.plunger_steps(time.monotonic() if now is None else now)

    # ------------------------------------------------------------------ fault injection

    def send_raw(self, data: bytes) -> None:
        """Write ``data`` as is (garbage, a hand-made frame); returns once written."""
        data = bytes(data)
        self._do(lambda: self.firmware.send_raw(data, time.monotonic()))

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        self._do(lambda: self.firmware.truncate_next_frame(keep))

    def stop_answering(self) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self._do(lambda: self.firmware.stop_answering(time.monotonic()))

    def resume_answering(self) -> None:
        self._do(lambda: self.firmware.resume_answering(time.monotonic()))

    def close_port(self) -> None:
        """Close the pseudo-terminal under the host (a device unplugged); the thread ends."""
        self._do(self._close_master)

    def trigger_limit(self) -> None:
        """A limit switch: the fault state (earlier) or a freeze, a 2 mm back-off and the
        driver off (newer); see :meth:`LegacyFirmware.trigger_limit`."""
        self._do(lambda: self.firmware.trigger_limit(time.monotonic()))

    def _do(self, action, timeout_s: float = 2.0) -> None:
        """Run ``action`` in the emulator thread, so that it is ordered with the firmware's
        own writes, and wait for it."""
        if not self._thread.is_alive():
            raise RuntimeError(f"{self!r} is not running")
        done = threading.Event()
        with self._cond:
            self._actions.append((action, done))
        self._wake()
        if not done.wait(timeout_s):
            raise RuntimeError(f"{self!r}: action not run within {timeout_s} s")

    # ------------------------------------------------------------------ the thread

    def _state_changed(self, state: str) -> None:
        with self._cond:
            self._cond.notify_all()

    def _wake(self) -> None:
        fd = self._wake_w
        if fd is not None:
            try:
                os.write(fd, b"x")
            except BlockingIOError:  # already full of wake-ups
                pass

    def _run(self) -> None:
        fw = self.firmware
        try:
            while not self._stopping and self._master is not None:
                self._run_actions()
                if self._master is None:
                    break
                now = time.monotonic()
                timeout = None
                next_event = fw.next_event_s()
                if self._inbound:
                    next_event = min(next_event, self._inbound[0][0])
                if next_event < math.inf:
                    timeout = max(0.0, next_event - now)
                if fw.host_open:
                    watch = [self._master, self._wake_r]
                else:
                    # A master whose slave is closed is always "readable" (EIO): poll it.
                    watch = [self._wake_r]
                    timeout = self.closed_poll_s if timeout is None else min(timeout,
                                                                             self.closed_poll_s)
                ready, _, _ = select.select(watch, [], [], timeout)
                if self._wake_r in ready:
                    os.read(self._wake_r, 4096)
                self._run_actions()
                if self._master is None:
                    break
                now = time.monotonic()
                self._read_master(now)
                while self._inbound and self._inbound[0][0] <= now:
                    arrived_s, data = self._inbound.popleft()
                    fw.on_bytes(data, arrived_s)
                fw.advance(now)
        finally:
            self._close_master()  # the wake pipe stays until stop(): hooks may still poke it
            fw.power_off(time.monotonic())
            with self._cond:
                for _, done in self._actions:
                    done.set()
                self._actions.clear()

    def _run_actions(self) -> None:
        with self._cond:
            actions, self._actions = self._actions, []
        for action, done in actions:
            try:
                action()
            finally:
                done.set()

    def _close_master(self) -> None:
        if self._master is not None:
            os.close(self._master)
            self._master = None

    def _close_fds(self) -> None:
        self._close_master()
        for name in ("_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)

    def _read_master(self, now: float) -> None:
        fw = self.firmware
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:  # the host side is open, with nothing to read
            if not fw.host_open:
                fw.on_open(now)
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            if fw.host_open:  # the host closed the port
                fw.on_close(now)
            return
        if not fw.host_open:
            fw.on_open(now)
        # On the wire one byte after another from now (or from the last byte before them).
        arrives_s = max(now, self._rx_free_s) + len(data) * fw.byte_time_s
        self._rx_free_s = arrives_s
        self._inbound.append((arrives_s, data))
        self.timing.append(("read", now, arrives_s, len(data)))

    def _deliver(self, data: bytes, done_s: float) -> None:
        """The firmware's sink: a pty delivers at once, so hold the bytes until the UART
        would have sent them."""
        delay = done_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if self._master is None:
            return
        self.timing.append(("write", done_s, time.monotonic(), len(data)))
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:  # the host is not reading: the bytes are lost
                self.dropped_bytes += len(view)
                return
            except OSError as exc:
                if exc.errno == errno.EIO:  # the host closed the port meanwhile
                    return
                raise
            view = view[n:]
