"""The emulated rig as a rig factory: :class:`EmulatedRig` gives the same
``with factory(config) as rig: rig.run(log_path, ...)`` as the hardware's
:class:`~bellowpair.firmware_host.rig.Rig`, on the firmware emulator and the plant of
:mod:`.plant`, in process and in simulated time (faster than real time) or over real
pseudo-terminals in real time.  The calibration and the experiments of Section IV-B
(:mod:`bellowpair.firmware_host.analysis.experiments`) run on it.
"""

from __future__ import annotations

import contextlib

from bellowpair.firmware_host.config import RigConfig
from bellowpair.firmware_host.errors import PumpError
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer, real

from .plant import MISMATCH, LoadSwitch, make_in_process_rig, make_rig_emulator

__all__ = ["EmulatedRig"]


class EmulatedRig:
    """A rig factory for the emulated rig: ``with EmulatedRig(load_g=50)(config) as rig:
    rig.run(log_path, ...)``, the same calls as ``with Rig(config) as rig: rig.run(...)``.

    The emulator (:func:`~.plant.make_in_process_rig`, or with ``realtime``
    :func:`~.plant.make_rig_emulator` over one pseudo-terminal per pump) is given to a real
    :class:`~bellowpair.firmware_host.rig.Rig` (discovery, calibration, stop on exit), whose
    host loop then runs unchanged; :meth:`_Session.run` only adds a
    :class:`~.plant.LoadSwitch` that hangs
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
        Plant parameters off the controller's model (:data:`~.plant.MISMATCH`).
    factors : dict, optional
        With ``mismatch``: the plant's parameters are the model's times these factors
        (``{"Gamma0": 2.0, "R": 0.5}``; the others are the model's) instead of
        :data:`~.plant.MISMATCH` -- a truth of one's choosing.
    noise_std_mbar : float
        Pressure sensor noise (Gaussian standard deviation) [mbar], >= 0.
    position_noise_m : float
        Position noise (Gaussian standard deviation) [m], >= 0.
    **firmware_options
        For the firmware emulator (default ``boot_s = 0.05``, ``stable_ms = 300``: the
        calibration waits 0.3 s in band instead of the firmware's 4 s).
    """

    def __init__(self, *, load_g: float = 0.0, seed: int = 0, realtime: bool = False,
                 mismatch: bool = True, factors: dict | None = None,
                 noise_std_mbar: float = 0.5, position_noise_m: float = 1e-5,
                 **firmware_options):
        self.load_g = real("load_g", load_g, lambda v: v >= 0, "a mass >= 0 g")
        self.factors = None if factors is None else dict(factors)
        self.seed = integer("seed", seed, lambda v: v >= 0, "an integer >= 0")
        self.realtime = bool(realtime)
        self.mismatch = bool(mismatch)
        self.noise_std_mbar = real("noise_std_mbar", noise_std_mbar, lambda v: v >= 0,
                                   ">= 0 mbar")
        self.position_noise_m = real("position_noise_m", position_noise_m, lambda v: v >= 0,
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
                "mismatch_factors": ({} if not self.mismatch else dict(MISMATCH)
                                     if self.factors is None else dict(self.factors)),
                "noise_std_mbar": self.noise_std_mbar,
                "position_noise_m": self.position_noise_m,
                "firmware_options": dict(self.firmware_options)}

    @contextlib.contextmanager
    def __call__(self, config: RigConfig):
        from bellowpair.firmware_host.clock import MonotonicClock
        from bellowpair.firmware_host.position import CallablePosition
        from bellowpair.firmware_host.rig import Rig

        if not isinstance(config, RigConfig):
            raise ParameterError("config", config, "a RigConfig (load_config(...))")
        noise = dict(mismatch=self.mismatch, factors=self.factors,
                     noise_std_mbar=self.noise_std_mbar,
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
        except PumpError as exc:
            # A pump that stops answering because the emulated plant stopped (it left its
            # model's envelope): say so, not only that the pump went quiet.
            fault = getattr(plant, "fault", None)
            if fault is None:
                raise
            raise PumpError(f"{exc.detail}; the emulated plant had stopped: {fault}",
                            port=exc.port, key=exc.key) from exc
        finally:
            close()


class _Session:
    """A connected emulated rig: :meth:`run` is :meth:`~bellowpair.firmware_host.rig.Rig.run`
    with the load switched on when control starts."""

    def __init__(self, rig, plant, factory: EmulatedRig):
        self.rig, self.plant, self.factory = rig, plant, factory
        self.config = rig.config
        self.clock = rig.clock

    def run(self, log_path, *, on_phase=None, metadata: dict | None = None, **options):
        """Run the host loop once (:meth:`bellowpair.firmware_host.rig.Rig.run`); returns its
        LoopResult."""
        switch = LoadSwitch(self.plant, self.factory.load_g * 1e-3)

        def phase(name):
            switch(name)
            if on_phase is not None:
                on_phase(name)

        meta = {"emulator": self.factory.describe()}
        meta.update(metadata or {})
        return self.rig.run(log_path, on_phase=phase, metadata=meta, **options)
