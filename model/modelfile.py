"""The model file: actuators declared in TOML, their volumes as expressions read without
running code (issue 12, first part: the file, its reader and its checks).

A model file declares named constants, named sub-expressions, the axis and one volume
function ``V_j(x)`` per actuator, SI units throughout (``model/paper_bellows.toml`` is the
paper's pair)::

    [model]        name, description
    [parameters]   NAME = number           rho, R, m required, and Gamma0 unless every
                                           actuator names its own bulk_modulus
    [definitions]  NAME = "expression"     evaluated in order
    [axis]         x_min, x_max = "expression"   the model holds on the open (x_min, x_max)
    [[actuator]]   name, volume = "expression of x"   one table per actuator, in state order;
                   optionally bulk_modulus = "NAME" (the parameter that is this actuator's
                   effective bulk modulus, Pa; default "Gamma0") and dead_volume = "NAME"
                   (the parameter that is its dead volume, m^3, for identification;
                   default "V0" where the volume uses a parameter V0)
    [potential]    energy = "expression of x"   optional: a conservative force's energy, J
                   (a spring: "k_s*(x - x_s)**2/2"); it joins the Hamiltonian
    [units]        NAME = "unit"            optional: a parameter's unit, for the manifest
    [identification]  what a fit of the model to a rig's logs found (``bellowpair
                   identify`` writes it): optional, data only (:data:`IDENTIFICATION_KEYS`)

**Nothing in a file is run.**  An expression is parsed by :func:`ast.parse` into a syntax
tree and nothing more: :func:`compile_expression` walks that tree and accepts only numbers,
the names it is given, ``pi``, ``+ - * / **``, unary ``+ -``, parentheses and calls of
:data:`FUNCTIONS` with one argument.  Anything else (an attribute, a subscript, a lambda, a
call of anything else, a keyword, a string, a comparison) is refused naming the offending
token; the accepted tree becomes a small immutable :class:`Expr` that :meth:`Expr.emit`
evaluates on a backend (:mod:`.backend`: CasADi or sympy), so the file's volumes are written
once, like every equation of :mod:`.plant`.  A decimal number (in an expression, or a
parameter: the shortest decimal of its double) is read exactly
(``1.5e-4`` is ``3/20000`` on sympy), as it is written.

The checks a file must pass (each refusal a one-line
:class:`~bellowpair.model.errors.ParameterError` naming the file, the table, the key and the
offending token or value): the tables and keys (unknown keys are refused with the known
ones), the required parameters, every parameter a finite number, names that are identifiers
and unique, a non-empty axis, at least one actuator, unique actuator names, and, on a grid
over the axis (:data:`AXIS_SAMPLES` points, the ends inset by :data:`AXIS_INSET` of its
length), every volume finite and positive and every ``A_j = dV_j/dx`` finite, non-zero and of
one sign (the law divides by it).  The grid is a quick refusal, not a proof.

``[identification]`` is informational data, never evaluated: nested tables, strings, finite
numbers, booleans and arrays of those (arrays of tables too); a non-finite number or a date
or time is refused, and so are the known keys' wrong values (:data:`IDENTIFICATION_KEYS`).
It is part of the file's bytes, hence of its ``sha256``: an identified model is another model.
"""

from __future__ import annotations

import ast
import hashlib
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

from .errors import ParameterError
from .validate import real

__all__ = ["Expr", "ActuatorSpec", "ModelFile", "load_model", "compile_expression",
           "FUNCTIONS", "REQUIRED_PARAMETERS", "PAPER_MODEL", "AXIS_SAMPLES", "AXIS_INSET",
           "FrozenTable", "IDENTIFICATION_KEYS", "DEFAULT_BULK_MODULUS",
           "DEFAULT_DEAD_VOLUME"]

#: The functions an expression may call (one argument each), as backend methods.
FUNCTIONS = ("sqrt", "exp", "log", "sin", "cos", "tan", "tanh")
#: The parameters every model needs (bulk modulus, density, damping, moving mass; SI); the
#: bulk modulus ``Gamma0`` only where an actuator has no ``bulk_modulus`` of its own.
REQUIRED_PARAMETERS = ("Gamma0", "rho", "R", "m")
#: The bulk modulus of an actuator that names none (eq. (4)'s ``Gamma0``).
DEFAULT_BULK_MODULUS = "Gamma0"
#: The dead volume of an actuator that names none, where its volume uses this parameter.
DEFAULT_DEAD_VOLUME = "V0"
#: Names an expression may use besides the parameters and definitions.
AXIS_VARIABLE = "x"
CONSTANTS = ("pi",)
#: The paper's pair (Section II, values of Section IV-A): the default model.
PAPER_MODEL = Path(__file__).with_name("paper_bellows.toml")
#: Points of the grid the volumes and areas are checked on, and the relative inset of its ends.
AXIS_SAMPLES = 2001
AXIS_INSET = 1e-9

_TABLES = ("model", "parameters", "definitions", "axis", "actuator", "potential", "units",
           "identification")
_POTENTIAL_KEYS = ("energy",)
#: The units of the required parameters (the others' come from ``[units]``, else "SI").
REQUIRED_UNITS = {"Gamma0": "Pa", "rho": "kg/m^3", "R": "N*s/m", "m": "kg"}
_MODEL_KEYS = ("name", "description")
_AXIS_KEYS = ("x_min", "x_max")
_ACTUATOR_KEYS = ("name", "volume", "bulk_modulus", "dead_volume")
#: The keys of ``[identification]`` that have a meaning (all optional; any other key is
#: free-form data): the parameters the fit identified (their values are the file's
#: ``[parameters]``), and the syringe's bore it identified [mm].
IDENTIFICATION_KEYS = {"parameters": "an array of names of [parameters]",
                       "syringe_inner_diameter_mm": "a finite number > 0 [mm]"}
_IDENTIFIER = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")
_BINARY = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_UNARY = {ast.UAdd: "+", ast.USub: "-"}


# ---------------------------------------------------------------------------- expressions

@dataclass(frozen=True)
class Expr:
    """An accepted expression: an immutable tree of ``("num", Fraction)``,
    ``("name", str)``, ``(op, a, b)`` for ``+ - * / **``, ``("neg", a)`` and
    ``("call", function, a)``.

    Attributes
    ----------
    node : tuple
        The tree.
    text : str
        The expression as written (for messages).
    where : str
        Its place, e.g. ``"paper.toml: actuator[1].volume"`` (for messages).
    """

    node: tuple
    text: str
    where: str = "expression"

    def names(self) -> frozenset:
        """The names the expression uses (``x``, parameters, definitions, ``pi``)."""
        out = set()

        def walk(n):
            if n[0] == "name":
                out.add(n[1])
            elif n[0] != "num":
                for child in n[1:]:
                    if isinstance(child, tuple):
                        walk(child)
        walk(self.node)
        return frozenset(out)

    def emit(self, env: dict, be):
        """The expression on backend ``be``; ``env`` maps every name it uses to a backend
        value (``pi`` is provided)."""
        def go(n):
            kind = n[0]
            if kind == "num":
                return be.rational(n[1].numerator, n[1].denominator)
            if kind == "name":
                if n[1] == "pi":
                    return _pi(be)
                return env[n[1]]
            if kind == "neg":
                return -go(n[1])
            if kind == "call":
                return getattr(be, n[1])(go(n[2]))
            a, b = go(n[1]), go(n[2])
            if kind == "+":
                return a + b
            if kind == "-":
                return a - b
            if kind == "*":
                return a * b
            if kind == "/":
                return a / b
            _check_exponent(self.where, self.text, b)
            exponent = n[2]
            if exponent[0] == "num" and exponent[1].denominator == 1:
                return a ** int(exponent[1])  # an integer power stays a power of a
            return a ** b
        return go(self.node)


#: The largest exponent magnitude: exact arithmetic must not be asked for 9**9**9.
MAX_EXPONENT = 1000


def _check_exponent(where: str, text: str, exponent) -> None:
    try:
        value = float(exponent)
    except (TypeError, ValueError):
        return  # symbolic (a parameter as a symbol): its value is checked where it is given
    if not abs(value) <= MAX_EXPONENT:
        raise ParameterError(f"{where}: an exponent in {text!r}", value,
                             f"a number of magnitude <= {MAX_EXPONENT}")


def _pi(be):
    if be.name.startswith("sympy"):
        import sympy

        return sympy.pi
    return math.pi


def compile_expression(where: str, text, names) -> Expr:
    """Parse ``text`` into an :class:`Expr` without running it.

    Parameters
    ----------
    where : str
        The expression's place in errors, e.g. ``"paper.toml: actuator[1].volume"``.
    text : str
        The expression.
    names : iterable of str
        The names it may use (besides ``pi``).

    Raises
    ------
    ParameterError
        Not a string, a syntax error, or anything but numbers, the given names, ``pi``,
        ``+ - * / **``, unary signs, parentheses and calls of :data:`FUNCTIONS`, naming the
        offending token.
    """
    if not isinstance(text, str) or not text.strip():
        raise ParameterError(where, text, "an expression in a string, e.g. \"2*x + V0\"")
    allowed = set(names) | set(CONSTANTS)
    shown = text if len(text) <= 200 else f"{text[:200]}... ({len(text)} characters)"
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (RecursionError, MemoryError):
        raise ParameterError(where, shown, "an expression nested less deeply "
                             "(a few hundred levels)") from None
    except SyntaxError as exc:
        raise ParameterError(where, shown, f"an expression (syntax error at column "
                             f"{exc.offset}: {exc.msg})") from None

    def refuse(node, what):
        token = ast.get_source_segment(text.strip(), node) or type(node).__name__
        raise ParameterError(where, shown, f"{_GRAMMAR}; {what} {token!r} is not")

    def build(node):
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                refuse(node, "the constant")
            if isinstance(value, float) and not math.isfinite(value):
                refuse(node, "the number")
            # The number as written, exactly ("1.5e-4" is 3/20000), else its value.
            try:
                number = Fraction(ast.get_source_segment(text.strip(), node) or "")
            except ValueError:
                number = Fraction(value)
            return ("num", number)
        if isinstance(node, ast.Name):
            if node.id not in allowed:
                refuse(node, "the name")
            return ("name", node.id)
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            left, right = build(node.left), build(node.right)
            if isinstance(node.op, ast.Pow) and _uses(right, AXIS_VARIABLE):
                refuse(node.right, "an exponent that depends on x,")
            return (_BINARY[type(node.op)], left, right)
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            operand = build(node.operand)
            return operand if isinstance(node.op, ast.UAdd) else ("neg", operand)
        if isinstance(node, ast.Call):
            if isinstance(node.func, ast.Attribute):
                refuse(node.func, "the attribute")
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                refuse(node.func, "the call of")
            if len(node.args) != 1 or node.keywords or isinstance(node.args[0], ast.Starred):
                refuse(node, "the call")
            return ("call", node.func.id, build(node.args[0]))
        if isinstance(node, ast.Attribute):
            refuse(node, "the attribute")
        refuse(node, "the construct")

    try:
        return Expr(build(tree.body), text.strip(), where)
    except RecursionError:
        raise ParameterError(where, shown, "an expression nested less deeply "
                             "(a few hundred levels)") from None


def _uses(node: tuple, name: str) -> bool:
    if node[0] == "name":
        return node[1] == name
    return node[0] != "num" and any(_uses(c, name) for c in node[1:] if isinstance(c, tuple))


_GRAMMAR = ("an expression of numbers, names, pi, + - * / **, parentheses and "
            + ", ".join(FUNCTIONS) + " of one argument")


# ---------------------------------------------------------------------------- the file

@dataclass(frozen=True)
class ActuatorSpec:
    """One actuator of a model file: its name (the pump's handshake key on the rig), its
    volume ``V(x)`` [m^3], the parameter that is its effective bulk modulus ``Gamma0_j`` [Pa]
    (eqs. (4), (6), (7)) and the parameter that is its dead volume [m^3] (``None``: none
    named; identification estimates it when there is one)."""

    name: str
    volume: Expr
    bulk_modulus: str = DEFAULT_BULK_MODULUS
    dead_volume: str | None = None


class FrozenTable(Mapping):
    """A read-only TOML table: ``key -> value`` with values strings, floats, ints, bools,
    :class:`FrozenTable` and tuples of those (a TOML array).

    Hashable, comparable with any mapping (``==`` a ``dict`` of the same items) and
    picklable (a :class:`ModelFile` travels to worker processes with a rig's configuration).

    Parameters
    ----------
    items : mapping or iterable of (str, value), optional
        The table's content, already frozen (:func:`_frozen` freezes a ``tomllib`` table).
    """

    __slots__ = ("_items",)

    def __init__(self, items=()):
        object.__setattr__(self, "_items", dict(items))

    def __getitem__(self, key):
        return self._items[key]

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(frozenset(self._items.items()))

    def __setattr__(self, key, value):
        raise AttributeError("FrozenTable is read-only")

    def __reduce__(self):
        return (FrozenTable, (tuple(self._items.items()),))

    def __repr__(self) -> str:
        return f"FrozenTable({self._items!r})"

    def as_dict(self) -> dict:
        """The table as plain ``dict`` and ``list`` values (JSON-ready)."""
        def plain(value):
            if isinstance(value, FrozenTable):
                return value.as_dict()
            if isinstance(value, tuple):
                return [plain(v) for v in value]
            return value
        return {key: plain(value) for key, value in self._items.items()}


@dataclass(frozen=True)
class ModelFile:
    """A model file, read and checked (:func:`load_model`).

    Attributes
    ----------
    name, description : str
    parameters : dict
        Name -> value (float, SI).
    definitions : tuple of (str, Expr)
        In the file's order; each may use the parameters, ``x`` and the definitions above it.
    x_min, x_max : float
        The axis: the model holds on the open interval ``(x_min, x_max)`` [m].
    actuators : tuple of ActuatorSpec
        In the state's order.
    source : Path
    sha256 : str
        Of the file's bytes (``[identification]`` included).
    identification : FrozenTable
        The ``[identification]`` table, read-only (empty when the file has none): what a
        fit found, as data; ``parameters`` (a tuple of names of :attr:`parameters`) and
        ``syringe_inner_diameter_mm`` (float) have a meaning (:data:`IDENTIFICATION_KEYS`).
    """

    name: str
    description: str
    parameters: dict
    definitions: tuple
    x_min: float
    x_max: float
    actuators: tuple
    source: Path
    sha256: str
    axis_exprs: tuple = (None, None)
    potential_energy: Expr | None = None
    units: tuple = ()
    identification: FrozenTable = field(default_factory=FrozenTable)

    @property
    def identified_parameters(self) -> tuple:
        """The names in ``[identification] parameters`` (empty without one)."""
        return tuple(self.identification.get("parameters", ()))

    @property
    def n_actuators(self) -> int:
        return len(self.actuators)

    @property
    def bulk_moduli(self) -> tuple:
        """The parameter that is each actuator's bulk modulus, in the state's order."""
        return tuple(a.bulk_modulus for a in self.actuators)

    @property
    def dead_volumes(self) -> tuple:
        """The parameter that is each actuator's dead volume (``None`` where none is)."""
        return tuple(a.dead_volume for a in self.actuators)

    def role(self, parameter: str) -> str:
        """What ``parameter`` is: ``"Gamma0"`` (an actuator's bulk modulus), ``"V0"`` (an
        actuator's dead volume), else its own name (how a mismatch, an identification goal
        or a truth's range treats it: the paper's ``Gamma0`` and ``V0`` stand for each
        actuator's own)."""
        if parameter in self.bulk_moduli:
            return DEFAULT_BULK_MODULUS
        if parameter in self.dead_volumes:
            return DEFAULT_DEAD_VOLUME
        return parameter

    @property
    def actuator_names(self) -> tuple:
        return tuple(a.name for a in self.actuators)

    def unit(self, parameter: str) -> str:
        """A parameter's unit: the required ones' and the bulk moduli's are known, the
        others' from ``[units]`` (a dead volume's: m^3 unless ``[units]`` says)."""
        if parameter in self.bulk_moduli:
            return "Pa"
        known = REQUIRED_UNITS.get(parameter) or dict(self.units).get(parameter)
        if known is None and parameter in self.dead_volumes:
            return "m^3"
        return known or "SI"

    def axis(self, parameters: dict | None = None) -> tuple:
        """``(x_min, x_max)`` [m] with the parameters' values replaced by ``parameters``
        (floats); the file's own values give :attr:`x_min`, :attr:`x_max`."""
        if not parameters:
            return self.x_min, self.x_max
        from .backend import sympy_backend

        be = sympy_backend()
        env = self.environment(be.sym("x"), be, {k: float(v) for k, v in parameters.items()
                                                  if k in self.parameters})
        ends = []
        for expr, fixed in zip(self.axis_exprs, (self.x_min, self.x_max)):
            ends.append(fixed if expr is None else float(expr.emit(env, be).evalf()))
        return tuple(ends)

    def check_values(self, values: dict, where: str) -> None:
        """Refuse parameter values at which the model is not valid: the checks of
        :func:`load_model` (a non-empty axis; on it, volumes finite and > 0, areas finite,
        non-zero and of one sign, a finite force of the potential) at ``values`` instead of
        the file's.  ``where`` starts each error (``"model (R = 7.0)"``)."""
        import dataclasses

        replaced = dataclasses.replace(self, parameters=dict(self.parameters, **values))
        x_min, x_max = self.axis(values)
        if not x_min < x_max:
            raise ParameterError(f"{where}: axis", (x_min, x_max),
                                 "x_min < x_max (a non-empty interval)")
        _check_on_the_axis(where, dataclasses.replace(replaced, x_min=x_min, x_max=x_max))

    def potential(self, x, be, parameters: dict | None = None):
        """The ``[potential]`` energy ``Phi(x)`` [J] on backend ``be``, or ``None``."""
        if self.potential_energy is None:
            return None
        return self.potential_energy.emit(self.environment(x, be, parameters), be)

    def environment(self, x, be, parameters: dict | None = None) -> dict:
        """Name -> backend value for ``x``, the parameters (``parameters`` may replace
        their values, e.g. with symbols) and the definitions, in order."""
        env = {AXIS_VARIABLE: x}
        values = dict(self.parameters, **(parameters or {}))
        env.update({k: (v if not isinstance(v, float) else _exact(be, v))
                    for k, v in values.items()})
        for name, expr in self.definitions:
            env[name] = expr.emit(env, be)
        return env

    def volumes(self, x, be, parameters: dict | None = None) -> tuple:
        """``(V_1(x), ..., V_N(x))`` [m^3] on backend ``be``."""
        env = self.environment(x, be, parameters)
        return tuple(a.volume.emit(env, be) for a in self.actuators)

    def areas(self, x, be, parameters: dict | None = None) -> tuple:
        """``A_j = dV_j/dx`` [m^2]; ``x`` must be a symbol of ``be``."""
        return tuple(be.diff(v, x) for v in self.volumes(x, be, parameters))


def _depends_on(expr: Expr, definitions) -> frozenset:
    """The names ``expr`` uses, through the definitions it uses too."""
    defined = dict(definitions)
    out, todo = set(), list(expr.names())
    while todo:
        name = todo.pop()
        if name not in out:
            out.add(name)
            if name in defined:
                todo.extend(defined[name].names())
    return frozenset(out)


def _exact(be, value: float):
    # The decimal the file wrote (a float's shortest round trip: 0.02 is 1/50), as the
    # numbers inside expressions are read.
    q = Fraction(repr(value))
    return be.rational(q.numerator, q.denominator)


def load_model(path) -> ModelFile:
    """Read and check a model file.

    Raises
    ------
    ParameterError
        One line naming the file, the table, the key and what is wrong (see the module).
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ParameterError("model file", where, "an existing TOML file")
    raw = path.read_bytes()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ParameterError("model file", where, f"a UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("model file", where, f"valid TOML ({exc})") from None
    _known(where, "the file", data, _TABLES)

    model = _table(where, data, "model")
    _known(where, "[model]", model, _MODEL_KEYS)
    name = model.get("name")
    if not isinstance(name, str) or not _IDENTIFIER.match(name):
        raise ParameterError(f"{where}: model.name", name,
                             "an identifier (a letter, then letters, digits, _)")
    description = model.get("description", "")
    if not isinstance(description, str):
        raise ParameterError(f"{where}: model.description", description, "a string")

    params = _table(where, data, "parameters")
    parameters = {}
    for key, value in params.items():
        _name(where, "parameters", key)
        parameters[key] = real(f"{where}: parameters.{key}", value, None,
                               "a finite number (SI)")
    actuators = data.get("actuator")
    own_moduli = (isinstance(actuators, list) and actuators
                  and all(isinstance(t, dict) and "bulk_modulus" in t for t in actuators))
    required = [k for k in REQUIRED_PARAMETERS if not (own_moduli and k == DEFAULT_BULK_MODULUS)]
    missing = [k for k in required if k not in parameters]
    if missing:
        raise ParameterError(f"{where}: parameters", sorted(parameters),
                             f"the required {', '.join(required)} (missing "
                             f"{', '.join(missing)}"
                             + ("; Gamma0 is the bulk modulus of every actuator that names no "
                                "bulk_modulus of its own)" if "Gamma0" in missing else ")"))

    known = set(parameters)
    definitions = []
    defs = data.get("definitions", {})
    if not isinstance(defs, dict):
        raise ParameterError(f"{where}: definitions", defs, "a table of name = \"expression\"")
    for key, text in defs.items():
        _name(where, "definitions", key)
        if key in known:
            raise ParameterError(f"{where}: definitions.{key}", text,
                                 f"a new name ({key!r} is a parameter)")
        expr = compile_expression(f"{where}: definitions.{key}", text, known | {AXIS_VARIABLE})
        definitions.append((key, expr))
        known.add(key)

    axis = _table(where, data, "axis")
    _known(where, "[axis]", axis, _AXIS_KEYS)
    ends = {}
    for key in _AXIS_KEYS:
        if key not in axis:
            raise ParameterError(f"{where}: axis", sorted(axis), f"both {' and '.join(_AXIS_KEYS)}")
        value = axis[key]
        expr = (compile_expression(f"{where}: axis.{key}", value, known)
                if isinstance(value, str) else None)
        ends[key] = (expr, value)

    if not isinstance(actuators, list) or not actuators:
        raise ParameterError(f"{where}: actuator", actuators,
                             "at least one [[actuator]] table with a name and a volume")
    specs, seen = [], set()
    for i, table in enumerate(actuators, 1):
        at = f"{where}: actuator[{i}]"
        if not isinstance(table, dict):
            raise ParameterError(at, table, "a table with a name and a volume")
        _known(where, f"actuator[{i}]", table, _ACTUATOR_KEYS)
        act_name = table.get("name")
        if not isinstance(act_name, str) or not _IDENTIFIER.match(act_name):
            raise ParameterError(f"{at}.name", act_name,
                                 "an identifier (on the rig: the pump's handshake key)")
        if act_name in seen:
            raise ParameterError(f"{at}.name", act_name, "a name no other actuator has")
        seen.add(act_name)
        volume = compile_expression(f"{at}.volume", table.get("volume"), known | {AXIS_VARIABLE})
        uses = _depends_on(volume, definitions)
        modulus = table.get("bulk_modulus", DEFAULT_BULK_MODULUS)
        if not isinstance(modulus, str) or modulus not in parameters:
            raise ParameterError(f"{at}.bulk_modulus", modulus,
                                 f"the name of a parameter of [parameters] (its effective "
                                 f"bulk modulus, Pa): one of {', '.join(parameters)}")
        real(f"{where}: parameters.{modulus} (actuator {act_name!r}'s bulk modulus)",
             parameters[modulus], lambda v: v > 0, "> 0 Pa")
        dead = table.get("dead_volume")
        if dead is not None and (not isinstance(dead, str) or dead not in parameters
                                 or dead not in uses):
            raise ParameterError(f"{at}.dead_volume", dead,
                                 "the name of a parameter of [parameters] that its volume "
                                 f"uses (its dead volume, m^3): one of "
                                 f"{', '.join(n for n in parameters if n in uses) or 'none'}")
        if dead is None and DEFAULT_DEAD_VOLUME in parameters and DEFAULT_DEAD_VOLUME in uses:
            dead = DEFAULT_DEAD_VOLUME
        specs.append(ActuatorSpec(act_name, volume, modulus, dead))

    potential = None
    if "potential" in data:
        table = _table(where, data, "potential")
        _known(where, "[potential]", table, _POTENTIAL_KEYS)
        if "energy" not in table:
            raise ParameterError(f"{where}: potential", sorted(table),
                                 "an energy = \"expression of x\" [J]")
        potential = compile_expression(f"{where}: potential.energy", table["energy"],
                                       known | {AXIS_VARIABLE})
    units = []
    if "units" in data:
        for key, unit in _table(where, data, "units").items():
            if key not in parameters:
                raise ParameterError(f"{where}: units.{key}", unit,
                                     f"the unit of a parameter (no parameter {key!r})")
            if not isinstance(unit, str) or not unit or len(unit) > 40:
                raise ParameterError(f"{where}: units.{key}", unit,
                                     "a unit as a short string (\"m\", \"m^3\", \"N/m\")")
            units.append((key, unit))
    identification = (_identification(where, data["identification"], parameters)
                      if "identification" in data else FrozenTable())

    common = dict(name=name, description=description, parameters=parameters,
                  definitions=tuple(definitions), actuators=tuple(specs), source=path,
                  sha256=hashlib.sha256(raw).hexdigest(),
                  axis_exprs=(ends["x_min"][0], ends["x_max"][0]),
                  potential_energy=potential, units=tuple(units),
                  identification=identification)
    candidate = ModelFile(x_min=math.nan, x_max=math.nan, **common)
    x_min, x_max = (_axis_end(where, key, *ends[key], candidate) for key in _AXIS_KEYS)
    if not x_min < x_max:
        raise ParameterError(f"{where}: axis", (x_min, x_max),
                             "x_min < x_max (a non-empty interval)")
    model_file = ModelFile(x_min=x_min, x_max=x_max, **common)
    _check_on_the_axis(where, model_file)
    return model_file


_DATA = ("informational data: a table, a string, a finite number, a boolean or an array of "
         "those (nothing in [identification] is evaluated)")


def _frozen(where, key, value):
    """A ``tomllib`` value of ``[identification]`` at ``key`` (a dotted path), frozen:
    tables as :class:`FrozenTable`, arrays as tuples; a non-finite number, a date or a time
    is refused."""
    if isinstance(value, dict):
        return FrozenTable((k, _frozen(where, f"{key}.{k}", v)) for k, v in value.items())
    if isinstance(value, list):
        return tuple(_frozen(where, f"{key}[{i}]", v) for i, v in enumerate(value, 1))
    if isinstance(value, float) and not math.isfinite(value):
        raise ParameterError(f"{where}: {key}", value, f"{_DATA}; a number must be finite")
    if not isinstance(value, (str, bool, int, float)):  # datetime, date, time
        raise ParameterError(f"{where}: {key}", value, f"{_DATA}; a date or time is not")
    return value


def _identification(where, table, parameters) -> FrozenTable:
    """``[identification]``, checked (its known keys too) and frozen."""
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: [identification]", table, "a table")
    out = _frozen(where, "identification", table)
    if "parameters" in out:
        names = out["parameters"]
        known = f"names of parameters of [parameters] ({', '.join(parameters)})"
        if not isinstance(names, tuple) or not all(isinstance(n, str) for n in names):
            raise ParameterError(f"{where}: identification.parameters", table["parameters"],
                                 f"an array of strings: the {known} that were identified")
        for i, name in enumerate(names, 1):
            if name not in parameters:
                raise ParameterError(f"{where}: identification.parameters[{i}]", name,
                                     f"one of the {known} (no parameter {name!r})")
    if "syringe_inner_diameter_mm" in out:
        out = FrozenTable(dict(out, syringe_inner_diameter_mm=real(
            f"{where}: identification.syringe_inner_diameter_mm",
            out["syringe_inner_diameter_mm"], lambda v: v > 0,
            "a finite number > 0 mm (the identified syringe bore)")))
    return out


def _table(where, data, key) -> dict:
    table = data.get(key)
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: [{key}]", table, "a table")
    return table


def _known(where, what, table, keys) -> None:
    for key in table:
        if key not in keys:
            raise ParameterError(f"{where}: {what}", key,
                                 f"a key among {', '.join(keys)} (unknown key {key!r})")


def _name(where, table, key) -> None:
    if not _IDENTIFIER.match(key) or key in (AXIS_VARIABLE, *CONSTANTS, *FUNCTIONS):
        raise ParameterError(f"{where}: {table}.{key}", key,
                             f"an identifier that is not {AXIS_VARIABLE}, "
                             f"{', '.join(CONSTANTS)} or a function name")


def _axis_end(where, key, expr, value, model_file) -> float:
    from .backend import sympy_backend

    if expr is None:
        return real(f"{where}: axis.{key}", value, None, "a finite number [m] or an expression")
    be = sympy_backend()
    env = model_file.environment(be.sym("x"), be)
    number = complex(expr.emit(env, be).evalf())
    if number.imag != 0 or not math.isfinite(number.real):
        raise ParameterError(f"{where}: axis.{key}", expr.text, "a finite real position [m]")
    return number.real


def _check_on_the_axis(where, model_file) -> None:
    """Volumes finite and > 0, areas finite, non-zero and of one sign, on the axis grid."""
    import numpy as np
    import sympy

    from .backend import sympy_backend

    be = sympy_backend()
    x = be.sym("x")
    span = model_file.x_max - model_file.x_min
    grid = np.linspace(model_file.x_min + AXIS_INSET * span, model_file.x_max - AXIS_INSET * span,
                       AXIS_SAMPLES)
    Phi = model_file.potential(x, be)
    if Phi is not None:
        with np.errstate(all="ignore"):
            e = np.asarray(sympy.lambdify(x, sympy.diff(Phi, x), "numpy")(grid),
                           dtype=complex) * np.ones_like(grid)
        bad = ~(np.isfinite(e) & (e.imag == 0))
        if bad.any():
            k = int(np.argmax(bad))
            raise ParameterError(f"{where}: potential.energy", model_file.potential_energy.text,
                                 f"an energy whose force -dPhi/dx is finite and real on the "
                                 f"axis ({e[k]:.4g} N at x = {grid[k]!r} m)")
    volumes = model_file.volumes(x, be)
    for spec, volume in zip(model_file.actuators, volumes):
        at = f"{where}: actuator {spec.name!r}"
        # lambdify prints the *accepted* tree (numbers, names, + - * / **, FUNCTIONS) as
        # NumPy code: no text of the file is ever evaluated.
        with np.errstate(all="ignore"):
            v = np.asarray(sympy.lambdify(x, volume, "numpy")(grid), dtype=complex) \
                * np.ones_like(grid)
            a = np.asarray(sympy.lambdify(x, sympy.diff(volume, x), "numpy")(grid),
                           dtype=complex) * np.ones_like(grid)
        bad = ~(np.isfinite(v) & (v.imag == 0) & (v.real > 0))
        if bad.any():
            k = int(np.argmax(bad))
            raise ParameterError(f"{at}.volume", spec.volume.text,
                                 f"a finite volume > 0 m^3 on the axis ({v[k]:.4g} at "
                                 f"x = {grid[k]!r} m)")
        a = a.real
        bad = ~(np.isfinite(a)) | (a == 0) | (np.sign(a) != np.sign(a[0]))
        if bad.any():
            k = int(np.argmax(bad))
            raise ParameterError(f"{at}.volume", spec.volume.text,
                                 f"an area A = dV/dx that is finite, non-zero and of one sign "
                                 f"on the axis (the law divides by it): A = {a[k]:.4g} m^2 at "
                                 f"x = {grid[k]!r} m, {a[0]:.4g} m^2 at x_min")
