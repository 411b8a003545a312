"""Identification end to end: the excitation run, the fit of its logs, the truth an emulated
rig was given, and what the tuning tool says of the fitted rig.

The steps are separate (``excite`` runs on the rig and writes a log; ``identify`` reads
logs), as the commands are: a log from the rig can be fitted anywhere, later, again.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

from bellowpair.model.errors import ParameterError
from bellowpair.model.plant import bulk_moduli
from bellowpair.model.validate import real

__all__ = ["run_excitation", "identify_logs", "parse_mismatch", "true_parameters",
           "compare_with_truth", "tuning_verdict", "ExcitationRun", "truth_parameters",
           "prefill_for", "tune_for", "Tuned"]

#: The parameters an emulated truth may scale (``--mismatch NAME=FACTOR``).
def truth_parameters(model) -> tuple:
    """The parameters an emulated truth may scale (``--mismatch``) and that are compared
    with it: the fit's model parameters (:func:`~.fit.model_parameters`: the paper's
    ``Gamma0, V0, R, m``; each actuator's own bulk modulus and dead volume where the model
    file names them)."""
    from .fit import model_parameters

    return model_parameters(model)
_FACTOR = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([^,]+?)\s*(?:,|$)")


@dataclass
class ExcitationRun:
    """What :func:`run_excitation` did: the loop's result, the controller (its choices),
    the log and the wall time [s]."""

    result: object
    controller: object
    log_path: Path
    seconds: float


def run_excitation(config, rig, log_path, *, load: str | None = None, overwrite: bool = False,
                   on_cycle=None, **design) -> ExcitationRun:
    """Run the identification experiment (:class:`~bellowpair.firmware_host.excitation.
    ExcitationController` with ``design``) on ``rig`` (a rig factory: the hardware's
    :class:`~bellowpair.firmware_host.rig.Rig` or an
    :class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig`) into ``log_path``, with the
    host loop's logging and safety.  The controller refuses bad options before anything
    moves.  ``on_cycle``: the host loop's (a progress bar)."""
    from bellowpair.firmware_host.excitation import ExcitationController

    controller = ExcitationController(config, **design)
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    began = time.perf_counter()
    metadata = {"excitation": controller.describe()}
    if load is not None:
        metadata["load"] = load
    with rig(config) as session:
        result = session.run(log_path, controller=controller, metadata=metadata,
                             overwrite=overwrite, on_cycle=on_cycle)
    return ExcitationRun(result, controller, log_path, time.perf_counter() - began)


def identify_logs(paths, config, *, extra: tuple = (), hold: tuple = (), progress=None):
    """Read ``paths`` (each refused with a :class:`~.data.LogRefused` naming what is
    missing) and fit ``config``'s model to them (``extra``: further parameters of the model
    file; ``hold``: parameters held at their configured values; ``progress``: the fit's,
    :func:`~.fit.fit`): ``(experiments, FitResult)``."""
    from .data import MIN_PRESSURE_SPAN_PA, LogRefused, pressure_spans, read_experiment
    from .fit import fit

    if not paths:
        raise ParameterError("identify LOG.csv", "none", "at least one log (bellowpair "
                             "excite writes one; calibration and rig logs of this version "
                             "also serve)")
    if len(paths) == 1:
        experiments = [read_experiment(paths[0], config)]
    else:
        # A log whose pressures hardly change (a calibration sweep along the consistent
        # path: the syringe area, the mass) serves beside one that excites them.
        experiments = [read_experiment(p, config, pressure_span=False) for p in paths]
        spans = [max(pressure_spans(e)) for e in experiments]
        n = experiments[0].n_actuators
        if not any(min(pressure_spans(e)) >= MIN_PRESSURE_SPAN_PA for e in experiments):
            raise LogRefused("identify logs", ", ".join(f"{s:.0f} Pa" for s in spans),
                             f"at least one log in which every pressure spans "
                             f"{MIN_PRESSURE_SPAN_PA:g} Pa or more ({n} pressures; "
                             "bellowpair excite)")
    return experiments, fit(experiments, config, extra=extra, hold=hold, progress=progress)


def parse_mismatch(text: str | None, model=None) -> dict:
    """``"Gamma0=2,V0=0.7"`` -> ``{"Gamma0": 2.0, "V0": 0.7}``: each a parameter of
    :func:`truth_parameters` of ``model`` (default: the paper's) and a factor > 0."""
    if text is None or not text.strip():
        return {}
    if model is None:
        from bellowpair.model.plant import model_of

        model = model_of(None)
    names = truth_parameters(model)
    out, pos = {}, 0
    for m in _FACTOR.finditer(text):
        if m.start() != pos:
            break
        pos = m.end()
        name, value = m.group(1), m.group(2)
        if name in out:
            raise ParameterError(f"--mismatch {name}", value, f"one factor per parameter "
                                 f"({name} = {out[name]:g} already)")
        if name not in names:
            raise ParameterError("--mismatch", name, f"one of {', '.join(names)} "
                                 f"(NAME=FACTOR,...: the parameters of {model.name} that "
                                 "the fit estimates)")
        try:
            factor = float(value)
        except ValueError:
            raise ParameterError(f"--mismatch {name}", value, "a factor > 0") from None
        out[name] = real(f"--mismatch {name}", factor, lambda v: v > 0, "a factor > 0")
    if pos != len(text) or text.rstrip().endswith(","):
        raise ParameterError("--mismatch", text, "NAME=FACTOR pairs separated by commas, "
                             "e.g. Gamma0=2,V0=0.7")
    return out


def true_parameters(config, factors: dict) -> dict:
    """The emulated plant's parameters for ``factors``: the configuration's model times the
    factors (:func:`~bellowpair.firmware_host.emulator.plant.plant_params`)."""
    from bellowpair.firmware_host.emulator.plant import plant_params

    plant = plant_params(config, mismatch=True, factors=factors)
    return {name: float(getattr(plant, name)) for name in truth_parameters(config.model)}


def compare_with_truth(result, truth: dict) -> list:
    """One row per parameter of ``truth``: ``{parameter, true, estimate, rel_error, ci_low,
    ci_high, inside}``."""
    rows = []
    for name, true in truth.items():
        if name not in result.estimates:
            continue
        e = result.estimates[name]
        rows.append({"parameter": name, "true": true, "estimate": e.value,
                     "rel_error": (e.value - true) / true, "ci_low": e.ci_low,
                     "ci_high": e.ci_high, "inside": bool(e.ci_low <= true <= e.ci_high)})
    return rows


def tuning_verdict(config, phys) -> dict:
    """What the tuning tool says of the rig with the model ``phys`` and the configured gains,
    rate and stepper mapping: Proposition 2 / Remark 3 over the envelope (``continuous``),
    and the sampled loop as the rig runs it (``sampled``, the decay rate [1/s])."""
    from bellowpair.verify.sampled import SampledRig, law_inputs, sampled_loop
    from bellowpair.verify.tuning import check_tuning

    gains = config.control.gains
    report = check_tuning(gains, phys)
    out = {"gains": {n: float(getattr(gains, n)) for n in ("k_p", "k_m", "k_i", "alpha")},
           "continuous": bool(report.holds),
           "continuous_failures": [c.name for c in report.failures]}
    try:
        rig = SampledRig.from_config(config)
        law = config.control.law
        res = sampled_loop(phys, gains, rig, law=law,
                           law_options=dict(zip(law_inputs(law), config.control.law_inputs)))
        out.update(sampled=bool(res.stable), sampled_decay_per_s=float(res.decay_rate_per_s),
                   sampled_rate_hz=float(rig.sample_rate_hz), k_U=float(rig.k_U),
                   stepper_mapping=rig.stepper_mapping)
    except (ParameterError, ValueError) as exc:
        out.update(sampled=None, sampled_error=str(exc))
    return out


@dataclass
class Tuned:
    """What the tuning tool chooses for a rig's (identified) model: the gains (the
    configured ones if they satisfy Proposition 2 on it, else :func:`~bellowpair.verify.
    sampled.suggest_gains`'), ``k_p`` raised and ``k_U`` chosen on the sampled loop
    (:func:`~bellowpair.verify.sampled.stiffen`), the predicted decay [1/s], and how each was
    found."""

    gains: object
    k_U: float
    decay_per_s: float
    how: str

    def overrides(self) -> dict:
        """``--set`` overrides of a rig configuration that apply it."""
        out = {f"control.gains.{n}": float(getattr(self.gains, n))
               for n in ("k_p", "k_m", "k_i", "alpha")}
        out["control.k_U"] = float(self.k_U)
        out["control.stepper_mapping"] = "gain"
        return out


def tune_for(config, phys, *, load_n: float = 0.0) -> Tuned:
    """The tuning tool's choice for the rig of ``config`` with the model ``phys`` (an
    identified one): Proposition 2 first (the configured gains, else the admissible
    suggestion of the sampled loop), then ``k_p`` raised while the sampled loop stays stable
    at twice it, with its ``k_U``.

    Raises
    ------
    ParameterError
        No admissible tuning gives a stable sampled loop.
    """
    from bellowpair.verify.sampled import (SampledRig, law_inputs, stiffen, suggest_gains)
    from bellowpair.verify.tuning import check_tuning

    law = config.control.law
    options = dict(law=law, law_options=dict(zip(law_inputs(law), config.control.law_inputs)),
                   load_n=load_n)
    rig = SampledRig.from_config(config)
    gains, how = config.control.gains, "the configured gains"
    if not check_tuning(gains, phys).holds:
        gains = suggest_gains(phys, gains, rig, **options).gains
        how = "the sampled loop's suggestion (the configured gains fail Proposition 2)"
    s = stiffen(phys, gains, rig, **options)
    return Tuned(s.gains, float(s.choice.k_U), float(s.choice.result.decay_rate_per_s),
                 f"{how}, k_p raised on the sampled loop (stable at twice it)")


def prefill_for(config, result, experiment) -> int:
    """The pre-fill (``syringe.start_steps``) that brings the actuators from where
    calibration leaves them to the atmosphere, by the identified stiffness: the configured
    pre-fill left them at ``experiment``'s rest pressure (its mean over the actuators, Pa
    gauge); each step adds ``Gamma0_j S / (V_j steps_per_m)`` there."""
    from bellowpair.compiled import Geometry
    from bellowpair.firmware_host.emulator.physics import plant_model

    phys = result.phys
    _M, *VA = Geometry(phys, model=plant_model(phys)).eval(experiment.x0_m)
    n = len(VA) // 2
    per_step = [g * result.syringe_area_m2 / (V * config.steps_per_m)
                for g, V in zip(bulk_moduli(phys), VA[:n])]
    rest = [P - result.value(f"offset_{j}")
            for j, P in enumerate(experiment.rest_pressure_pa, 1)]
    more = -sum(rest) / n / (sum(per_step) / n)
    steps = int(round(config.syringe.start_steps + more))
    return max(config.syringe.min_steps + 20, min(steps, config.syringe.max_steps // 2))

