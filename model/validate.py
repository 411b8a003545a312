"""The validators: one semantics for every value that arrives from a user, a file or a caller.

Every function takes the value's dotted ``name`` (``"control.rate_hz"``, ``"--duration-s"``),
the value as given, and what is allowed, and either returns the value in its canonical type or
raises :class:`~bellowpair.model.errors.ParameterError` naming the three.  The rules, decided
once (``tests/model/test_validate.py`` pins them):

- a **real** is any :class:`numbers.Real` (``int``, ``float``, NumPy scalars, ``Fraction``)
  except ``bool``, and finite; it is returned as ``float``;
- an **integer** is any :class:`numbers.Integral` except ``bool``; a float is not an integer,
  not even ``3.0`` (a TOML ``3.0`` is a float: the file says what it means); returned as
  ``int``;
- a **choice** is one of a fixed tuple of values, compared with ``==`` and of the same type
  (``True`` is not ``1``);
- a **string** is a non-empty ``str`` (white space alone is empty);
- an **address** is a literal IPv4 or IPv6 address string (no host names: nothing here
  resolves names);
- a **port** is an integer in [1, 65535];
- a **flag** is a ``bool``.

``ok`` is a predicate on the canonical value; ``allowed`` says in words what ``ok`` allows,
with the unit (``"> 0 Hz"``).  A value of the wrong type gets the type in front of it:
``"a real number > 0 Hz"``.
"""

from __future__ import annotations

import ipaddress
import math
import numbers

from .errors import ParameterError

__all__ = ["is_real", "is_integer", "real", "integer", "choice", "string", "address", "port",
           "flag"]


def is_real(value) -> bool:
    """Whether ``value`` is a real number in the validators' sense (finite or not)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_integer(value) -> bool:
    """Whether ``value`` is an integer in the validators' sense (no bool, no float)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def real(name: str, value, ok=None, allowed: str = "") -> float:
    """``value`` as a ``float``: a finite real number (not a bool) for which ``ok`` holds.

    Parameters
    ----------
    name : str
        The quantity's dotted name, with its unit where the unit is not SI.
    value
        What arrived.
    ok : callable, optional
        A predicate on ``float(value)``; ``None`` allows every finite real.
    allowed : str
        What ``ok`` allows, in words with the unit, e.g. ``"> 0 Hz"``.
    """
    if type(value) is float and ok is None and math.isfinite(value):
        return value  # the host loop's hot path: a float, nothing more to check
    if not is_real(value):
        raise ParameterError(name, value, _typed("a real number", allowed))
    number = float(value)
    if not math.isfinite(number):
        raise ParameterError(name, value, _typed("a finite real number", allowed))
    if ok is not None and not ok(number):
        raise ParameterError(name, value, allowed or "a finite real number")
    return number


def integer(name: str, value, ok=None, allowed: str = "") -> int:
    """``value`` as an ``int``: an integer (not a bool, not a float) for which ``ok`` holds."""
    if not is_integer(value):
        raise ParameterError(name, value, _typed("an integer", allowed))
    whole = int(value)
    if ok is not None and not ok(whole):
        raise ParameterError(name, value, allowed or "an integer")
    return whole


def choice(name: str, value, choices):
    """``value`` if it is one of ``choices`` (same type: ``True`` is not ``1``)."""
    for candidate in choices:
        if type(value) is type(candidate) and value == candidate:
            return candidate
    raise ParameterError(name, value, "one of " + ", ".join(map(repr, choices)))


def string(name: str, value, allowed: str = "a non-empty string") -> str:
    """``value`` if it is a ``str`` that is not empty or white space alone."""
    if not isinstance(value, str) or not value.strip():
        raise ParameterError(name, value, allowed)
    return value


def address(name: str, value, *, version: int | None = None) -> str:
    """``value`` if it is a literal IP address string (IPv4 or IPv6; ``version`` 4 or 6 to
    allow only one).  Host names are refused: nothing here resolves names."""
    what = {None: "an IP address", 4: "an IPv4 address", 6: "an IPv6 address"}[version]
    allowed = f"{what} string, e.g. '192.168.1.10' (a literal address, not a host name)"
    if not isinstance(value, str):
        raise ParameterError(name, value, allowed)
    try:
        parsed = ipaddress.ip_address(value)
    except ValueError:
        raise ParameterError(name, value, allowed) from None
    if version is not None and parsed.version != version:
        raise ParameterError(name, value, allowed)
    return value


def port(name: str, value) -> int:
    """``value`` if it is a UDP/TCP port number, an integer in [1, 65535]."""
    return integer(name, value, lambda p: 1 <= p <= 65535, "a port, an integer in [1, 65535]")


def flag(name: str, value) -> bool:
    """``value`` if it is a ``bool`` (``1`` and ``"yes"`` are not)."""
    if not isinstance(value, bool):
        raise ParameterError(name, value, "true or false")
    return value


def _typed(kind: str, allowed: str) -> str:
    return f"{kind} {allowed}".strip() if allowed else kind
