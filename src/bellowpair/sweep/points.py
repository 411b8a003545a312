"""What one chunk of a sweep computes: for each of its points, the closed loop and the tuning
tool's verdict, as one row of :data:`COLUMNS`.

``run = "rig"``: the host loop on the in-process emulated rig in simulated time (the
experiments' loop), one run a point (:func:`_rig`); its verdicts are Proposition 2's and the
sampled loop's.

``run = "simulation"``: the closed loop of eq. (7) under the shipped law, integrated in C
(the extension's ``integrate_closed_loop``, Dormand-Prince 5(4): the fast path of
:func:`~bellowpair.sim.robustness_batch`), the plant at the point's factors, the controller
on the nominal model (or, ``informed``, on the point's plant), from rest
(:func:`~bellowpair.sim.rest_state` of the point's plant: ``x = 0`` for the paper's pair, the
middle of the axis for a model file) to the point's setpoint, under the point's force law.  A worker builds or loads the model's
extension once (:func:`_context`, cached per process) and reuses it for every chunk.

The columns of a row (SI; the axes' own columns come first, named as the axes):

``point``, ``chunk``
    The point's index (its place in the sampling) and its chunk.
``settled``
    ``|x - x*|`` within 2 % of the step ``x* - x(0)`` by the end of the run and from then on
    (:func:`~bellowpair.sim.settling_time`).
``settling_s``
    When it entered that band for good [s] (NaN if it did not settle).
``final_error_m``
    ``|x - x*|`` at the end [m] (NaN if the run stopped).
``max_error_m``
    The largest ``|x - x*|`` after ``x`` first entered the band [m] (the ringing and
    overshoot after arrival; NaN if it never entered).
``peak_pressure_j_pa``
    ``max |P_j|`` over the run (gauge) [Pa], one column per actuator ``j = 1..N``.
``left_envelope``
    The state left the plant's validity envelope (the integration stopped there).
``stalled``
    The integrator stopped otherwise (step count, step underflow, a non-finite rate).
``verified``
    The tuning tool's verdict (Proposition 2 with Remark 3, :func:`~bellowpair.verify.
    tuning.check_tuning`) for the point's gains on the controller's model.
``verified_sampled``
    The sampled loop's verdict (rig runs; null for simulations, which are continuous).
``error``
    Why the point did not run (e.g. factors at which the model is not valid), else ``""``.
``model_hash``
    The model file's ``sha256``.
"""

from __future__ import annotations

import contextlib
import logging
import math

import numpy as np

from bellowpair.model.errors import EnvelopeError, ParameterError

from .sampling import chunk_points, point_values
from .spec import GAIN_AXES

__all__ = ["run_chunk", "point_runner", "warm_start", "COLUMNS", "result_columns",
           "SETTLE_BAND"]

#: The settling band, as a fraction of the step.
SETTLE_BAND = 0.02
#: The result columns after the axes' (``peak_pressure_j_pa`` stands for N columns).
COLUMNS = ("point", "chunk", "settled", "settling_s", "final_error_m", "max_error_m",
           "peak_pressure_j_pa", "left_envelope", "stalled", "verified", "verified_sampled",
           "error", "model_hash")

_CONTEXTS: dict = {}


def result_columns(n_actuators: int) -> tuple:
    """:data:`COLUMNS` with ``peak_pressure_j_pa`` spelled out for ``n_actuators``."""
    out = []
    for c in COLUMNS:
        if c == "peak_pressure_j_pa":
            out += [f"peak_pressure_{j}_pa" for j in range(1, n_actuators + 1)]
        else:
            out.append(c)
    return tuple(out)


class _Context:
    """What every chunk of one spec shares on a worker: the model, its extension, the
    nominal parameters, the simulation's settings, the mass enclosures of the models the
    tuning verdicts are computed on."""

    def __init__(self, spec):
        from bellowpair.extensions import extension_for
        from bellowpair.model import GAIN_PRESETS
        from bellowpair.model.params import ModelParams, PhysicalParams
        from bellowpair.model.plant import model_of
        from bellowpair.sim import SimConfig

        self.spec = spec
        model = spec.model
        paper = model.sha256 == model_of(None).sha256
        self.model = None if paper else model
        self.nominal = PhysicalParams() if paper else ModelParams(model)
        self.gains = GAIN_PRESETS.get(spec.gains)  # None: a rig run's, its rig file's
        self.config = SimConfig(engine="c", duration=spec.duration_s,
                                output_dt=spec.output_dt_s, x_star=spec.x_star_m,
                                model=self.model)
        self.t_out = tuple(np.linspace(0.0, spec.duration_s,
                                       int(round(spec.duration_s / spec.output_dt_s)) + 1))
        self.extension = extension_for(self.model)
        self.n = model.n_actuators
        self._enclosures: dict = {}
        self._rests: dict = {}

    def verdict(self, gains, phys) -> bool:
        from bellowpair.verify.mass import mass_enclosure
        from bellowpair.verify.tuning import check_tuning

        if phys not in self._enclosures:
            if len(self._enclosures) > 256:
                self._enclosures.clear()  # informed sweeps: one plant a point
            self._enclosures[phys] = mass_enclosure(phys)
        return bool(check_tuning(gains, phys, mass=self._enclosures[phys]).holds)

    def rest(self, plant) -> tuple:
        """The initial state of ``plant`` (its own rest, which a potential depends on)."""
        from bellowpair.sim import rest_state

        if plant not in self._rests:
            if len(self._rests) > 256:
                self._rests.clear()
            self._rests[plant] = tuple(rest_state(plant, self.model))
        return self._rests[plant]


def _context(spec, warm: dict | None = None) -> _Context:
    key = spec.sha256
    ctx = _CONTEXTS.get(key)
    if ctx is None:
        _CONTEXTS.clear()
        ctx = _CONTEXTS[key] = _Context(spec)
    if warm:
        ctx._enclosures.update(warm)
    return ctx


def warm_start(spec) -> dict:
    """What every worker would compute first, computed once by the caller and shipped with
    the chunks: the mass enclosure of the nominal model (``{phys: MassEnclosure}``), which
    the tuning verdict of every point of a sweep that is not ``informed`` reads (about 2 s
    of a worker's start: sympy and the branch and bound)."""
    ctx = _context(spec)
    from bellowpair.verify.mass import mass_enclosure

    if spec.run != "simulation" or ctx.nominal in ctx._enclosures:
        return {k: v for k, v in ctx._enclosures.items() if k == ctx.nominal}
    return {ctx.nominal: mass_enclosure(ctx.nominal)}


def point_runner(spec):
    """``run(axes) -> row`` for one point of ``spec`` given its axes' values (``{name:
    value}``): the per-point function a chunk maps, for a caller that places the points
    itself (``make bench``'s thread pool).  The row lacks ``point`` and ``chunk``."""
    ctx = _context(spec)

    def run(axes: dict) -> dict:
        out = _simulate(ctx, axes)
        out.update(model_hash=spec.model.sha256, verified_sampled=None)
        return out
    return run


def run_chunk(spec, chunk: int, warm: dict | None = None) -> dict:
    """The rows of chunk ``chunk`` of ``spec``: ``{column: list}`` with the axes' columns,
    then :func:`result_columns` (module docstring).  Pure: the same spec and chunk give
    the same rows on any worker.  ``warm``: :func:`warm_start`'s (a head start, the same
    rows)."""
    ctx = _context(spec, warm)
    idx = chunk_points(spec, chunk)
    values = point_values(spec, idx)
    rows = {name: [] for name in spec.axis_names + result_columns(ctx.n)}
    for i, point in enumerate(idx.tolist()):
        axes = {name: values[name][i] for name in spec.axis_names}
        for name, v in axes.items():
            rows[name].append(v if isinstance(v, str) else float(v))
        out = _simulate(ctx, axes) if spec.run == "simulation" else _rig(ctx, axes, point)
        out.setdefault("verified_sampled", None)
        out.update(point=int(point), chunk=int(chunk), model_hash=spec.model.sha256)
        for name in result_columns(ctx.n):
            rows[name].append(out[name])
    return rows


def _simulate(ctx, axes: dict) -> dict:
    from bellowpair.model import Envelope, param_vector
    from bellowpair.sim import FORCES, settling_time

    spec, n = ctx.spec, ctx.n
    nan = math.nan
    out = {"settled": False, "settling_s": nan, "final_error_m": nan, "max_error_m": nan,
           "left_envelope": False, "stalled": False, "verified": False, "error": ""}
    out.update({f"peak_pressure_{j}_pa": nan for j in range(1, n + 1)})
    gains = ctx.gains.replace(**{k: float(v) for k, v in axes.items() if k in GAIN_AXES})
    factors = {k[:-len("_factor")]: float(v) for k, v in axes.items()
               if k.endswith("_factor")}
    try:
        plant = ctx.nominal.replace(**{p: getattr(ctx.nominal, p) * f
                                       for p, f in factors.items()})
        env = Envelope.from_params(plant)
    except (ParameterError, EnvelopeError, ValueError) as exc:
        out["error"] = str(exc)
        return out
    controller = plant if spec.informed else ctx.nominal
    x_star = float(axes.get("x_star_m", spec.x_star_m))
    law = FORCES[axes.get("force", spec.force)]
    try:
        out["verified"] = ctx.verdict(gains, controller)
        ctrl = param_vector(controller, gains, ctx.model)
        # The plant's own vector only where it differs from the controller's (mismatch).
        true = (None if spec.informed or plant == ctx.nominal
                else param_vector(plant, gains, ctx.model))
    except (ParameterError, ValueError) as exc:
        out["error"] = str(exc)
        return out
    c = ctx.config
    start = tuple(c.initial_state) if plant == ctx.nominal else ctx.rest(plant)
    res = ctx.extension.integrate_closed_loop(
        ctrl, start, x_star, law.coefficients, ctx.t_out, c.rtol,
        tuple(c.atol), (env.x.low, env.x.high, env.pressure.low, env.pressure.high),
        c.max_steps, true)
    status, rows = res[0], np.asarray(res[1], dtype=float)
    if rows.ndim == 2 and len(rows):
        for j in range(1, n + 1):
            out[f"peak_pressure_{j}_pa"] = float(np.max(np.abs(rows[:, 1 + j])))
    if status != 0:
        out["left_envelope"] = status == 1
        out["stalled"] = status != 1
        return out
    t = np.asarray(ctx.t_out)
    x = rows[:, 0]
    err = np.abs(x - x_star)
    band = SETTLE_BAND * abs(x_star - start[0])
    settle = settling_time(t, x - start[0], x_star - start[0], SETTLE_BAND)
    out["settled"] = bool(math.isfinite(settle))
    out["settling_s"] = float(settle)
    out["final_error_m"] = float(err[-1])
    inside = np.flatnonzero(err <= band)
    if inside.size:
        out["max_error_m"] = float(err[inside[0]:].max())
    return out


#: The overrides of a rig file that a rig run's axes set.
_RIG_KEYS = {"k_U": "control.k_U", "rate_hz": "control.sample_rate_hz", "law": "control.law",
             **{g: f"control.gains.{g}" for g in GAIN_AXES}}


def _empty(n: int) -> dict:
    nan = math.nan
    out = {"settled": False, "settling_s": nan, "final_error_m": nan, "max_error_m": nan,
           "left_envelope": False, "stalled": False, "verified": False, "error": "",
           "verified_sampled": None}
    out.update({f"peak_pressure_{j}_pa": nan for j in range(1, n + 1)})
    return out


def _rig(ctx, axes: dict, point: int) -> dict:
    """One rig run: the host loop on the in-process emulated rig, in simulated time (the
    experiments' loop: pre-fill, hold, then control), the point's rig file overrides, load
    and plant factors; the setpoint ``x*`` from the start of control for ``duration_s``;
    the emulator's noise seeded by the point (``seed + point``).  Metrics from the log's
    control rows; ``left_envelope`` is a loop fault (the pumps stopped: an over-pressure, the
    envelope, a stroke end), ``stalled`` a run that did not complete otherwise.  Verdicts:
    Proposition 2 on the controller's model and the sampled loop the rig runs
    (:func:`~bellowpair.identify.pipeline.tuning_verdict`)."""
    import tempfile
    from pathlib import Path

    from bellowpair.firmware_host.config import load_config
    from bellowpair.firmware_host.controllers import EnergyShapingController
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig
    from bellowpair.firmware_host.runlog import read_log
    from bellowpair.identify.pipeline import tuning_verdict
    from bellowpair.model import Envelope
    from bellowpair.sim import settling_time

    from .spec import parse_load

    spec, n = ctx.spec, ctx.n
    out = _empty(n)
    x_star = float(axes.get("x_star_m", spec.x_star_m))
    overrides = {_RIG_KEYS[k]: (v if isinstance(v, str) else float(v))
                 for k, v in axes.items() if k in _RIG_KEYS}
    if spec.gains != "config":
        overrides["control.gains"] = spec.gains
    overrides["setpoint.schedule"] = f"0:{x_star!r}"
    factors = {k[:-len("_factor")]: float(v) for k, v in axes.items()
               if k.endswith("_factor")}
    load_g = float(axes["load_g"]) if "load_g" in axes else parse_load("sweep.force",
                                                                      spec.force)
    try:
        config = load_config(spec.config_path, _ordered(overrides))
        factory = EmulatedRig(load_g=load_g, seed=spec.seed + point, factors=factors)
        plant = config.phys.replace(**{p: getattr(config.phys, p) * f
                                       for p, f in factors.items()}) if factors else config.phys
        controller_phys = plant if spec.informed else config.phys
        controller = EnergyShapingController(
            controller_phys, config.control.gains, law=config.control.law,
            law_inputs=config.control.law_inputs, model=config.compiled_model,
            envelope=Envelope.from_params(controller_phys,
                                          pressure_ratio=config.pressure_ratio))
        verdict = tuning_verdict(config, controller_phys)
    except (ParameterError, EnvelopeError, ValueError) as exc:
        out["error"] = " ".join(str(exc).split())
        return out
    out["verified"] = bool(verdict["continuous"])
    out["verified_sampled"] = verdict.get("sampled")
    with tempfile.TemporaryDirectory(prefix="bp-sweep-") as tmp, _quiet_loop():
        log = Path(tmp) / "run.csv"
        try:
            with factory(config) as session:
                result = session.run(log, controller=controller,
                                     schedule=config.setpoint.schedule,
                                     duration_s=spec.duration_s, overwrite=True)
        except Exception as exc:  # noqa: BLE001 -- a run that cannot start is the point's
            out["error"] = f"{type(exc).__name__}: " + " ".join(str(exc).split())
            return out
        data = read_log(log)
    cols = data.columns
    control = np.asarray(cols["phase"]) == "control"
    if not control.any():
        out["stalled"] = result.status != "fault"
        out["left_envelope"] = result.status == "fault"
        return out
    t = np.asarray(cols["t"], dtype=float)[control]
    x = np.asarray(cols["x"], dtype=float)[control]
    for j in range(1, n + 1):
        out[f"peak_pressure_{j}_pa"] = float(np.max(np.abs(np.asarray(cols[f"P{j}"],
                                                                     dtype=float)[control])))
    if result.status != "completed":
        out["left_envelope"] = result.status == "fault"
        out["stalled"] = result.status != "fault"
        return out
    err = np.abs(x - x_star)
    start = x[0]
    settle = settling_time(t - t[0], x - start, x_star - start, SETTLE_BAND)
    out["settled"] = bool(math.isfinite(settle))
    out["settling_s"] = float(settle)
    out["final_error_m"] = float(err[-1])
    inside = np.flatnonzero(err <= SETTLE_BAND * abs(x_star - start))
    if inside.size:
        out["max_error_m"] = float(err[inside[0]:].max())
    return out


@contextlib.contextmanager
def _quiet_loop():
    """The host loop's warnings (overruns, one a line) are not a sweep's output: its log's
    columns keep them.  Only errors pass while a rig point runs."""
    logger = logging.getLogger("bellowpair.firmware_host.loop")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _ordered(overrides: dict) -> dict:
    # A preset first, then the single gains over it (the loader applies them in order).
    preset = {k: v for k, v in overrides.items() if k == "control.gains"}
    return {**preset, **{k: v for k, v in overrides.items() if k != "control.gains"}}
