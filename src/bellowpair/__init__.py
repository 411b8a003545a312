"""bellowpair: a soft hydraulic antagonistic pair, from the paper's equations to compiled C.

Subpackages: :mod:`bellowpair.model` (the symbolic model), :mod:`bellowpair.codegen`
(CasADi Functions to C), :mod:`bellowpair.compiled` (the extension built from generated/),
:mod:`bellowpair.verify` (machine checks of the paper's claims), :mod:`bellowpair.sim`
(closed-loop simulation), :mod:`bellowpair.bench` (benchmarks), :mod:`bellowpair.firmware_host`
(the rig: serial protocol, transport, emulator physics).
"""

__version__ = "0.1.0"
