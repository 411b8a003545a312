"""What the open-loop tests share: the paper's syringes, the start position, a control input,
and eq. (3) written out independently of the compiled code."""

import math

from scipy.optimize import brentq

from bellowpair.firmware_host.controllers import ControlInput
from bellowpair.model import PhysicalParams

S = math.pi * (27e-3 / 2) ** 2     # the paper's syringes, ID 27 mm [m^2]
SPM = 400e3                        # newer firmware: 400 steps/mm
START = 5e-3                       # 2000 steps from step zero
RATE_HZ = 20.84                    # the experiments' loop rate
COMPLIANT = PhysicalParams().replace(Gamma0=2e7)   # water plus tubing, as the emulator tests


def control_input(t, dt_s, *, x=0.0, x_star=0.0, plungers=(START, START), P=(0.0, 0.0)):
    return ControlInput(t, dt_s, x, 0.0, P[0], P[1], x_star, tuple(plungers),
                        tuple(plungers))


# ============================================================ eq. (3), independently


def volumes(phys, x):
    """V1, V2 of eq. (3) written out here (not the compiled code)."""
    def V(s):
        return phys.K0 * (2 / 3 - s / (2 * phys.L0)) * math.sqrt(6 * s / phys.L0) + phys.V0
    return V(phys.x_M - x - phys.x0), V(x + phys.x0)


def consistent_x(phys, d):
    """The x at which plunger displacements with difference d fill both actuators
    exactly (eq. 3, incompressible)."""
    V10, V20 = volumes(phys, 0.0)

    def D(x):
        V1, V2 = volumes(phys, x)
        return ((V2 - V20) - (V1 - V10)) / S - d
    return brentq(D, -phys.x0 * (1 - 1e-9), (phys.x_M - phys.x0) * (1 - 1e-9), xtol=1e-16)
