"""Section IV-B on the emulator: the open-loop calibration, and the experiments of Figs. 5 and 6
(``make experiments``).

The paper makes three experimental claims: the energy-shaping controller reaches the setpoint
whatever the load (Fig. 4), repeatably (Fig. 5a: five repetitions with 50 g), and more
accurately than the authors' earlier open-loop lookup table, which is faster but drifts under
load (Fig. 5b); and it works on both sides of the start without retuning (Fig. 6).  This
module runs those experiments on the emulated rig (``rig_emulated.toml``: model mismatch and
sensor noise on, the experiment gains ``k_p = 4, k_m = 4, k_i = 10, alpha = 10``) through the
same code as a run on the rig -- :class:`~bellowpair.firmware_host.rig.Rig`,
:class:`~bellowpair.firmware_host.loop.HostLoop`, the serial transport and the firmware
emulator -- in simulated time
(:class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig`), so that the whole set takes
about a minute of wall time.

Any model the rig runs: the calibration and its table are ``N``-actuator
(:mod:`~bellowpair.firmware_host.sweep`), and on a rig of another model than the paper's
(``--config firmware_host/rig_emulated_three.toml``, ...) the same figures run with that
rig's gains and the paper's setpoints placed around its start (:func:`place_plan`).

Pieces
------
:func:`calibrate`
    The open-loop baseline's calibration sweep on any rig (a factory:
    :class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig` in process or over real
    pseudo-terminals, or :class:`~bellowpair.firmware_host.rig.Rig` itself for the
    hardware), and its table saved with its provenance
    (:class:`~bellowpair.firmware_host.openloop.OpenLoopTable`).
:func:`run_experiments`
    Calibration, the PID's relay tuning (``OUT/pid.json``), then every run of
    :func:`plan_runs` (independent: a process pool), each logged under ``OUT/logs/`` with
    what it is in the log's sidecar, then :func:`~.summary.summarize`.  The controllers
    compared (:attr:`ExperimentPlan.controllers`): the paper's energy shaping, the
    open-loop table, the relay-tuned PID (:mod:`~bellowpair.firmware_host.pid`) and the
    two co-contraction laws (energy shaping that also holds the pressures' common mode).
:func:`~.summary.summarize`
    In :mod:`.summary`: everything in ``summary.json`` / ``summary.md`` and the figures is
    recomputed from the logs (the definitions are there); the summary names each log with
    its sha256.  Nothing is carried over from the runs themselves.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from bellowpair.files import output_and_log, sha256_file, write_atomic
from bellowpair.firmware_host.config import EMULATED_CONFIG, RigConfig, load_config
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.openloop import OpenLoopController, OpenLoopTable
from bellowpair.firmware_host.sweep import (LEVEL_KINDS, SweepController, default_level_kind,
                                            staircase_levels)
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model import GAIN_PRESETS
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer, real

from .openloop_table import table_from_log
from .pool import default_workers, run_jobs
from .summary import CONTROLLERS, FIG6_CONTROLLERS, ExperimentError, summarize

__all__ = ["CalibrationResult", "calibrate", "ExperimentPlan", "RunSpec", "plan_runs",
           "place_plan", "run_experiments", "DEFAULT_LEVEL_MAX_M"]

log = logging.getLogger(__name__)

_M_TO_MM = 1e3
#: The sweep's largest level by default [m]: ``|d|`` for displacement levels (on the emulated
#: pair's rig, 200 steps pre-filled, about the most plunger 1 can retract), ``|dx|`` for
#: position levels (on the emulated three pistons' rig, about the most the 20 mm piston's
#: plunger can retract from 200 steps).
DEFAULT_LEVEL_MAX_M = 0.8e-3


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
              d_max_m: float | None = None, n_per_side: int = 4, dwell_s: float = 4.0,
              ramp_s: float = 1.0, split: str = "geometry", load: str | None = None,
              overwrite: bool = False, kind: str | None = None,
              dx_max_m: float | None = None, x_ref_m: float | None = None,
              on_cycle=None) -> CalibrationResult:
    """Run the open-loop calibration sweep on a rig of any model and save the table it gives.

    A staircase of levels in ``[-max, max]``
    (:func:`~bellowpair.firmware_host.sweep.staircase_levels`, both signs, every inner
    level visited twice), each reached along ``ramp_s`` and held ``dwell_s``, run by the host
    loop from the pre-filled start; :func:`~.openloop_table.table_from_log` then turns the
    log into the table (steady rows' median position per level, hysteresis and monotonicity
    checked, saturated ends dropped with the reason), which records the rig's model.  A
    level is the pair's differential plunger displacement ``d`` (``kind =
    "displacement"``, up to ``d_max_m``: the default for a pair with the paper's signs) or
    the nominal payload displacement ``dx`` along the model's consistent plunger path
    (``"position"``, up to ``dx_max_m``: the default for every other model, any ``N``; see
    :mod:`~bellowpair.firmware_host.sweep`).

    Parameters
    ----------
    config : RigConfig
    out_table : str or Path
        The table file (JSON).
    rig : callable, optional
        ``rig(config)`` -> a context manager giving a connected rig with ``run(log_path,
        **options)``: :class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig` (default:
        in process, no load, seed 0) or :class:`~bellowpair.firmware_host.rig.Rig` itself for
        the hardware.
    log_path : str or Path, optional
        The sweep's run log (default: ``NAME_calibration.csv`` beside the table).
    d_max_m : float, optional
        Largest ``|d|`` [m], > 0, for displacement levels (default
        :data:`DEFAULT_LEVEL_MAX_M`).  The start's plunger positions bound it: on the
        emulated rig (200 steps pre-filled) 0.8 mm is about the most plunger 1 can retract.
    n_per_side : int
        Levels on each side of the start, >= 1.
    dwell_s, ramp_s : float
        Hold per level (> 0) and move between levels (>= 0) [s].
    split : {"geometry", "symmetric"}
        How ``d`` is shared between the plungers
        (:class:`~bellowpair.firmware_host.sweep.SweepController`; ``"symmetric"``:
        displacement levels only).
    load : str, optional
        What loads the payload during the sweep, for the provenance (default: the rig
        factory's ``load_description``, if it has one).
    overwrite : bool
        Replace an existing log and table.
    on_cycle : callable, optional
        The host loop's ``on_cycle`` (``(t_s, duration_s)`` after every cycle): a progress
        bar.
    kind : {"displacement", "position"}, optional
        What a level is (default: :func:`~bellowpair.firmware_host.sweep.default_level_kind`
        of the rig's model).
    dx_max_m : float, optional
        Largest ``|dx|`` [m], > 0, for position levels (default :data:`DEFAULT_LEVEL_MAX_M`).
    x_ref_m : float, optional
        The nominal position of the pre-filled start, for position levels (default
        :func:`~bellowpair.firmware_host.sweep.default_x_ref`).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ParameterError
        A bad parameter (named), levels outside the pumps' step range, or a log the table
        cannot be made from (see :func:`~.openloop_table.table_from_log`).
    FileExistsError
        The table or the log exists and ``overwrite`` is false (nothing has moved).
    ExperimentError
        The sweep did not complete (the loop's message; the pumps were stopped).
    """
    if not isinstance(config, RigConfig):
        raise ParameterError("config", config, "a RigConfig (load_config(...))")
    out_table, log_path = output_and_log(out_table, log_path, "calibration", ParameterError,
                                         overwrite=overwrite, out_name="out_table",
                                         log_name="log_path")
    if rig is None:
        rig = EmulatedRig()
    if not callable(rig):
        raise ParameterError("rig", rig, "a rig factory: rig(config) -> a context manager "
                             "with run() (EmulatedRig(...), or Rig)")
    if load is None:
        load = getattr(rig, "load_description", None) or "not stated (pass load=...)"
    if kind is None:
        kind = ("displacement" if split == "symmetric"
                else default_level_kind(config.model, config.phys))
    if kind not in LEVEL_KINDS:
        raise ParameterError("kind", kind, f"one of {', '.join(map(repr, LEVEL_KINDS))} "
                             "(what a level of the sweep is)")
    if kind == "displacement":
        if dx_max_m is not None:
            raise ParameterError("dx_max_m", dx_max_m, "None with displacement levels (they "
                                 "go up to d_max_m: the pair's d = p2 - p1)")
        level_max, level_name = (DEFAULT_LEVEL_MAX_M if d_max_m is None else d_max_m,
                                 "d_max_m")
    else:
        if d_max_m is not None:
            raise ParameterError("d_max_m", d_max_m, "None with position levels (the pair's "
                                 "d = p2 - p1 is not a level of this sweep: pass dx_max_m, "
                                 "the nominal payload displacement from the start)")
        level_max, level_name = (DEFAULT_LEVEL_MAX_M if dx_max_m is None else dx_max_m,
                                 "dx_max_m")
    options = {} if x_ref_m is None else {"x_ref_m": x_ref_m}
    steps_per_m = config.steps_per_m
    start_m = config.syringe.start_steps / steps_per_m
    levels = staircase_levels(level_max, n_per_side, name=level_name)
    sweep = SweepController.for_rig(config, levels, dwell_s, start_m=start_m, ramp_s=ramp_s,
                                    split=split, kind=kind, **options)
    meta = {"experiment": {"figure": "calibration", "name": log_path.stem,
                           "controller": sweep.name, "load": load, "kind": sweep.kind,
                           f"{sweep.symbol}_max_m": max(sweep.levels_m),
                           "n_per_side": int(n_per_side), "dwell_s": sweep.dwell_s,
                           "ramp_s": sweep.ramp_s, "table": str(out_table),
                           "model": config.model.name}}
    wall = time.perf_counter()
    with rig(config) as connected:
        result = connected.run(log_path, controller=sweep,
                               schedule=SetpointSchedule.constant(_idle_setpoint(config, sweep)),
                               duration_s=sweep.duration_s, overwrite=overwrite, metadata=meta,
                               on_cycle=on_cycle)
    wall = time.perf_counter() - wall
    if result.status != "completed":
        raise ExperimentError(f"the calibration sweep did not complete: {result.message} "
                              f"(log {log_path})")
    table = table_from_log(log_path, sweep, rig_config=config.as_dict(), load=load)
    table.save(out_table)
    log.info("calibration: %d points, x in [%.4g, %.4g] mm, %.1f s wall", len(table.x_m),
             table.x_m[0] * _M_TO_MM, table.x_m[-1] * _M_TO_MM, wall)
    return CalibrationResult(table, out_table, log_path, sweep, result.status, wall)


def _idle_setpoint(config: RigConfig, sweep: SweepController) -> float:
    """The setpoint the sweep's run logs (the sweep ignores it; the loop checks it against
    the stroke): the sweep's nominal start (0 for the pair), or the stroke's middle if that
    is within the stroke margin of an end."""
    stroke = config.envelope.x
    margin = config.setpoint.stroke_margin_m if config.setpoint is not None else 0.0
    x = 0.0 if sweep.x_ref_m is None else sweep.x_ref_m
    if stroke.low + margin <= x <= stroke.high - margin:
        return x
    return 0.5 * (stroke.low + stroke.high)


# ============================================================================ the plan


@dataclass(frozen=True)
class ExperimentPlan:
    """What :func:`run_experiments` runs (SI; loads in g).

    Attributes
    ----------
    loads_g : tuple of float
        Masses on the pulley for Figs. 5b and 6 [g].
    fig5_setpoint_m : float
        The constant setpoint of Figs. 5a and 5b [m]; inside the open-loop table's range
        (another model's: relative to its start, :func:`place_plan`).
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
    controllers : tuple of str
        The controllers of Fig. 5b, in the summary's order: any of
        :data:`~.summary.CONTROLLERS` (default: all five -- the paper's energy shaping,
        the open loop, the relay-tuned PID, the co-contraction laws ``cocontraction`` and
        ``floor``).  The 0 g table check runs with ``open_loop``; Fig. 5a is energy shaping
        only, whatever this says.
    fig6_controllers : tuple of str
        The controllers of Fig. 6 (default :data:`~.summary.FIG6_CONTROLLERS`: every
        feedback law; ``open_loop`` may be added, and :func:`run_experiments` then refuses a
        table that does not cover the Fig. 6 setpoints).
    sweep : dict
        :func:`calibrate`'s sweep options (``n_per_side``, ``dwell_s``, ``ramp_s``; also
        ``d_max_m`` or ``dx_max_m``, ``split``, ``kind``, ``x_ref_m``; the largest level
        defaults to :data:`DEFAULT_LEVEL_MAX_M`).

    Notes
    -----
    The setpoints are the paper's pair's, around its start at ``x = 0``.  On a rig of
    another model :func:`run_experiments` places them around that rig's start
    (:func:`place_plan`).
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
    controllers: tuple = CONTROLLERS
    fig6_controllers: tuple = FIG6_CONTROLLERS
    sweep: dict = field(default_factory=lambda: {"n_per_side": 4, "dwell_s": 4.0,
                                                 "ramp_s": 1.0})

    @classmethod
    def quick(cls, **changes) -> "ExperimentPlan":
        """Short runs for tests: the same experiments, about a third of the time."""
        # The emulator's energy-shaping runs settle within 11.5 s (0-100 g): the window
        # starts after that, and each Fig. 6 segment leaves the 1 s hold after it.
        base = dict(fig5_duration_s=22.0, after_s=13.0, seeds=(1, 2, 3),
                    fig6_schedule="0:0.001,14:-0.001", fig6_duration_s=28.0,
                    sweep={"n_per_side": 2, "dwell_s": 2.0, "ramp_s": 1.0})
        base.update(changes)
        return cls(**base)

    def __post_init__(self):
        loads = self.loads_g
        if isinstance(loads, (str, bytes)) or not hasattr(loads, "__iter__"):
            raise ParameterError("loads_g", loads, "a sequence of masses in g")
        loads = tuple(real(f"loads_g[{i}]", m, lambda v: v >= 0, "a mass >= 0 g")
                      for i, m in enumerate(loads))
        if not loads or len(set(loads)) != len(loads):
            raise ParameterError("loads_g", list(loads), "at least one mass, each once [g]")
        object.__setattr__(self, "loads_g", loads)
        seeds = self.seeds
        if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
            raise ParameterError("seeds", seeds, "a sequence of integer seeds")
        seeds = tuple(integer(f"seeds[{i}]", s, lambda v: v >= 0, "an integer >= 0")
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
            object.__setattr__(self, name, real(name, getattr(self, name), ok, allowed))
        object.__setattr__(self, "base_seed", integer("base_seed", self.base_seed,
                                                      lambda v: v >= 0, "an integer >= 0"))
        for name, empty_ok in (("controllers", False), ("fig6_controllers", True)):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise ParameterError(name, value, f"a sequence of controller names "
                                     f"({', '.join(CONTROLLERS)})")
            value = tuple(value)
            bad = [c for c in value if c not in CONTROLLERS]
            if bad or len(set(value)) != len(value) or (not value and not empty_ok):
                raise ParameterError(name, list(value), f"{'' if empty_ok else 'at least one '}"
                                     f"distinct controller name(s) of "
                                     f"{', '.join(CONTROLLERS)}")
            object.__setattr__(self, name, value)
        schedule = SetpointSchedule.parse(self.fig6_schedule)
        if schedule.end_s >= self.fig6_duration_s:
            raise ParameterError("fig6_duration_s", self.fig6_duration_s,
                                 f"> the schedule's last breakpoint ({schedule.end_s!r} s)")
        known = ("d_max_m", "dx_max_m", "n_per_side", "dwell_s", "ramp_s", "split", "kind",
                 "x_ref_m")
        unknown = set(self.sweep) - set(known)
        if unknown:
            raise ParameterError("sweep", sorted(unknown), f"options of calibrate(): "
                                 f"{', '.join(known)}")
        object.__setattr__(self, "sweep", dict(self.sweep))

    def as_dict(self) -> dict:
        """JSON-ready."""
        return dataclasses.asdict(self)


def place_plan(plan: ExperimentPlan, config: RigConfig, table: OpenLoopTable) -> tuple:
    """The plan's setpoints on the rig's model's axis: ``(placed plan, placement)``.

    The plan's setpoints are the paper's, for its pair, whose start is ``x = 0`` (the pair's
    symmetry): on the paper's model they are used as they are.  On any other model they are
    read as offsets from that rig's start -- the position the calibration measured at its
    ``d = 0`` / ``dx = 0`` levels (the pre-filled start), rounded to 0.1 mm -- and, where
    that leaves them too close to an end, scaled down by one factor ``s <= 1``: the Fig. 5
    setpoint to within 80 % of the open-loop table's calibrated range on its side of the
    start, every Fig. 6 setpoint to within 80 % of the stroke (less ``setpoint.
    stroke_margin_m``) on its side.  Figs. 5 and 6 then compare the same things (the open
    loop's drift under the load, the feedback on both sides of the start) on that axis.

    Returns
    -------
    (ExperimentPlan, dict)
        The plan with ``fig5_setpoint_m`` and ``fig6_schedule`` placed, and ``{"model",
        "centre_m", "scale", "fig5_setpoint_m", "fig6_schedule", "rule"}``.
    """
    if config.is_paper_model:
        return plan, {"model": config.model.name, "centre_m": 0.0, "scale": 1.0,
                      "fig5_setpoint_m": plan.fig5_setpoint_m,
                      "fig6_schedule": plan.fig6_schedule,
                      "rule": "the paper's setpoints, around the pair's start at x = 0"}
    key = next(k for k in ("d_m", "dx_m") if k in table.provenance["visits"][0])
    start = [v["x_median_m"] for v in table.provenance["visits"] if v[key] == 0.0]
    if not start:
        raise ParameterError("calibration levels", [v[key] for v in
                                                    table.provenance["visits"]],
                             "a level at the start (0), to place the setpoints around it")
    centre = round(sum(start) / len(start), 4)
    lo, hi = table.range_m
    stroke = config.envelope.x
    margin = config.setpoint.stroke_margin_m if config.setpoint is not None else 0.0
    limits = []

    def room(offset, below, above):
        if offset > 0:
            limits.append(0.8 * (above - centre) / offset)
        elif offset < 0:
            limits.append(0.8 * (centre - below) / -offset)

    room(plan.fig5_setpoint_m, lo, hi)
    schedule = SetpointSchedule.parse(plan.fig6_schedule)
    for v in schedule.values_m:
        room(v, stroke.low + margin, stroke.high - margin)
    scale = min([1.0] + limits)
    if scale <= 0:
        raise ParameterError("the rig's start", centre,
                             f"a start inside the open-loop table's range [{lo!r}, {hi!r}] m "
                             f"and the stroke ({stroke.low!r}, {stroke.high!r}) m less "
                             f"{margin!r} m, to place Section IV-B's setpoints around it")
    if scale < 1.0:
        scale = math.floor(scale * 100) / 100  # two digits: tidy setpoints

    def place(v):
        return round(centre + scale * v, 6)

    fig6 = ",".join(f"{t!r}:{place(v)!r}" for t, v in schedule.breakpoints)
    placed = dataclasses.replace(plan, fig5_setpoint_m=place(plan.fig5_setpoint_m),
                                 fig6_schedule=fig6)
    return placed, {"model": config.model.name, "centre_m": centre, "scale": scale,
                    "fig5_setpoint_m": placed.fig5_setpoint_m, "fig6_schedule": fig6,
                    "rule": "the paper's setpoints as offsets from the rig's measured start "
                            "(rounded to 0.1 mm), scaled by one factor to stay inside the "
                            "table's range and the stroke"}


@dataclass(frozen=True)
class RunSpec:
    """One run of the plan.

    Attributes
    ----------
    name : str
        The log's stem (``fig5b_open_loop_100g``).
    figure : {"fig5a", "fig5b", "fig6", "table_check"}
    controller : str
        One of :data:`~.summary.CONTROLLERS`.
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

    def metadata(self, table_path: Path | None, pid_path: Path | None = None,
                 stiffened: dict | None = None) -> dict:
        meta = dataclasses.asdict(self)
        if self.controller == "stiffened" and stiffened is not None:
            meta["stiffened"] = stiffened
        if self.controller == "open_loop" and table_path is not None:
            meta["table"] = str(table_path)
            meta["table_sha256"] = sha256_file(table_path)
        if self.controller == "pid" and pid_path is not None:
            meta["pid_tuning"] = str(pid_path)
            meta["pid_tuning_sha256"] = sha256_file(pid_path)
        return meta


def _g(load_g: float) -> str:
    return f"{load_g:g}".replace(".", "p") + "g"


def plan_runs(plan: ExperimentPlan) -> list:
    """Every run of ``plan`` (beside the calibration), in a fixed order.

    Returns
    -------
    list of RunSpec
        Fig. 5b: each load with each of ``plan.controllers``, the setpoint
        ``fig5_setpoint_m``; the table's own check (with ``open_loop`` among them): the
        open loop without a load; Fig. 5a: one energy-shaping run per seed with
        ``fig5a_load_g``; Fig. 6: each load with each of ``plan.fig6_controllers`` on
        ``fig6_schedule``.  Names: ``fig5b_CONTROLLER_LOADg``; Fig. 6's energy shaping
        keeps its first name ``fig6_LOADg``, the others are ``fig6_CONTROLLER_LOADg``.
    """
    x = repr(plan.fig5_setpoint_m)
    runs = []
    for m in plan.loads_g:
        for c in plan.controllers:
            runs.append(RunSpec(f"fig5b_{c}_{_g(m)}", "fig5b", c, m, plan.base_seed, x,
                                plan.fig5_duration_s, plan.after_s))
    if "open_loop" in plan.controllers:
        runs.append(RunSpec("table_check_open_loop_0g", "table_check", "open_loop", 0.0,
                            plan.base_seed, x, plan.fig5_duration_s, plan.after_s))
    for k, seed in enumerate(plan.seeds, 1):
        runs.append(RunSpec(f"fig5a_rep{k}_seed{seed}", "fig5a", "energy_shaping",
                            plan.fig5a_load_g, seed, x, plan.fig5_duration_s, plan.after_s))
    for m in plan.loads_g:
        for c in plan.fig6_controllers:
            name = f"fig6_{_g(m)}" if c == "energy_shaping" else f"fig6_{c}_{_g(m)}"
            runs.append(RunSpec(name, "fig6", c, m, plan.base_seed, plan.fig6_schedule,
                                plan.fig6_duration_s, None))
    return runs


def _controller(name: str, config: RigConfig, table_path, pid_path):
    """The loop controller of a plan's controller name."""
    from bellowpair.firmware_host.controllers import EnergyShapingController

    if name == "open_loop":
        return OpenLoopController(OpenLoopTable.load(table_path, model=config.model))
    if name == "pid":
        from bellowpair.firmware_host.pid import PIDController

        return PIDController.load(pid_path, config)
    if name == "energy_shaping":   # the paper's law, whatever control.law says
        return EnergyShapingController.from_config(config, law="shipped", law_inputs=())
    if name in ("cocontraction", "floor"):
        return EnergyShapingController.from_config(config, law=name,
                                                   law_inputs=config.control.inputs_of(name))
    if name == "stiffened":  # the paper's law on the stiffened config (_stiffen)
        return EnergyShapingController.from_config(config, law="shipped", law_inputs=())
    raise ParameterError("controller", name, f"one of {', '.join(CONTROLLERS)}")


def _execute(job: tuple) -> dict:
    """Run one :class:`RunSpec` on a fresh in-process emulator (a process pool's task)."""
    spec, config, log_path, files, rig_options = job
    table_path, pid_path = files.get("table"), files.get("pid")
    if spec.controller == "stiffened":
        config, _record = files["stiffened"]
    wall = time.perf_counter()
    try:
        controller = _controller(spec.controller, config, table_path, pid_path)
        factory = EmulatedRig(load_g=spec.load_g, seed=spec.seed, **rig_options)
        with factory(config) as rig:
            result = rig.run(log_path, controller=controller,
                             schedule=SetpointSchedule.parse(spec.schedule),
                             duration_s=spec.duration_s, overwrite=True,
                             metadata={"experiment": spec.metadata(
                                 None if table_path is None else Path(table_path),
                                 None if pid_path is None else Path(pid_path),
                                 files.get("stiffened", (None, None))[1])})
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
                    controllers=None, fig6_controllers=None,
                    plan: ExperimentPlan | None = None, config: RigConfig | None = None,
                    workers: int | None = None, progress=None, bar=None) -> dict:
    """Reproduce Section IV-B on the emulator: calibrate, tune the PID, run, summarize.

    Writes ``OUT/openloop_table.json``, with ``pid`` among the controllers ``OUT/pid.json``
    (the relay experiment's tuning, :func:`~bellowpair.firmware_host.pid_tuning.tune`, no
    load, the plan's base seed; its relay log ``OUT/logs/pid_relay.csv`` is not an
    experiment log: its sidecar has no ``experiment`` entry), ``OUT/plan.json`` (the plan
    and its runs' names), ``OUT/logs/*.csv`` (+ sidecars), and through
    :func:`~.summary.summarize` ``OUT/summary.json``, ``OUT/summary.md``, ``OUT/fig5a.png``,
    ``OUT/fig5b.png``, ``OUT/fig6.png`` and ``OUT/common_mode.png``.  Logs of an earlier
    run in ``OUT/logs`` are replaced.

    Parameters
    ----------
    out_dir : str or Path
    quick : bool
        Short runs (:meth:`ExperimentPlan.quick`), for tests.
    seeds : sequence of int, optional
        The Fig. 5a repetitions' seeds (default: the plan's, five).
    loads_g : sequence of float, optional
        The loads of Figs. 5b and 6 [g] (default 50, 75, 100).
    controllers, fig6_controllers : sequence of str, optional
        The controllers of Fig. 5b and of Fig. 6 (default: the plan's,
        :data:`~.summary.CONTROLLERS` and :data:`~.summary.FIG6_CONTROLLERS`).
    plan : ExperimentPlan, optional
        Everything at once (``quick``, ``seeds``, ``loads_g`` and the controllers then must
        not be given).
    config : RigConfig, optional
        Default: :data:`~bellowpair.firmware_host.config.EMULATED_CONFIG`.  Any model: for the
        paper's pair its gains must be the experiment gains; another model runs with its
        rig's gains and its setpoints placed around its start (:func:`place_plan`).
    workers : int, optional
        Processes running the runs in parallel (default: 2, or 1 on a one-core machine);
        1 runs them in this process.
    progress : callable, optional
        Called with one line of text per finished run.
    bar : callable, optional
        Called as ``bar(done, total)`` with the runs finished of all (0 before the first):
        a progress bar.

    Returns
    -------
    dict
        The summary (as in ``summary.json``), plus ``"runs"``: each run's loop status and
        wall time.

    Raises
    ------
    ParameterError
        A bad option, gains other than the experiment gains (the paper's model), a Fig. 5
        setpoint outside the table's calibrated range (or, with ``open_loop`` in Fig. 6, a
        Fig. 6 setpoint).
    ExperimentError
        The calibration or the PID's relay experiment did not complete.  A run that does
        not complete does not raise: the summary marks it (``complete: false``) and the CLI
        exits 1.
    """
    out = Path(out_dir)
    if plan is None:
        changes = {}
        if seeds is not None:
            changes["seeds"] = tuple(seeds) if hasattr(seeds, "__iter__") else seeds
        if loads_g is not None:
            changes["loads_g"] = tuple(loads_g) if hasattr(loads_g, "__iter__") else loads_g
        for name, value in (("controllers", controllers),
                            ("fig6_controllers", fig6_controllers)):
            if value is not None:
                changes[name] = (tuple(value) if hasattr(value, "__iter__")
                                 and not isinstance(value, str) else value)
        plan = ExperimentPlan.quick(**changes) if quick else ExperimentPlan(**changes)
    elif (quick or seeds is not None or loads_g is not None or controllers is not None
          or fig6_controllers is not None):
        raise ParameterError("run_experiments options",
                             "plan with quick/seeds/loads_g/controllers",
                             "either a plan or quick/seeds/loads_g/controllers, not both")
    if not isinstance(plan, ExperimentPlan):
        raise ParameterError("plan", plan, "an ExperimentPlan")
    if workers is None:
        workers = default_workers()
    workers = integer("workers", workers, lambda v: v >= 1, "an integer >= 1")
    if config is None:
        config = load_config(EMULATED_CONFIG)
    elif not isinstance(config, RigConfig):
        raise ParameterError("config", config, "a RigConfig")
    # Section IV-B's gains are the paper's pair's; a rig of another model runs with its own
    # (verified by its configuration's tuning check, and recorded in every log).
    experiment = GAIN_PRESETS["experiment"]
    if config.is_paper_model and config.control.gains != experiment:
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
    plan, placement = place_plan(plan, config, cal.table)
    if placement["centre_m"] != 0.0 or placement["scale"] != 1.0:
        say(f"setpoints placed around the start of {config.model.name}: x = "
            f"{placement['centre_m'] * 1e3:.1f} mm + {placement['scale']:g} x the paper's "
            f"offsets (Fig. 5: {plan.fig5_setpoint_m * 1e3:.3f} mm; Fig. 6: "
            f"{plan.fig6_schedule})")
    if not cal.table.contains(plan.fig5_setpoint_m):
        raise ParameterError("fig5_setpoint_m", plan.fig5_setpoint_m,
                             f"a setpoint inside the open-loop table's calibrated range "
                             f"{list(cal.table.range_m)} m (calibrate wider, or choose "
                             "another setpoint)")
    if "open_loop" in plan.fig6_controllers:
        outside = [v for v in SetpointSchedule.parse(plan.fig6_schedule).values_m
                   if not cal.table.contains(v)]
        if outside:
            raise ParameterError("fig6_controllers", list(plan.fig6_controllers),
                                 f"no open_loop: the Fig. 6 setpoint(s) {outside} m are "
                                 f"outside the open-loop table's calibrated range "
                                 f"{list(cal.table.range_m)} m")
    files = {"table": cal.table_path}
    if "pid" in plan.controllers + plan.fig6_controllers:
        files["pid"] = _tune_pid(config, out / "pid.json", logs / "pid_relay.csv",
                                 plan.base_seed, say)
    if "stiffened" in plan.controllers + plan.fig6_controllers:
        files["stiffened"] = _stiffen(config, plan, say)

    specs = plan_runs(plan)
    # What should be there, for summarize() to notice a run that left no log.
    write_atomic(out / "plan.json", json.dumps(
        {"plan": plan.as_dict(), "runs": [s.name for s in specs], "placement": placement,
         "stiffened": files.get("stiffened", (None, None))[1]},
        indent=2, sort_keys=True) + "\n")
    jobs = [(s, config, logs / f"{s.name}.csv", files, {}) for s in specs]
    finished = [0]
    tick = bar if bar is not None else (lambda done, total: None)
    tick(0, len(jobs))

    def on_done(done):
        finished[0] += 1
        say(_progress_line(done))
        tick(finished[0], len(jobs))

    results = run_jobs(_execute, jobs, workers=workers, on_done=on_done)
    summary = summarize(out)
    failed = [r for r in results if r["status"] != "completed"]
    if failed:
        log.error("%d run(s) did not complete: %s", len(failed),
                  "; ".join(f"{r['name']}: {r['message']}" for r in failed))
    summary["runs"] = results
    summary["wall_s"] = time.perf_counter() - wall
    return summary


def _tune_pid(config: RigConfig, out_path: Path, log_path: Path, seed: int, say) -> Path:
    """The PID's tuning for the runs: the relay experiment on the in-process rig (no load,
    ``seed``), Tyreus-Luyben (docs/pid.md); returns the tuning file."""
    from bellowpair.firmware_host.pid_tuning import RelayFailed, tune

    wall = time.perf_counter()
    try:
        result = tune(config, EmulatedRig(seed=seed), out_path, log_path=log_path,
                      overwrite=True)
    except RelayFailed as exc:
        raise ExperimentError(f"the PID's relay experiment failed: {exc} (log {log_path})") \
            from None
    g = result.tuning.gains
    m = result.measurement
    say(f"pid tuning: K_u = {m.K_u_m_per_m:.3f} m/m, T_u = {m.T_u_s:.4f} s -> k_p = "
        f"{g.k_p_m_per_m:.3f} m/m, k_i = {g.k_i_per_s:.2f} /s, k_d = {g.k_d_s:.4f} s "
        f"({time.perf_counter() - wall:.1f} s)")
    return result.path


def _stiffen(config: RigConfig, plan: ExperimentPlan, say) -> tuple:
    """The stiffened tuning of the runs (:func:`bellowpair.verify.sampled.stiffen`: the
    paper's law with the stiffest ``k_p`` whose sampled loop stays stable at twice it, and its
    ``k_U``), for the plan's Fig. 5 setpoint and heaviest load: ``(config, record)``."""
    from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
    from bellowpair.verify.sampled import SampledRig, stiffen

    wall = time.perf_counter()
    base = config.control
    s = stiffen(config.phys, base.gains, SampledRig.from_config(config),
                x_star_m=plan.fig5_setpoint_m, load_n=max(plan.loads_g) * 1e-3 * G_M_PER_S2)
    control = dataclasses.replace(base, gains=s.gains, gains_preset=None, k_U=s.choice.k_U)
    stiff = dataclasses.replace(config, control=control)
    g = base.gains
    record = {"k_p": s.gains.k_p, "k_U": s.choice.k_U,
              "predicted_decay_per_s": s.choice.result.decay_rate_per_s,
              "spectral_radius": s.choice.result.spectral_radius,
              "base_gains": {"k_p": g.k_p, "k_m": g.k_m, "k_i": g.k_i, "alpha": g.alpha},
              "base_k_U": base.k_U, "load_g": max(plan.loads_g),
              "x_star_m": plan.fig5_setpoint_m}
    say(f"stiffened tuning: k_p = {s.gains.k_p:g} N/m, k_U = {s.choice.k_U:.3g}, predicted "
        f"decay {s.choice.result.decay_rate_per_s:.3g} 1/s (sampled loop, "
        f"{time.perf_counter() - wall:.1f} s)")
    return stiff, record


def _progress_line(done: dict) -> str:
    state = "" if done["status"] == "completed" else f": {done['message']}"
    return f"{done['name']}: {done['status']}{state} ({done['wall_s']:.1f} s)"
