"""Section IV-B on the emulator: the open-loop calibration, and the experiments of Figs. 5 and 6
(``make experiments``).

The paper makes three experimental claims: the energy-shaping controller reaches the setpoint
whatever the load (Fig. 4), repeatably (Fig. 5a: five repetitions with 50 g), and more
accurately than the authors' earlier open-loop lookup table, which is faster but drifts under
load (Fig. 5b); and it works on both sides of the start without retuning (Fig. 6).  This
module runs those experiments on the emulated rig (``rig_emulated.toml``: model mismatch and
sensor noise on, the experiment gains ``k_p = 4, k_m = 4, k_i = 10, alpha = 10``) through the
same code as a run on the rig -- :class:`~.rig.Rig`, :class:`~.loop.HostLoop`, the serial
transport and the firmware emulator -- in simulated time (:class:`EmulatedRig`), so that the
whole set takes about a minute of wall time.

Pieces
------
:func:`calibrate`
    The open-loop baseline's calibration sweep on any rig (a factory: :class:`EmulatedRig` in
    process or over real pseudo-terminals, or :class:`~.rig.Rig` itself for the hardware),
    and its table saved with its provenance (:class:`~.openloop.OpenLoopTable`).
:func:`run_experiments`
    Calibration, then every run of :func:`plan_runs` (independent: a process pool), each
    logged under ``OUT/logs/`` with what it is in the log's sidecar, then :func:`summarize`.
:func:`summarize`
    Everything in ``summary.json`` / ``summary.md`` and the figures is recomputed here from
    the logs (re-read with :func:`~.report.read_log`); the summary names each log with its
    sha256.  Nothing is carried over from the runs themselves.

Definitions
-----------
Error
    ``e = x - x*`` [m], as in :mod:`.report`.
Settling time (``settling_s``)
    :func:`~.report.error_statistics`' band rule: the first instant after which ``|e| <=
    0.05 mm`` (:data:`~.report.DEFAULT_BAND_M`) holds to the end of the segment, timed from
    the segment's start; ``None`` if that never happens (an open loop under load).
Settling to its own final value (``settling_final_s``)
    The same rule with ``x*`` replaced by the run's mean position over the statistics
    window: how fast the response stops moving, wherever it stops.  This is what "the
    open-loop approach yields a faster response" is about.
After settling (Figs. 5a and 5b)
    The paper's rule: a fixed instant ("t = 135 s in Figure 5a", read off its plot).  Here
    the statistics window of a Fig. 5 run starts at ``after_s`` (:class:`ExperimentPlan`),
    the same for both controllers and every load, chosen well after the emulator's settling
    (the summary says whether every energy-shaping run had settled by then).  Max, mean and
    standard deviation of ``e`` over the window as :func:`~.report.error_statistics` computes
    them (signed mean, standard deviation normalised by N).
Repeatability (Fig. 5a, ``max_std_m``)
    "A maximum standard deviation of the error with respect to the mean of 0.022 mm across
    any of the five repetitions": at each time ``t`` the standard deviation over the
    repetitions of ``e_i(t)`` (equivalently of ``x_i(t)``: ``x*`` is the same), normalised by
    the number of repetitions, maximised over the window ``t >= after_s``.  The repetitions
    are put on the first repetition's time grid by linear interpolation (in simulated time
    every run's grid is the same, so this only guards against a late cycle).  The paper's
    "maximum error after settling 0.043 mm, mean 0.006 mm, standard deviation 0.033 mm" is
    read here as pooled over the five repetitions' windows.  ``max_run_std_m`` gives the
    other reading (the largest of the five runs' own standard deviations).
Fig. 6
    Per setpoint segment, the band rule decides both the settling time and the window
    (:func:`~.report.error_statistics` by default): the claim is about the transients.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import logging
import math
import numbers
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bellowpair.model import GAIN_PRESETS
from bellowpair.model.errors import ParameterError, check

from bellowpair.firmware_host.config import RigConfig, load_config
from bellowpair.firmware_host.emulator.plant import MISMATCH, LoadSwitch
from bellowpair.firmware_host.errors import PumpError
from bellowpair.firmware_host.position import PositionError
from bellowpair.cli.rig import EMULATED_CONFIG, add_config_arguments, config_from_args
from bellowpair.firmware_host.openloop import _is_real, _real, _sha256, _write_atomic  # shared with openloop
from bellowpair.firmware_host.openloop import OpenLoopController, OpenLoopTable, SweepController, staircase_levels, \
    table_from_log
from .report import DEFAULT_BAND_M, DEFAULT_HOLD_S, error_statistics, read_log
from bellowpair.firmware_host.schedule import SetpointSchedule

__all__ = [
    "EMULATED_CONFIG", "PAPER", "ExperimentError", "EmulatedRig", "CalibrationResult",
    "calibrate", "ExperimentPlan", "RunSpec", "plan_runs", "run_experiments", "summarize",
    "add_calibrate_arguments", "run_calibrate", "add_experiments_arguments",
    "run_experiments_cli",
]

log = logging.getLogger(__name__)

#: What Section IV-B reports, in SI units.  Only Fig. 5a has numbers; the others are claims.
PAPER = {
    "fig5a": {"repetitions": 5, "load_g": 50.0, "max_std_m": 0.022e-3,
              "max_error_m": 0.043e-3, "mean_error_m": 0.006e-3, "std_error_m": 0.033e-3,
              "after_s": 135.0},
    "fig5b": "open loop under 50/75/100 g: noticeable position errors; faster response",
    "fig6": "setpoints on both sides of the start, same tuning: similar transient to Fig. 4",
    "gains": {"k_p": 4.0, "k_m": 4.0, "k_i": 10.0, "alpha": 10.0},
    "k_U": 6.0,
    "sample_rate_hz": 20.84,
}

_CONTROLLERS = ("energy_shaping", "open_loop")
_FIGURES = ("fig5a", "fig5b", "fig6", "table_check")
_M_TO_MM = 1e3


class ExperimentError(RuntimeError):
    """A run that did not complete (a loop fault, an interruption), named with the loop's
    message; or a summary that cannot be made from the logs found."""


def _integer(name: str, value, ok, allowed: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not ok(value):
        raise ParameterError(name, value, allowed)
    return int(value)


def _load_default_config(overrides: dict | None = None) -> RigConfig:
    return load_config(EMULATED_CONFIG, overrides or {})


# ============================================================================ rigs


class EmulatedRig:
    """A rig factory for the emulated rig: ``with EmulatedRig(load_g=50)(config) as rig:
    rig.run(log_path, ...)``, the same calls as ``with Rig(config) as rig: rig.run(...)``.

    The emulator (:func:`~.emulated.make_in_process_rig`, or with ``realtime``
    :func:`~.emulated.make_rig_emulator` over two pseudo-terminals) is given to a real
    :class:`~.rig.Rig` (discovery, calibration, stop on exit), whose host loop then runs
    unchanged; :meth:`_Session.run` only adds a :class:`~.emulated.LoadSwitch` that hangs
    the mass when control starts (as the experiments attached their masses) and the
    emulator's settings to the log's metadata.

    Parameters
    ----------
    load_g : float
        Mass on the pulley [g], >= 0: a constant force ``m g`` in -x from the first control
        cycle.
    seed : int
        Noise seed, >= 0.
    realtime : bool
        False (default): in process and in simulated time (faster than real time); True: the
        pty emulator in real time (what ``make rig-demo`` runs).
    mismatch : bool
        Plant parameters off the controller's model (:data:`~.emulated.MISMATCH`).
    noise_std_mbar : float
        Pressure sensor noise (Gaussian standard deviation) [mbar], >= 0.
    position_noise_m : float
        Position noise (Gaussian standard deviation) [m], >= 0.
    **firmware_options
        For the firmware emulator (default ``boot_s = 0.05``, ``stable_ms = 300``: the
        calibration waits 0.3 s in band instead of the firmware's 4 s).
    """

    def __init__(self, *, load_g: float = 0.0, seed: int = 0, realtime: bool = False,
                 mismatch: bool = True, noise_std_mbar: float = 0.5,
                 position_noise_m: float = 1e-5, **firmware_options):
        self.load_g = _real("load_g", load_g, lambda v: v >= 0, "a mass >= 0 g")
        self.seed = _integer("seed", seed, lambda v: v >= 0, "an integer >= 0")
        self.realtime = bool(realtime)
        self.mismatch = bool(mismatch)
        self.noise_std_mbar = _real("noise_std_mbar", noise_std_mbar, lambda v: v >= 0,
                                    ">= 0 mbar")
        self.position_noise_m = _real("position_noise_m", position_noise_m, lambda v: v >= 0,
                                      ">= 0 m")
        self.firmware_options = {"boot_s": 0.05, "stable_ms": 300, **firmware_options}

    def __repr__(self) -> str:
        return (f"EmulatedRig(load_g={self.load_g:g}, seed={self.seed}, "
                f"realtime={self.realtime}, mismatch={self.mismatch})")

    @property
    def load_description(self) -> str:
        """What loads the payload, for a table's provenance."""
        if self.load_g == 0:
            return "no load (emulated rig)"
        return f"{self.load_g:g} g on the pulley (emulated rig, hung when control starts)"

    def describe(self) -> dict:
        """The emulator's settings, JSON-ready (written into each log's metadata)."""
        return {"kind": "pty, real time" if self.realtime else "in process, simulated time",
                "load_g": self.load_g, "seed": self.seed, "mismatch": self.mismatch,
                "mismatch_factors": dict(MISMATCH) if self.mismatch else {},
                "noise_std_mbar": self.noise_std_mbar,
                "position_noise_m": self.position_noise_m,
                "firmware_options": dict(self.firmware_options)}

    @contextlib.contextmanager
    def __call__(self, config: RigConfig):
        from bellowpair.firmware_host.clock import MonotonicClock
        from bellowpair.firmware_host.emulator.plant import make_in_process_rig, make_rig_emulator
        from bellowpair.firmware_host.position import CallablePosition
        from bellowpair.firmware_host.rig import Rig

        if not isinstance(config, RigConfig):
            raise ParameterError("config", config, "a RigConfig (load_config(...))")
        noise = dict(mismatch=self.mismatch, noise_std_mbar=self.noise_std_mbar,
                     position_noise_m=self.position_noise_m, seed=self.seed)
        if self.realtime:
            plant = make_rig_emulator(config, **noise, **self.firmware_options).start()
            clock = MonotonicClock()
            discovery = dict(reset_wait_s=0.05, resend_interval_s=0.1,
                             handshake_timeout_s=2.0)
            close = plant.stop
        else:
            plant = make_in_process_rig(config, **noise, **self.firmware_options)
            clock = plant.clock
            discovery = dict(reset_wait_s=0.1, resend_interval_s=0.1)
            close = plant.close
        try:
            position = CallablePosition(plant.position_m, clock.now)
            with Rig(config, clock=clock, position=position, ports=list(plant.ports.values()),
                     discovery=discovery) as rig:
                yield _Session(rig, plant, self)
        finally:
            close()


class _Session:
    """A connected emulated rig: :meth:`run` is :meth:`Rig.run` with the load switched on
    when control starts."""

    def __init__(self, rig, plant, factory: EmulatedRig):
        self.rig, self.plant, self.factory = rig, plant, factory
        self.config = rig.config
        self.clock = rig.clock

    def run(self, log_path, *, on_phase=None, metadata: dict | None = None, **options):
        """Run the host loop once (:meth:`~.rig.Rig.run`); returns its LoopResult."""
        switch = LoadSwitch(self.plant, self.factory.load_g * 1e-3)

        def phase(name):
            switch(name)
            if on_phase is not None:
                on_phase(name)

        meta = {"emulator": self.factory.describe()}
        meta.update(metadata or {})
        return self.rig.run(log_path, on_phase=phase, metadata=meta, **options)


# ============================================================================ calibration


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` made.

    Attributes
    ----------
    table : OpenLoopTable
    table_path, log_path : Path
        The saved table and the sweep's run log.
    sweep : SweepController
    status : str
        The loop's end status (``"completed"``).
    wall_s : float
        Wall time of the sweep [s].
    """

    table: OpenLoopTable
    table_path: Path
    log_path: Path
    sweep: SweepController
    status: str
    wall_s: float


def calibrate(config: RigConfig, out_table, *, rig=None, log_path=None,
              d_max_m: float = 0.8e-3, n_per_side: int = 4, dwell_s: float = 4.0,
              ramp_s: float = 1.0, split: str = "geometry", load: str | None = None,
              overwrite: bool = False) -> CalibrationResult:
    """Run the open-loop calibration sweep on a rig and save the table it gives.

    A staircase of differential plunger displacements ``d`` in ``[-d_max_m, d_max_m]``
    (:func:`~.openloop.staircase_levels`, both signs, every inner level visited twice), each
    reached along ``ramp_s`` and held ``dwell_s``, run by the host loop from the pre-filled
    start; :func:`~.openloop.table_from_log` then turns the log into the table (steady rows'
    median position per level, hysteresis and monotonicity checked, saturated ends dropped
    with the reason).

    Parameters
    ----------
    config : RigConfig
    out_table : str or Path
        The table file (JSON).
    rig : callable, optional
        ``rig(config)`` -> a context manager giving a connected rig with ``run(log_path,
        **options)``: :class:`EmulatedRig` (default: in process, no load, seed 0) or
        :class:`~.rig.Rig` itself for the hardware.
    log_path : str or Path, optional
        The sweep's run log (default: ``NAME_calibration.csv`` beside the table).
    d_max_m : float
        Largest ``|d|`` [m], > 0.  The start's plunger positions bound it: on the emulated
        rig (200 steps pre-filled) 0.8 mm is about the most plunger 1 can retract.
    n_per_side : int
        Levels on each side of the start, >= 1.
    dwell_s, ramp_s : float
        Hold per level (> 0) and move between levels (>= 0) [s].
    split : {"geometry", "symmetric"}
        How ``d`` is shared between the plungers (:class:`~.openloop.SweepController`).
    load : str, optional
        What loads the payload during the sweep, for the provenance (default: the rig
        factory's ``load_description``, if it has one).
    overwrite : bool
        Replace an existing log and table.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ParameterError
        A bad parameter (named), levels outside the pumps' step range, or a log the table
        cannot be made from (see :func:`~.openloop.table_from_log`).
    FileExistsError
        The table or the log exists and ``overwrite`` is false (nothing has moved).
    ExperimentError
        The sweep did not complete (the loop's message; the pumps were stopped).
    """
    if not isinstance(config, RigConfig):
        raise ParameterError("config", config, "a RigConfig (load_config(...))")
    out_table = Path(out_table)
    if out_table.suffix.lower() != ".json":
        raise ParameterError("out_table", str(out_table), "a file name ending in .json")
    log_path = (out_table.with_name(f"{out_table.stem}_calibration.csv") if log_path is None
                else Path(log_path))
    if log_path.suffix.lower() != ".csv":
        raise ParameterError("log_path", str(log_path), "a file name ending in .csv")
    if not overwrite:
        for path in (out_table, log_path):
            if path.exists():
                raise FileExistsError(f"{path} exists: pass overwrite=True (--overwrite) to "
                                      "replace it")
    if rig is None:
        rig = EmulatedRig()
    if not callable(rig):
        raise ParameterError("rig", rig, "a rig factory: rig(config) -> a context manager "
                             "with run() (EmulatedRig(...), or Rig)")
    if load is None:
        load = getattr(rig, "load_description", None) or "not stated (pass load=...)"
    steps_per_m = config.steps_per_m
    start_m = config.syringe.start_steps / steps_per_m
    sweep = SweepController.for_rig(config, staircase_levels(d_max_m, n_per_side), dwell_s,
                                    start_m=start_m, ramp_s=ramp_s, split=split)
    meta = {"experiment": {"figure": "calibration", "name": log_path.stem,
                           "controller": sweep.name, "load": load,
                           "d_max_m": max(sweep.levels_m),
                           "n_per_side": int(n_per_side), "dwell_s": sweep.dwell_s,
                           "ramp_s": sweep.ramp_s, "table": str(out_table)}}
    wall = time.perf_counter()
    with rig(config) as connected:
        result = connected.run(log_path, controller=sweep,
                               schedule=SetpointSchedule.constant(0.0),
                               duration_s=sweep.duration_s, overwrite=overwrite, metadata=meta)
    wall = time.perf_counter() - wall
    if result.status != "completed":
        raise ExperimentError(f"the calibration sweep did not complete: {result.message} "
                              f"(log {log_path})")
    table = table_from_log(log_path, sweep, rig_config=config.as_dict(), load=load)
    table.save(out_table)
    log.info("calibration: %d points, x in [%.4g, %.4g] mm, %.1f s wall", len(table.x_m),
             table.x_m[0] * _M_TO_MM, table.x_m[-1] * _M_TO_MM, wall)
    return CalibrationResult(table, out_table, log_path, sweep, result.status, wall)


# ============================================================================ the plan


@dataclass(frozen=True)
class ExperimentPlan:
    """What :func:`run_experiments` runs (SI; loads in g).

    Attributes
    ----------
    loads_g : tuple of float
        Masses on the pulley for Figs. 5b and 6 [g].
    fig5_setpoint_m : float
        The constant setpoint of Figs. 5a and 5b [m]; inside the open-loop table's range.
    fig5_duration_s : float
        Control time of each Fig. 5 run [s].
    after_s : float
        Start of the Fig. 5 statistics window [s after control starts] (the paper: 135 s).
    seeds : tuple of int
        Noise seeds of the Fig. 5a repetitions (one run each, 50 g).
    fig5a_load_g : float
        The repetitions' load [g].
    fig6_schedule : str
        The Fig. 6 setpoint schedule (``t_s:x_star_m`` breakpoints).
    fig6_duration_s : float
    base_seed : int
        The noise seed of every run but the repetitions.
    sweep : dict
        :func:`calibrate`'s sweep options (``d_max_m``, ``n_per_side``, ``dwell_s``,
        ``ramp_s``).
    """

    loads_g: tuple = (50.0, 75.0, 100.0)
    fig5_setpoint_m: float = 0.5e-3
    fig5_duration_s: float = 60.0
    after_s: float = 30.0
    seeds: tuple = (1, 2, 3, 4, 5)
    fig5a_load_g: float = 50.0
    fig6_schedule: str = "0:0.001,20:-0.001,40:0"
    fig6_duration_s: float = 60.0
    base_seed: int = 0
    sweep: dict = field(default_factory=lambda: {"d_max_m": 0.8e-3, "n_per_side": 4,
                                                 "dwell_s": 4.0, "ramp_s": 1.0})

    @classmethod
    def quick(cls, **changes) -> "ExperimentPlan":
        """Short runs for tests: the same experiments, about a third of the time."""
        # The emulator's energy-shaping runs settle within 11.5 s (0-100 g): the window
        # starts after that, and each Fig. 6 segment leaves the 1 s hold after it.
        base = dict(fig5_duration_s=22.0, after_s=13.0, seeds=(1, 2, 3),
                    fig6_schedule="0:0.001,14:-0.001", fig6_duration_s=28.0,
                    sweep={"d_max_m": 0.8e-3, "n_per_side": 2, "dwell_s": 2.0,
                           "ramp_s": 1.0})
        base.update(changes)
        return cls(**base)

    def __post_init__(self):
        loads = self.loads_g
        if isinstance(loads, (str, bytes)) or not hasattr(loads, "__iter__"):
            raise ParameterError("loads_g", loads, "a sequence of masses in g")
        loads = tuple(_real(f"loads_g[{i}]", m, lambda v: v >= 0, "a mass >= 0 g")
                      for i, m in enumerate(loads))
        if not loads or len(set(loads)) != len(loads):
            raise ParameterError("loads_g", list(loads), "at least one mass, each once [g]")
        object.__setattr__(self, "loads_g", loads)
        seeds = self.seeds
        if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
            raise ParameterError("seeds", seeds, "a sequence of integer seeds")
        seeds = tuple(_integer(f"seeds[{i}]", s, lambda v: v >= 0, "an integer >= 0")
                      for i, s in enumerate(seeds))
        if len(seeds) < 2 or len(set(seeds)) != len(seeds):
            raise ParameterError("seeds", list(seeds), "at least two distinct seeds (a "
                                 "standard deviation across repetitions needs two)")
        object.__setattr__(self, "seeds", seeds)
        for name, ok, allowed in (("fig5_setpoint_m", lambda v: True, "a finite position in m"),
                                  ("fig5_duration_s", lambda v: v > 0, "> 0 s"),
                                  ("after_s", lambda v: 0 <= v < self.fig5_duration_s,
                                   f"in [0, fig5_duration_s = {self.fig5_duration_s!r}) s"),
                                  ("fig5a_load_g", lambda v: v >= 0, "a mass >= 0 g"),
                                  ("fig6_duration_s", lambda v: v > 0, "> 0 s")):
            object.__setattr__(self, name, _real(name, getattr(self, name), ok, allowed))
        object.__setattr__(self, "base_seed", _integer("base_seed", self.base_seed,
                                                       lambda v: v >= 0, "an integer >= 0"))
        schedule = SetpointSchedule.parse(self.fig6_schedule)
        if schedule.end_s >= self.fig6_duration_s:
            raise ParameterError("fig6_duration_s", self.fig6_duration_s,
                                 f"> the schedule's last breakpoint ({schedule.end_s!r} s)")
        unknown = set(self.sweep) - {"d_max_m", "n_per_side", "dwell_s", "ramp_s", "split"}
        if unknown:
            raise ParameterError("sweep", sorted(unknown), "options of calibrate(): d_max_m, "
                                 "n_per_side, dwell_s, ramp_s, split")
        object.__setattr__(self, "sweep", dict(self.sweep))

    def as_dict(self) -> dict:
        """JSON-ready."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class RunSpec:
    """One run of the plan.

    Attributes
    ----------
    name : str
        The log's stem (``fig5b_open_loop_100g``).
    figure : {"fig5a", "fig5b", "fig6", "table_check"}
    controller : {"energy_shaping", "open_loop"}
    load_g : float
    seed : int
    schedule : str
        The setpoint schedule (``SetpointSchedule.parse`` syntax).
    duration_s : float
    after_s : float or None
        The statistics window's start (Fig. 5), None: band rule (Fig. 6).
    """

    name: str
    figure: str
    controller: str
    load_g: float
    seed: int
    schedule: str
    duration_s: float
    after_s: float | None

    def metadata(self, table_path: Path | None) -> dict:
        meta = dataclasses.asdict(self)
        if self.controller == "open_loop" and table_path is not None:
            meta["table"] = str(table_path)
            meta["table_sha256"] = _sha256(table_path)
        return meta


def _g(load_g: float) -> str:
    return f"{load_g:g}".replace(".", "p") + "g"


def plan_runs(plan: ExperimentPlan) -> list:
    """Every run of ``plan`` (beside the calibration), in a fixed order.

    Returns
    -------
    list of RunSpec
        Fig. 5b: each load with both controllers, the setpoint ``fig5_setpoint_m``; the
        table's own check: the open loop without a load; Fig. 5a: one energy-shaping run
        per seed with ``fig5a_load_g``; Fig. 6: each load on ``fig6_schedule``.
    """
    x = repr(plan.fig5_setpoint_m)
    runs = []
    for m in plan.loads_g:
        for c in _CONTROLLERS:
            runs.append(RunSpec(f"fig5b_{c}_{_g(m)}", "fig5b", c, m, plan.base_seed, x,
                                plan.fig5_duration_s, plan.after_s))
    runs.append(RunSpec("table_check_open_loop_0g", "table_check", "open_loop", 0.0,
                        plan.base_seed, x, plan.fig5_duration_s, plan.after_s))
    for k, seed in enumerate(plan.seeds, 1):
        runs.append(RunSpec(f"fig5a_rep{k}_seed{seed}", "fig5a", "energy_shaping",
                            plan.fig5a_load_g, seed, x, plan.fig5_duration_s, plan.after_s))
    for m in plan.loads_g:
        runs.append(RunSpec(f"fig6_{_g(m)}", "fig6", "energy_shaping", m, plan.base_seed,
                            plan.fig6_schedule, plan.fig6_duration_s, None))
    return runs


def _execute(job: tuple) -> dict:
    """Run one :class:`RunSpec` on a fresh in-process emulator (a process pool's task)."""
    spec, config, log_path, table_path, rig_options = job
    from bellowpair.firmware_host.controllers import EnergyShapingController

    wall = time.perf_counter()
    try:
        if spec.controller == "open_loop":
            controller = OpenLoopController(OpenLoopTable.load(table_path))
        else:
            controller = EnergyShapingController(config.phys, config.control.gains,
                                                 envelope=config.envelope)
        factory = EmulatedRig(load_g=spec.load_g, seed=spec.seed, **rig_options)
        with factory(config) as rig:
            result = rig.run(log_path, controller=controller,
                             schedule=SetpointSchedule.parse(spec.schedule),
                             duration_s=spec.duration_s, overwrite=True,
                             metadata={"experiment": spec.metadata(
                                 None if table_path is None else Path(table_path))})
    except Exception as exc:  # noqa: BLE001 -- one failed run must not lose the others
        # The summary reports the run as missing (plan.json names it).
        return {"name": spec.name, "status": "error", "message": f"{type(exc).__name__}: "
                f"{exc}", "control_cycles": 0, "overruns": 0, "log": str(log_path),
                "wall_s": time.perf_counter() - wall}
    return {"name": spec.name, "status": result.status, "message": result.message,
            "control_cycles": result.control_cycles, "overruns": result.overruns,
            "log": str(log_path), "wall_s": time.perf_counter() - wall}


def _clear_logs(logs: Path) -> None:
    """Remove the logs of an earlier ``run_experiments`` in ``logs`` (and only those)."""
    if not logs.is_dir():
        return
    for csv_path in logs.glob("*.csv"):
        side = csv_path.with_suffix(".json")
        try:
            meta = json.loads(side.read_text(encoding="utf-8")).get("metadata") or {}
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(meta.get("experiment"), dict):
            csv_path.unlink()
            side.unlink()


def run_experiments(out_dir, *, quick: bool = False, seeds=None, loads_g=None,
                    plan: ExperimentPlan | None = None, config: RigConfig | None = None,
                    workers: int | None = None, progress=None) -> dict:
    """Reproduce Section IV-B on the emulator: calibrate, run, summarize.

    Writes ``OUT/openloop_table.json``, ``OUT/plan.json`` (the plan and its runs' names),
    ``OUT/logs/*.csv`` (+ sidecars), and through
    :func:`summarize` ``OUT/summary.json``, ``OUT/summary.md``, ``OUT/fig5a.png``,
    ``OUT/fig5b.png`` and ``OUT/fig6.png``.  Logs of an earlier run in ``OUT/logs`` are
    replaced.

    Parameters
    ----------
    out_dir : str or Path
    quick : bool
        Short runs (:meth:`ExperimentPlan.quick`), for tests.
    seeds : sequence of int, optional
        The Fig. 5a repetitions' seeds (default: the plan's, five).
    loads_g : sequence of float, optional
        The loads of Figs. 5b and 6 [g] (default 50, 75, 100).
    plan : ExperimentPlan, optional
        Everything at once (``quick``, ``seeds`` and ``loads_g`` then must not be given).
    config : RigConfig, optional
        Default: :data:`EMULATED_CONFIG`.  Its gains must be the experiment gains.
    workers : int, optional
        Processes running the runs in parallel (default: 2, or 1 on a one-core machine);
        1 runs them in this process.
    progress : callable, optional
        Called with one line of text per finished run.

    Returns
    -------
    dict
        The summary (as in ``summary.json``), plus ``"runs"``: each run's loop status and
        wall time.

    Raises
    ------
    ParameterError
        A bad option, gains other than the experiment gains, a Fig. 5 setpoint outside the
        table's calibrated range.
    ExperimentError
        The calibration did not complete.  A run that does not complete does not raise: the
        summary marks it (``complete: false``) and the CLI exits 1.
    """
    out = Path(out_dir)
    if plan is None:
        changes = {}
        if seeds is not None:
            changes["seeds"] = tuple(seeds) if hasattr(seeds, "__iter__") else seeds
        if loads_g is not None:
            changes["loads_g"] = tuple(loads_g) if hasattr(loads_g, "__iter__") else loads_g
        plan = ExperimentPlan.quick(**changes) if quick else ExperimentPlan(**changes)
    elif quick or seeds is not None or loads_g is not None:
        raise ParameterError("run_experiments options", "plan with quick/seeds/loads_g",
                             "either a plan or quick/seeds/loads_g, not both")
    if not isinstance(plan, ExperimentPlan):
        raise ParameterError("plan", plan, "an ExperimentPlan")
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    workers = _integer("workers", workers, lambda v: v >= 1, "an integer >= 1")
    if config is None:
        config = _load_default_config()
    elif not isinstance(config, RigConfig):
        raise ParameterError("config", config, "a RigConfig")
    experiment = GAIN_PRESETS["experiment"]
    if config.control.gains != experiment:
        g = config.control.gains
        raise ParameterError("control.gains", {"k_p": g.k_p, "k_m": g.k_m, "k_i": g.k_i,
                                               "alpha": g.alpha},
                             f"the experiment gains k_p = {experiment.k_p:g}, k_m = "
                             f"{experiment.k_m:g}, k_i = {experiment.k_i:g}, alpha = "
                             f"{experiment.alpha:g} (Section IV-B)")
    say = progress if progress is not None else (lambda line: None)

    logs = out / "logs"
    _clear_logs(logs)
    logs.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter()
    cal = calibrate(config, out / "openloop_table.json", rig=EmulatedRig(seed=plan.base_seed),
                    log_path=logs / "calibration.csv", overwrite=True, **plan.sweep)
    say(f"calibration: {len(cal.table.x_m)} points, x in [{cal.table.x_m[0] * 1e3:.3f}, "
        f"{cal.table.x_m[-1] * 1e3:.3f}] mm ({cal.wall_s:.1f} s)")
    if not cal.table.contains(plan.fig5_setpoint_m):
        raise ParameterError("fig5_setpoint_m", plan.fig5_setpoint_m,
                             f"a setpoint inside the open-loop table's calibrated range "
                             f"{list(cal.table.range_m)} m (calibrate wider, or choose "
                             "another setpoint)")

    specs = plan_runs(plan)
    # What should be there, for summarize() to notice a run that left no log.
    _write_atomic(out / "plan.json", json.dumps(
        {"plan": plan.as_dict(), "runs": [s.name for s in specs]}, indent=2,
        sort_keys=True) + "\n")
    jobs = [(s, config, logs / f"{s.name}.csv",
             cal.table_path if s.controller == "open_loop" else None, {}) for s in specs]
    results = []
    if workers == 1:
        for job in jobs:
            results.append(_execute(job))
            say(_progress_line(results[-1]))
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
            for done in pool.map(_execute, jobs):
                results.append(done)
                say(_progress_line(done))
    summary = summarize(out)
    failed = [r for r in results if r["status"] != "completed"]
    if failed:
        log.error("%d run(s) did not complete: %s", len(failed),
                  "; ".join(f"{r['name']}: {r['message']}" for r in failed))
    summary["runs"] = results
    summary["wall_s"] = time.perf_counter() - wall
    return summary


def _progress_line(done: dict) -> str:
    state = "" if done["status"] == "completed" else f": {done['message']}"
    return f"{done['name']}: {done['status']}{state} ({done['wall_s']:.1f} s)"


# ============================================================================ summary


def _log_entry(path: Path, out: Path) -> dict:
    try:
        rel = path.relative_to(out)
    except ValueError:
        rel = path
    return {"path": str(rel), "sha256": _sha256(path)}


def _window_moments(e: np.ndarray) -> tuple:
    if e.size == 0:
        return None, None, None
    return float(np.max(np.abs(e))), float(np.mean(e)), float(np.std(e))


def _fig5_run(data, after_s: float) -> dict:
    """A Fig. 5 run's figures from its log (one constant setpoint)."""
    band = error_statistics(data)                       # settling: the band rule
    fixed = error_statistics(data, after_s=after_s)     # window: the paper's fixed instant
    ctl = data.control_only()
    t, x = np.asarray(ctl["t"]), np.asarray(ctl["x"])
    seg = fixed.segments[0]
    final_mean = fixed.mean_error_m + seg.segment.x_star_m if fixed.n_after else float(x[-1])
    own = error_statistics(t, x, np.full(t.size, final_mean))
    return {
        "x_star_m": seg.segment.x_star_m,
        "settled": band.settled,
        "settling_s": band.settling_time_s,
        "settling_final_s": own.settling_time_s,
        "final_position_m": final_mean,
        "after_s": after_s,
        "window_start_s": seg.window_start_s,
        "n_after": fixed.n_after,
        "max_error_m": fixed.max_abs_error_m,
        "mean_error_m": fixed.mean_error_m,
        "std_error_m": fixed.std_error_m,
    }


def _repeatability(runs: list, after_s: float) -> dict:
    """Fig. 5a's statistics from the repetitions' logs: ``runs`` is a list of control-phase
    RunLogData (same setpoint)."""
    t0 = np.asarray(runs[0]["t"])
    lo = max(float(np.asarray(d["t"])[0]) for d in runs)
    hi = min(float(np.asarray(d["t"])[-1]) for d in runs)
    grid = t0[(t0 >= lo) & (t0 <= hi)]
    xs = np.vstack([np.interp(grid, np.asarray(d["t"]), np.asarray(d["x"])) for d in runs])
    std_t = np.std(xs, axis=0)                          # across repetitions, normalised by N
    window = grid - t0[0] >= after_s
    if not window.any():
        raise ExperimentError(f"the Fig. 5a repetitions share no time after after_s = "
                              f"{after_s!r} s (common span [{lo!r}, {hi!r}] s)")
    k = int(np.argmax(np.where(window, std_t, -np.inf)))
    pooled, per_run_std = [], []
    for d in runs:
        st = error_statistics(d, after_s=after_s)
        seg = st.segments[0]
        t, e = np.asarray(d["t"]), np.asarray(d["x"]) - np.asarray(d["x_star"])
        win = e[t >= seg.window_start_s] if seg.window_start_s is not None else e[:0]
        pooled.append(win)
        per_run_std.append(st.std_error_m)
    mx, mean, std = _window_moments(np.concatenate(pooled))
    return {"max_std_m": float(std_t[k]), "max_std_at_s": float(grid[k]),
            "grid_points": int(window.sum()), "max_error_m": mx, "mean_error_m": mean,
            "std_error_m": std, "max_run_std_m": max(per_run_std)}


def _fig6_run(data) -> dict:
    st = error_statistics(data)
    segments = [{"x_star_m": s.segment.x_star_m, "start_s": s.segment.start_s,
                 "settled": s.settled, "settling_s": s.settling_time_s,
                 "max_error_m": s.max_abs_error_m, "mean_error_m": s.mean_error_m,
                 "std_error_m": s.std_error_m} for s in st.segments]
    return {"settled": st.settled, "max_settling_s": st.settling_time_s,
            "segments": segments}


def summarize(out_dir, *, write: bool = True) -> dict:
    """The summary of the experiments logged under ``OUT/logs``, recomputed from the logs.

    Every log whose sidecar's metadata has an ``"experiment"`` entry (as
    :func:`run_experiments` writes it) is re-read with :func:`~.report.read_log`; its
    figures come from :func:`~.report.error_statistics` on what it logged (see the module
    docstring for the definitions), and the summary records its path (relative to
    ``OUT``) and sha256.  With ``OUT/plan.json`` (written by :func:`run_experiments`), a
    planned run without a log is a problem too.

    Parameters
    ----------
    out_dir : str or Path
    write : bool
        Write ``summary.json``, ``summary.md`` and the figures ``fig5a.png``, ``fig5b.png``,
        ``fig6.png`` into ``OUT`` (False: only return the summary).

    Returns
    -------
    dict
        ``fig5b``: one entry per load and controller (``load_g``, ``controller``,
        ``settling_s``, ``max_error_m``, ``mean_error_m``, ``std_error_m``, ...);
        ``fig5a``: ``repetitions``, ``max_std_m``, ``max_error_m``, ``mean_error_m``,
        ``std_error_m``, ...; ``fig6``; ``table_check``; ``table``; ``logs``; ``paper``;
        ``complete`` (every run completed and has statistics); ``problems``.

    Raises
    ------
    ExperimentError
        No experiment logs under ``OUT/logs``.
    """
    out = Path(out_dir)
    logs_dir = out / "logs"
    found = []
    for csv_path in sorted(logs_dir.glob("*.csv")) if logs_dir.is_dir() else []:
        data = read_log(csv_path)
        spec = data.metadata.get("experiment")
        if isinstance(spec, dict):
            found.append((csv_path, data, spec))
    if not found:
        raise ExperimentError(f"no experiment logs in {logs_dir} (run run_experiments, or "
                              "`make experiments`, first)")
    problems, logs, control = [], [], {}
    planned = out / "plan.json"
    if planned.is_file():
        try:
            names = json.loads(planned.read_text(encoding="utf-8"))["runs"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ExperimentError(f"{planned} is not the plan run_experiments writes "
                                  f"({exc})") from None
        have = {path.stem for path, _, _ in found}
        problems += [f"no log for the planned run {name} (it failed to start; see "
                     "run_experiments' output)" for name in names if name not in have]
    by_figure = {f: [] for f in _FIGURES + ("calibration",)}
    for path, data, spec in found:
        entry = _log_entry(path, out)
        overrun = data.columns.get("overrun")
        entry.update(name=path.stem, figure=spec.get("figure"), rows=data.n_rows,
                     end_reason=data.end_reason,
                     overruns=None if overrun is None else int(np.nansum(overrun)),
                     controller=spec.get("controller"), load_g=spec.get("load_g"),
                     seed=spec.get("seed"))
        logs.append(entry)
        if data.end_reason != "completed":
            problems.append(f"{entry['path']}: the run did not complete "
                            f"({data.end_reason or 'not closed'})")
        figure = spec.get("figure")
        if figure not in by_figure:
            problems.append(f"{entry['path']}: unknown figure {figure!r}")
            continue
        by_figure[figure].append((path, data, spec, entry))

    def analysed(path, data, fn, *args):
        try:
            return fn(data, *args)
        except ParameterError as exc:  # e.g. a run that never reached control
            problems.append(f"{_log_entry(path, out)['path']}: no statistics ({exc})")
            return None

    summary = {"format": "bellowpair.experiments_summary", "format_version": 1,
               "out_dir": str(out), "paper": PAPER, "band_m": DEFAULT_BAND_M,
               "hold_s": DEFAULT_HOLD_S}
    fig5b = []
    for path, data, spec, entry in by_figure["fig5b"]:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        row = {"load_g": spec["load_g"], "controller": spec["controller"],
               "seed": spec["seed"], "log": entry["path"]}
        row.update(stats or {k: None for k in ("settling_s", "max_error_m", "mean_error_m",
                                               "std_error_m")})
        fig5b.append(row)
        if stats:
            control[path.stem] = data.control_only()
    fig5b.sort(key=lambda r: (r["load_g"], _CONTROLLERS.index(r["controller"])
                              if r["controller"] in _CONTROLLERS else 9))
    summary["fig5b"] = fig5b

    checks = []
    for path, data, spec, entry in by_figure["table_check"]:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        checks.append({"load_g": spec["load_g"], "controller": spec["controller"],
                       "log": entry["path"], **(stats or {})})
        if stats:
            control[path.stem] = data.control_only()
    summary["table_check"] = checks

    reps = sorted(by_figure["fig5a"], key=lambda item: item[0].stem)
    fig5a = {"repetitions": len(reps), "seeds": [s["seed"] for _, _, s, _ in reps],
             "load_g": reps[0][2]["load_g"] if reps else None,
             "after_s": reps[0][2]["after_s"] if reps else None,
             "logs": [e["path"] for _, _, _, e in reps], "per_run": []}
    usable = []
    for path, data, spec, entry in reps:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        fig5a["per_run"].append({"seed": spec["seed"], "log": entry["path"], **(stats or {})})
        if stats:
            usable.append(data.control_only())
            control[path.stem] = usable[-1]
    if len({s["after_s"] for _, _, s, _ in reps}) > 1 or len(
            {s["schedule"] for _, _, s, _ in reps}) > 1:
        problems.append("the Fig. 5a repetitions differ in setpoint or window")
    keys = ("max_std_m", "max_std_at_s", "max_error_m", "mean_error_m", "std_error_m",
            "max_run_std_m")
    if len(usable) >= 2 and len(usable) == len(reps):
        fig5a.update(_repeatability(usable, fig5a["after_s"]))
    else:
        problems.append(f"Fig. 5a: {len(usable)} usable repetition(s) of {len(reps)}: no "
                        "repeatability statistics")
        fig5a.update(dict.fromkeys(keys))
    summary["fig5a"] = fig5a

    fig6 = []
    for path, data, spec, entry in by_figure["fig6"]:
        stats = analysed(path, data, _fig6_run)
        fig6.append({"load_g": spec["load_g"], "controller": spec["controller"],
                     "schedule": spec["schedule"], "log": entry["path"], **(stats or {})})
        if stats:
            control[path.stem] = data.control_only()
    fig6.sort(key=lambda r: r["load_g"])
    summary["fig6"] = fig6

    summary["setup"] = _setup([(path, data) for path, data, _ in found], out, problems)
    summary["table"] = _table_summary(out, by_figure["calibration"], problems)
    summary["logs"] = logs
    summary["claims"] = _claims(summary)
    summary["complete"] = not problems
    summary["problems"] = problems
    if write:
        text = json.dumps(summary, indent=2, sort_keys=True, allow_nan=False) + "\n"
        _write_atomic(out / "summary.json", text)
        _write_atomic(out / "summary.md", _markdown(summary))
        _plot_fig5b(summary, control, out / "fig5b.png")
        _plot_fig5a(summary, control, out / "fig5a.png")
        _plot_fig6(summary, control, out / "fig6.png")
    return summary


def _setup(found: list, out: Path, problems: list) -> dict:
    """The set-up the logs record (their sidecars' metadata), checked to be one set-up."""
    seen = {}
    for path, data in found:
        meta = data.metadata
        control = (meta.get("config") or {}).get("control") or {}
        emulator = meta.get("emulator") or {}
        setup = {"gains": control.get("gains"), "k_U": control.get("k_U"),
                 "sample_rate_hz": control.get("sample_rate_hz"),
                 "stepper_mapping": control.get("stepper_mapping"),
                 "model": (meta.get("config") or {}).get("model"),
                 "emulator_kind": emulator.get("kind"),
                 "mismatch_factors": emulator.get("mismatch_factors"),
                 "noise_std_mbar": emulator.get("noise_std_mbar"),
                 "position_noise_m": emulator.get("position_noise_m")}
        key = json.dumps(setup, sort_keys=True, default=str)
        seen.setdefault(key, (setup, []))[1].append(_log_entry(path, out)["path"])
    if len(seen) > 1:
        problems.append("the logs come from different set-ups: " + "; ".join(
            f"{', '.join(paths)}" for _, paths in seen.values()))
    return next(iter(seen.values()))[0]


def _table_summary(out: Path, calibration: list, problems: list) -> dict | None:
    path = out / "openloop_table.json"
    if not path.is_file():
        problems.append(f"no open-loop table {path}")
        return None
    table = OpenLoopTable.load(path)
    info = {"path": "openloop_table.json", "sha256": _sha256(path),
            "points": len(table.x_m), "range_m": list(table.range_m),
            "dropped_levels": [d["levels"] for d in table.provenance.get("dropped", [])],
            "dropped": [{"levels": d["levels"], "d_m": d["d_m"], "reason": d["reason"]}
                        for d in table.provenance.get("dropped", [])],
            "source_log_sha256": table.provenance.get("source_log_sha256"),
            "calibration_log": None}
    if calibration:
        cal_path, _, _, entry = calibration[0]
        info["calibration_log"] = entry["path"]
        if entry["sha256"] != info["source_log_sha256"]:
            problems.append(f"the open-loop table was not built from {entry['path']} (its "
                            "provenance names another log's sha256)")
    else:
        problems.append("no calibration log under logs/")
    return info


def _claims(s: dict) -> dict:
    """The paper's claims, checked on our figures (None where a figure is missing)."""
    rows = {(r["load_g"], r["controller"]): r for r in s["fig5b"]}
    loads = sorted({r["load_g"] for r in s["fig5b"]})
    es = [rows.get((m, "energy_shaping")) for m in loads]
    ol = [rows.get((m, "open_loop")) for m in loads]

    def ok(values):
        return None if any(v is None for v in values) else all(values)

    regardless = ok([None if r is None or r.get("settled") is None else r["settled"]
                     for r in es])
    more_accurate = ok([None if a is None or b is None or a.get("mean_error_m") is None
                        or b.get("max_error_m") is None
                        else abs(a["mean_error_m"]) > b["max_error_m"]
                        for a, b in zip(ol, es)])
    faster = ok([None if a is None or b is None or a.get("settling_final_s") is None
                 or b.get("settling_s") is None
                 else a["settling_final_s"] < b["settling_s"] for a, b in zip(ol, es)])
    both_sides = ok([r.get("settled") for r in s["fig6"]]) if s["fig6"] else None
    settled_before_window = ok([None if r is None or r.get("settling_s") is None
                                else r["settling_s"] <= r["after_s"] for r in es]
                               + [None if r.get("settling_s") is None
                                  else r["settling_s"] <= r["after_s"]
                                  for r in s["fig5a"]["per_run"]])
    return {"fig4_reaches_setpoint_regardless_of_load": regardless,
            "fig5b_open_loop_error_exceeds_energy_shaping_max_error": more_accurate,
            "fig5b_open_loop_settles_faster": faster,
            "fig6_every_segment_settles_under_every_load": both_sides,
            "energy_shaping_settled_before_the_statistics_window": settled_before_window}


# ---------------------------------------------------------------------------- markdown


def _mm(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value * _M_TO_MM:.{digits}f}"


def _s(value) -> str:
    return "never" if value is None else f"{value:.1f}"


def _compare(ours, paper) -> str:
    if ours is None:
        return "ours is missing (see the problems above)"
    ratio = ours / paper
    if 0.8 <= ratio <= 1.25:
        return f"ours is within 25 % of the paper's ({ratio:.2f} times)"
    return f"ours is {ratio:.2f} times the paper's"


def _verdict(value, yes: str, no: str) -> str:
    return {True: yes, False: no, None: "not decidable (figures missing)."}[value]


def _span(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    lo, hi = f"{min(values):.1f}", f"{max(values):.1f}"
    return f"{lo} s" if lo == hi else f"{lo}-{hi} s"


def _markdown(s: dict) -> str:
    a, p, setup = s["fig5a"], PAPER["fig5a"], s["setup"]
    sigma = setup.get("position_noise_m")
    g = setup.get("gains") or {}
    mismatch = ", ".join(f"{k} x{v:g}" for k, v in (setup.get("mismatch_factors") or {}).items())
    lines = ["# Section IV-B on the emulator", "",
             "Computed from the run logs under `logs/` (listed at the end with their "
             "sha256) by `bellowpair.firmware_host.analysis.experiments.summarize`; errors "
             "`e = x - x*`, in mm.  Set-up, as the logs record it: "
             f"{setup.get('emulator_kind', '-')}, model mismatch "
             f"{mismatch or 'none'}, "
             f"pressure noise {setup.get('noise_std_mbar', '-')} mbar, position noise "
             f"{_mm(sigma, 4)} mm (standard deviations); gains k_p = {g.get('k_p')}, "
             f"k_m = {g.get('k_m')}, k_i = {g.get('k_i')}, alpha = {g.get('alpha')}, "
             f"k_U = {setup.get('k_U')}, {setup.get('sample_rate_hz')} Hz.", ""]
    if s["problems"]:
        lines += ["**Problems:**", ""] + [f"- {p_}" for p_ in s["problems"]] + [""]

    load = "-" if a["load_g"] is None else f"{a['load_g']:g}"
    lines += [f"## Fig. 5a: repeatability (energy shaping, {load} g)", "",
              f"{a['repetitions']} repetitions (noise seeds {a['seeds']}), statistics from "
              f"t = {a['after_s']} s (the paper: t = 135 s), pooled over the repetitions.", "",
              "| figure | paper [mm] | ours [mm] |", "|---|---|---|"]
    names = (("max std across repetitions", "max_std_m"),
             ("max error after settling", "max_error_m"),
             ("mean error after settling", "mean_error_m"),
             ("std of the error after settling", "std_error_m"))
    for label, key in names:
        lines.append(f"| {label} | {_mm(p[key])} | {_mm(a.get(key), 4)} |")
    lines.append(f"| (largest single-run std) | - | {_mm(a.get('max_run_std_m'), 4)} |")
    lines += ["", "Differences:", ""]
    if a.get("max_std_m") is not None and sigma:
        lines.append(
            f"- Max std across repetitions: {_compare(a['max_std_m'], p['max_std_m'])}.  "
            "Our repetitions differ only in the sensor noise's seed (one plant, one start, "
            "the mass hung at the same instant), so this figure measures the noise: the "
            "standard deviation across the runs at one instant scatters around the position "
            f"noise's {_mm(sigma, 4)} mm, and the maximum over the window's "
            f"{a['grid_points']} instants is an extreme of that scatter "
            f"({a['max_std_m'] / sigma:.1f} times the noise).  The paper's repetitions "
            "differed also in the re-filled start, the hand-attached mass and the rig's "
            "drift, under another tracker's noise: a similar magnitude does not mean equally "
            "repeatable mechanics.")
    if a.get("max_error_m") is not None and a.get("std_error_m"):
        lines.append(
            f"- Max error after settling: {_compare(a['max_error_m'], p['max_error_m'])}.  "
            f"Ours is {a['max_error_m'] / a['std_error_m']:.1f} times our standard deviation, "
            "as the largest of many samples of a nearly white noise is; the paper's is "
            f"{p['max_error_m'] / p['std_error_m']:.1f} times its own, which suggests an error "
            "dominated by slower deviations than white noise (the paper names the syringe "
            "pumps and steppers as unmodelled); the emulator has none of those.")
    if a.get("mean_error_m") is not None:
        lines.append(
            f"- Mean error: {_compare(a['mean_error_m'], p['mean_error_m'])}.  The integral "
            "action (k_i) drives the mean to zero against a constant force; on the emulator "
            "what remains is the noise's average over the window (standard error about "
            f"{_mm(a['std_error_m'] / math.sqrt(max(1, a['grid_points'] * a['repetitions'])), 4)}"
            " mm) and the steps' quantisation; the paper does not say what its 0.006 mm "
            "offset comes from.")
    if a.get("std_error_m") is not None and sigma:
        lines.append(
            f"- Std of the error: {_compare(a['std_error_m'], p['std_error_m'])}.  Ours is "
            f"{a['std_error_m'] / sigma:.2f} times the emulator's position noise, which is "
            "its floor; the paper's includes its tracking noise and the slower deviations "
            "above.")

    es = [r for r in s["fig5b"] if r["controller"] == "energy_shaping"]
    x_star = next((r.get("x_star_m") for r in s["fig5b"] if r.get("x_star_m") is not None),
                  None)
    lines += ["", "## Fig. 5b: energy shaping vs open loop under load", "",
              f"Setpoint x* = {_mm(x_star)} mm (inside the open-loop table's calibrated "
              "range), the mass hung when control starts.  Settling: |e| <= "
              f"{_mm(s['band_m'], 2)} mm from then to the end (band rule); the errors are "
              "over the statistics window.", "",
              "| load [g] | controller | settling [s] | settles to its own final value "
              "[s] | window from [s] | max error [mm] | mean error [mm] | std [mm] |",
              "|---|---|---|---|---|---|---|---|"]
    for r in s["fig5b"] + s["table_check"]:
        lines.append(f"| {r['load_g']:g} | {r['controller']} | {_s(r.get('settling_s'))} | "
                     f"{_s(r.get('settling_final_s'))} | {r.get('after_s', '-')} | "
                     f"{_mm(r.get('max_error_m'), 4)} | {_mm(r.get('mean_error_m'), 4)} | "
                     f"{_mm(r.get('std_error_m'), 4)} |")
    if s["table_check"]:
        lines += ["", "(The 0 g open-loop row checks the table itself: it was calibrated "
                  "without a load.)"]
    lines += ["", "Differences:", ""]
    c = s["claims"]
    ol = {r["load_g"]: r for r in s["fig5b"] if r["controller"] == "open_loop"}
    ol_errors = ", ".join(f"{_mm(r.get('mean_error_m'))} mm at {m:g} g"
                          for m, r in sorted(ol.items()))
    lines.append(
        "- The paper gives no numbers for Fig. 5b, only that the loads cause noticeable "
        "position errors in open loop: "
        + _verdict(c["fig5b_open_loop_error_exceeds_energy_shaping_max_error"],
                   "reproduced: under every load the open loop's mean error exceeds the "
                   "energy-shaping controller's maximum error after settling.",
                   "NOT reproduced under every load here (see the table).")
        + f"  The open loop's mean errors ({ol_errors}) grow with the load: the table holds "
          "the plungers where the unloaded sweep put the payload, and the load compresses "
          "the compliant fluid and tubing of this rig.")
    lines.append(
        "- 'The open-loop approach yields a faster response': "
        + _verdict(c["fig5b_open_loop_settles_faster"],
                   "reproduced: under every load the open loop stops moving (settles to its "
                   f"own final value, {_span(r.get('settling_final_s') for r in ol.values())})"
                   " sooner than the energy-shaping controller settles on x* "
                   f"({_span(r.get('settling_s') for r in es)}).",
                   "NOT reproduced under every load here (see the table).")
        + "  The open loop waits only for the steppers and the fluid; the feedback loop's "
          "transient is set by its gains and k_U (0.7 here, the paper's empirical 6 there; "
          "rig_emulated.toml says why 6 diverges on this emulator).")
    lines.append(
        "- Fig. 4's 'regardless of the external forces': "
        + _verdict(c["fig4_reaches_setpoint_regardless_of_load"],
                   "every energy-shaping run settled within the band.",
                   "some energy-shaping run did not settle within the band (see the table).")
        + f"  Our settling times ({_span(r.get('settling_s') for r in es)}) are shorter than "
          "the paper's (it reads its errors after 135 s): the emulated plant is the "
          "controller's model with the mismatch above, without the syringe and stepper "
          "dynamics the paper names as the cause of its slower settling.")
    if c["energy_shaping_settled_before_the_statistics_window"] is False:
        lines.append("- Warning: some energy-shaping run had not settled when its "
                     "statistics window began; its errors include the transient.")

    lines += ["", "## Fig. 6: setpoints on both sides of the start (energy shaping)", "",
              "| load [g] | schedule | segment x* [mm] | settling [s] | max error after "
              "settling [mm] | mean [mm] | std [mm] |", "|---|---|---|---|---|---|---|"]
    for r in s["fig6"]:
        for seg in r.get("segments") or []:
            lines.append(f"| {r['load_g']:g} | `{r['schedule']}` | {_mm(seg['x_star_m'])} | "
                         f"{_s(seg['settling_s'])} | {_mm(seg['max_error_m'], 4)} | "
                         f"{_mm(seg['mean_error_m'], 4)} | {_mm(seg['std_error_m'], 4)} |")
    settle = [seg.get("settling_s") for r in s["fig6"] for seg in r.get("segments") or []]
    lines += ["", "Differences:", ""]
    lines.append(
        "- The paper shows the same tuning working on both sides of the start, with a "
        "transient similar to Fig. 4, without numbers: "
        + _verdict(c["fig6_every_segment_settles_under_every_load"],
                   f"reproduced: every segment under every load settled, in {_span(settle)}.",
                   f"NOT every segment settled here (the settled ones: {_span(settle)}).")
        + "  Our schedule's setpoints are our choice (the paper's can only be read off its "
          "figure); after settling the band rule bounds the maximum error by the band, so "
          "the transients, not the errors, are the comparison here.")

    t = s["table"]
    lines += ["", "## Open-loop table", ""]
    if t:
        lines.append(f"`{t['path']}` (sha256 `{t['sha256'][:16]}...`): {t['points']} points, "
                     f"x in [{_mm(t['range_m'][0])}, {_mm(t['range_m'][1])}] mm, built from "
                     f"`{t['calibration_log']}`; levels dropped at the sweep's ends: "
                     f"{'none' if not t['dropped'] else ''}")
        lines += [f"- levels {d['levels']} (d = {_mm(d['d_m'])} mm): {d['reason']}"
                  for d in t["dropped"]]
    lines += ["", "## Logs", "", "| log | rows | overruns | end | sha256 |",
              "|---|---|---|---|---|"]
    for e in s["logs"]:
        lines.append(f"| `{e['path']}` | {e['rows']} | {e['overruns']} | {e['end_reason']} | "
                     f"`{e['sha256']}` |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- figures


def _figure(rows: int, cols: int, size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)  # explicit Agg canvas: no pyplot, no global backend switch
    return fig, fig.subplots(rows, cols, squeeze=False)


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)


def _stem(log_rel: str) -> str:
    return Path(log_rel).stem


def _plot_fig5b(s: dict, control: dict, path: Path) -> None:
    fig, axes = _figure(1, 2, (11.0, 4.5))
    for ax, ctl, title in zip(axes[0], _CONTROLLERS, ("(a) energy shaping",
                                                      "(b) open loop (lookup table)")):
        drawn = False
        for r in s["fig5b"]:
            data = control.get(_stem(r["log"]))
            if r["controller"] != ctl or data is None:
                continue
            ax.plot(data["t"], np.asarray(data["x"]) * _M_TO_MM, lw=0.9,
                    label=f"{r['load_g']:g} g")
            if not drawn:
                ax.plot(data["t"], np.asarray(data["x_star"]) * _M_TO_MM, "k--", lw=1.0,
                        label="$x^*$")
                drawn = True
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel("position $x$ [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle("Fig. 5b on the emulator: loads on the pulley from t = 0")
    _save(fig, path)


def _plot_fig5a(s: dict, control: dict, path: Path) -> None:
    a = s["fig5a"]
    fig, axes = _figure(2, 1, (8.0, 7.0))
    top, bottom = axes[0, 0], axes[1, 0]
    runs = [(r, control.get(_stem(r["log"]))) for r in a["per_run"]]
    runs = [(r, d) for r, d in runs if d is not None]
    for r, d in runs:
        top.plot(d["t"], np.asarray(d["x"]) * _M_TO_MM, lw=0.8, label=f"seed {r['seed']}")
    if runs:
        d0 = runs[0][1]
        top.plot(d0["t"], np.asarray(d0["x_star"]) * _M_TO_MM, "k--", lw=1.0, label="$x^*$")
    if len(runs) >= 2:
        t0 = np.asarray(runs[0][1]["t"])
        xs = np.vstack([np.interp(t0, np.asarray(d["t"]), np.asarray(d["x"]))
                        for _, d in runs])
        bottom.plot(t0, np.std(xs, axis=0) * _M_TO_MM, lw=0.8,
                    label="std across repetitions")
    if a.get("max_std_m") is not None:
        bottom.plot([a["max_std_at_s"]], [a["max_std_m"] * _M_TO_MM], "rv",
                    label=f"max after {a['after_s']:g} s: {a['max_std_m'] * _M_TO_MM:.4f} mm")
    for ax in (top, bottom):
        if a.get("after_s") is not None:
            ax.axvline(a["after_s"], color="tab:green", ls=":", lw=1.0,
                       label="statistics from")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        ax.set_xlabel("time $t$ [s]")
    top.set_ylabel("position $x$ [mm]")
    bottom.set_ylabel("std of $x$ across repetitions [mm]")
    top.set_title(f"(a) {a['repetitions']} repetitions, energy shaping, "
                  f"{a['load_g'] if a['load_g'] is not None else '-'} g", fontsize=10)
    fig.suptitle("Fig. 5a on the emulator: repeatability")
    _save(fig, path)


def _plot_fig6(s: dict, control: dict, path: Path) -> None:
    fig, axes = _figure(1, 1, (9.0, 4.5))
    ax = axes[0, 0]
    drawn = False
    for r in s["fig6"]:
        d = control.get(_stem(r["log"]))
        if d is None:
            continue
        ax.plot(d["t"], np.asarray(d["x"]) * _M_TO_MM, lw=0.9, label=f"{r['load_g']:g} g")
        if not drawn:
            ax.plot(d["t"], np.asarray(d["x_star"]) * _M_TO_MM, "k--", lw=1.0, label="$x^*$")
            drawn = True
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("position $x$ [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title("Fig. 6 on the emulator: energy shaping, setpoints on both sides of the "
                 "start", fontsize=10)
    _save(fig, path)


# ============================================================================ CLI glue


def add_calibrate_arguments(parser):
    """Add the options of ``bellowpair calibrate`` to an ``argparse`` parser; return it.

    ``--out TABLE.json``, ``--log CSV``, ``--rig {in-process,pty,hardware}``,
    ``--d-max-mm``, ``--levels-per-side``, ``--dwell-s``, ``--ramp-s``, ``--split``,
    ``--load-g``, ``--seed``, ``--overwrite``, ``--config``, ``--set``.  The subcommand runs
    :func:`run_calibrate`.
    """
    parser.add_argument("--out", metavar="TABLE.json", default="build/openloop_table.json",
                        help="the open-loop table (default: build/openloop_table.json)")
    parser.add_argument("--log", metavar="CSV", default=None,
                        help="the sweep's run log (default: TABLE_calibration.csv beside "
                             "the table)")
    parser.add_argument("--rig", choices=("in-process", "pty", "hardware"),
                        default="in-process",
                        help="where to run the sweep: the emulator in process, faster than "
                             "real time (default); the emulator over pseudo-terminals in "
                             "real time; or the rig of --config (its ports and position "
                             "source)")
    parser.add_argument("--d-max-mm", type=float, default=0.8,
                        help="largest differential plunger displacement |p2 - p1|, mm "
                             "(default %(default)g)")
    parser.add_argument("--levels-per-side", type=int, default=4,
                        help="staircase levels on each side of the start (default "
                             "%(default)d)")
    parser.add_argument("--dwell-s", type=float, default=4.0,
                        help="hold per level, s (default %(default)g)")
    parser.add_argument("--ramp-s", type=float, default=1.0,
                        help="move between levels, s (default %(default)g)")
    parser.add_argument("--split", choices=("geometry", "symmetric"), default="geometry",
                        help="how a displacement is shared between the plungers (default "
                             "%(default)s)")
    parser.add_argument("--load-g", type=float, default=0.0,
                        help="mass on the pulley during the sweep, g: hung by the emulator, "
                             "recorded for the hardware (default %(default)g)")
    parser.add_argument("--seed", type=int, default=0,
                        help="the emulator's noise seed (default %(default)d)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing table and log")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_calibrate(args) -> int:
    """Run ``bellowpair calibrate``: the sweep, then the table.

    Returns
    -------
    int
        0 on success; 1 if the sweep did not complete; 2 on bad input (the message, naming
        the option or file, on stderr).
    """
    prog = "bellowpair calibrate"
    try:
        check("--d-max-mm", args.d_max_mm, math.isfinite(args.d_max_mm) and args.d_max_mm > 0,
              "> 0 mm")
        check("--load-g", args.load_g, math.isfinite(args.load_g) and args.load_g >= 0,
              ">= 0 g")
        config = config_from_args(args)
        if args.rig == "hardware":
            from bellowpair.firmware_host.rig import Rig

            rig = Rig
            load = (f"{args.load_g:g} g on the pulley (stated on the command line)"
                    if args.load_g else "no load (stated on the command line)")
        else:
            rig = EmulatedRig(load_g=args.load_g, seed=args.seed,
                              realtime=args.rig == "pty")
            load = None
        result = calibrate(config, args.out, rig=rig, log_path=args.log,
                           d_max_m=args.d_max_mm * 1e-3, n_per_side=args.levels_per_side,
                           dwell_s=args.dwell_s, ramp_s=args.ramp_s, split=args.split,
                           load=load, overwrite=args.overwrite)
    except (ParameterError, FileExistsError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. a rig whose position source needs an object
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except (ExperimentError, PumpError, PositionError) as exc:
        # The pumps are stopped (Rig's exit) before this is printed.
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    t = result.table
    print(f"calibration sweep: {len(result.sweep.levels_m)} levels, "
          f"{result.sweep.duration_s:g} s of control, {result.wall_s:.1f} s wall; log "
          f"{result.log_path}")
    print(f"table: {len(t.x_m)} points, x in [{t.x_m[0] * 1e3:.4f}, {t.x_m[-1] * 1e3:.4f}] mm"
          + (f"; dropped as saturated: {[d['levels'] for d in t.provenance['dropped']]}"
             if t.provenance.get("dropped") else ""))
    print(f"wrote {result.table_path}")
    return 0


def _seeds(text: str) -> list:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError("--seeds", text, "comma-separated integers, e.g. 1,2,3,4,5") \
            from None


def add_experiments_arguments(parser):
    """Add the options of ``bellowpair experiments`` to an ``argparse`` parser; return it.

    ``--out DIR``, ``--quick``, ``--seeds 1,2,3,4,5``, ``--load-g G [G ...]``,
    ``--workers``, ``--config``, ``--set``.  The subcommand runs :func:`run_experiments_cli`.
    """
    parser.add_argument("--out", metavar="DIR", default="build/experiments",
                        help="output folder (default: build/experiments)")
    parser.add_argument("--quick", action="store_true",
                        help="short runs (for tests): the same experiments in about a third "
                             "of the time")
    parser.add_argument("--seeds", default=None,
                        help="noise seeds of the Fig. 5a repetitions, comma-separated "
                             "(default 1,2,3,4,5; quick: 1,2,3)")
    parser.add_argument("--load-g", type=float, nargs="+", default=None, dest="loads_g",
                        help="masses on the pulley for Figs. 5b and 6, g (default 50 75 100)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel processes (default: 2, or 1 on a one-core machine)")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_experiments_cli(args) -> int:
    """Run ``bellowpair experiments`` (``make experiments``).

    Returns
    -------
    int
        0 if every run completed and the summary is complete; 1 otherwise (the problems on
        stderr); 2 on bad input.
    """
    prog = "bellowpair experiments"
    try:
        seeds = None if args.seeds is None else _seeds(args.seeds)
        config = config_from_args(args)
        summary = run_experiments(args.out, quick=args.quick, seeds=seeds,
                                  loads_g=args.loads_g, config=config, workers=args.workers,
                                  progress=print)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except ExperimentError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out)
    a = summary["fig5a"]
    print(f"Fig. 5a ({a['repetitions']} repetitions): max std {_mm(a['max_std_m'], 4)} mm "
          f"(paper 0.022), max error {_mm(a['max_error_m'], 4)} mm (0.043), mean "
          f"{_mm(a['mean_error_m'], 4)} mm (0.006), std {_mm(a['std_error_m'], 4)} mm (0.033)")
    for r in summary["fig5b"]:
        print(f"Fig. 5b {r['load_g']:>5g} g {r['controller']:<15} settling "
              f"{_s(r.get('settling_s')):>6} s, max error {_mm(r['max_error_m'], 4)} mm, mean "
              f"{_mm(r['mean_error_m'], 4)} mm, std {_mm(r['std_error_m'], 4)} mm")
    print(f"wrote {out / 'summary.json'}, {out / 'summary.md'}, fig5a.png, fig5b.png, "
          f"fig6.png ({summary['wall_s']:.0f} s)")
    if not summary["complete"]:
        for p in summary["problems"]:
            print(f"{prog}: {p}", file=sys.stderr)
        return 1
    return 0
