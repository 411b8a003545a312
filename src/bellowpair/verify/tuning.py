"""The stability conditions of Proposition 2 and Remark 3, checked over the validity envelope.

Proposition 2 asks for ``Theta`` of eq. (18) to be positive definite.  By Sylvester's
criterion its leading principal minors are

- ``(R - alpha M) / (k_m M^2)``,
- ``((R - alpha M) alpha k_m - 1/4) / (k_m^2 M^2)``,
- ``2 k_i`` times the second,

so, with ``alpha, k_m > 0`` (which :class:`~bellowpair.model.params.Gains` enforces),
``Theta > 0  <=>  k_i > 0  and  (R - alpha M) alpha k_m > 1/4`` (the second minor implies the
first).  Remark 3 adds ``alpha < R/M`` (the damping ``S22 = k_m (R - alpha M)`` must not be
negative) and, for a force with ``dF/dt = c xdot``, ``0 <= c <= epsilon``, replaces ``1/4`` by
``(1 + epsilon k_m)^2 / 4`` (eq. (21)).

The mass ``M(x) = m + rho (V_1(x) + ... + V_N(x))`` of eq. (5) changes with the position, so
every condition must hold for every ``x`` of the envelope.  :func:`~.mass.mass_enclosure`
encloses ``M(x)`` rigorously with interval arithmetic (``mpmath.iv``) over the model's closed
axis (the paper's stroke ``[-x0, x_M - x0]``); :func:`check_tuning` evaluates the conditions on that enclosure, again
in interval arithmetic, and decides "holds" only when the whole interval clears the bound
(an undecidable overlap counts as a failure).  Since ``(R - alpha M) alpha k_m`` and
``R/M`` both decrease in ``M``, the binding case is the largest mass.

The conditions are the same for every number ``N`` of actuators: ``Theta``'s last entry is
``N k_i`` (still ``k_i > 0``) and its other entries involve only ``M``, ``R`` and the gains.
The parameters are a :class:`~bellowpair.model.params.PhysicalParams` (the paper's pair) or
a :class:`~bellowpair.model.params.ModelParams` (any model file, at its values).

SI units throughout: kg, N*s/m, 1/s; ``epsilon`` in N/m.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from bellowpair.model.errors import ParameterError
from bellowpair.model.params import (GAIN_NAMES, GAIN_PRESETS, Gains, ModelParams,
                                     PhysicalParams, gains_table)
from bellowpair.model.validate import real

from .mass import (JSON_DIGITS, MassEnclosure, interval_precision, lower_bound, mass_enclosure,
                   round_significant, upper_bound)

__all__ = [
    "Condition",
    "TuningReport",
    "check_tuning",
    "admissible_region_plot",
    "gains_from_file",
    "K_I_POSITIVE",
    "ALPHA_BELOW_R_OVER_M",
    "SYLVESTER",
    "SYLVESTER_TIME_VARYING",
]

#: Condition names (stable; they read as the condition).  ``k_i > 0``: third minor of
#: eq. (18).
K_I_POSITIVE = "k_i > 0"
#: Remark 3's bound on the observer gain, for every x (``S22 = k_m (R - alpha M) >= 0``).
ALPHA_BELOW_R_OVER_M = "alpha < R/M"
#: Proposition 2, second minor of eq. (18), for every x.
SYLVESTER = "(R - alpha M) alpha k_m > 1/4"
#: Remark 3, second minor of eq. (21) (``epsilon > 0``), for every x.
SYLVESTER_TIME_VARYING = "(R - alpha M) alpha k_m > (1 + epsilon k_m)^2/4"


# --------------------------------------------------------------------------------------
# 2. the conditions


@dataclass(frozen=True)
class Condition:
    """One stability condition ``quantity > required`` for every ``x`` of the envelope.

    Attributes
    ----------
    name : str
        Stable name, e.g. :data:`SYLVESTER`.
    expression : str
        The condition as text.
    source : str
        Where it comes from in the paper.
    quantity : str
        The left-hand side (that varies over the envelope).
    unit : str
        Unit of ``quantity`` and ``required``.
    value_lo, value_hi : float
        Rigorous range of ``quantity`` over the envelope.
    required : float
        The lower bound ``quantity`` must exceed (its enclosure's upper end).
    slack : float
        ``value_lo - required``: negative when the condition fails somewhere.
    relative_slack : float
        ``slack / max(|value_lo|, |required|)``, in ``(-2, 1]``; monotone in ``value_lo``.
    holds : bool
        ``value_lo > required`` proven (a range touching the bound does not hold).
    """

    name: str
    expression: str
    source: str
    quantity: str
    unit: str
    value_lo: float
    value_hi: float
    required: float
    slack: float
    relative_slack: float
    holds: bool

    def as_dict(self, digits: int = JSON_DIGITS) -> dict:
        return {
            "name": self.name,
            "expression": self.expression,
            "source": self.source,
            "quantity": self.quantity,
            "unit": self.unit,
            "range": [round_significant(self.value_lo, digits, "down"),
                      round_significant(self.value_hi, digits, "up")],
            "required": round_significant(self.required, digits, "up"),
            "slack": round_significant(self.slack, digits),
            "relative_slack": round_significant(self.relative_slack, digits),
            "holds": self.holds,
        }

    def describe(self) -> str:
        """One line: the condition, its range over the envelope, what is required."""
        unit = f" {self.unit}" if self.unit else ""
        return (f"{self.name} (for all x): {self.quantity} over the envelope in "
                f"[{self.value_lo:.9g}, {self.value_hi:.9g}]{unit}, required > "
                f"{self.required:.9g}{unit} ({'holds' if self.holds else 'FAILS'}, slack "
                f"{self.slack:.6g}{unit})")


@dataclass(frozen=True)
class TuningReport:
    """Proposition 2 / Remark 3 for one tuning, over the validity envelope.

    Attributes
    ----------
    gains : Gains
    R : float
        Damping of the transmission, N*s/m.
    epsilon : float
        Bound on ``c`` of ``dF/dt = c xdot`` (Remark 3), N/m; 0 for a constant force.
    mass : MassEnclosure
        The mass range over the stroke.
    conditions : tuple of Condition
    product_lo, product_hi : float
        ``(R - alpha M(x)) alpha k_m`` over the envelope (rigorous range).
    holds : bool
        Every condition holds.
    margin : float
        The smallest relative slack.
    binding : str
        The condition with the smallest relative slack.
    """

    gains: Gains
    R: float
    epsilon: float
    mass: MassEnclosure
    conditions: tuple
    product_lo: float
    product_hi: float
    holds: bool
    margin: float
    binding: str

    @property
    def failures(self) -> tuple:
        """The conditions that do not hold."""
        return tuple(c for c in self.conditions if not c.holds)

    @property
    def mass_range(self) -> tuple:
        """``(M_lo, M_hi)``, kg (see :func:`.mass.mass_range`)."""
        return self.mass.lo, self.mass.hi

    @property
    def product_range(self) -> tuple:
        """``(R - alpha M(x)) alpha k_m`` over the envelope, ``(lo, hi)``."""
        return self.product_lo, self.product_hi

    def summary(self) -> str:
        """One line: verdict, margin and binding condition, the product's range, M's range."""
        g = self.gains
        verdict = ("holds" if self.holds
                   else f"FAILS ({', '.join(c.name for c in self.failures)})")
        eps = f", epsilon = {self.epsilon:g} N/m" if self.epsilon else ""
        return (f"k_p={g.k_p:g}, k_m={g.k_m:g}, k_i={g.k_i:g}, alpha={g.alpha:g}{eps}: "
                f"{verdict}; margin {self.margin:.4g} (binding: {self.binding}); "
                f"(R - alpha M) alpha k_m in [{self.product_lo:.6g}, {self.product_hi:.6g}] "
                f"for M in [{self.mass.lo:.7g}, {self.mass.hi:.7g}] kg")

    def condition(self, name: str) -> Condition:
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(name)

    def as_dict(self, digits: int = JSON_DIGITS) -> dict:
        """JSON-ready (for ``build/verify.json``'s ``"tuning"``; serialize with sort_keys)."""
        return {
            "gains": _gains_dict(self.gains),
            "R": self.R,
            "epsilon": self.epsilon,
            "mass_range": self.mass.as_dict(digits),
            "product_R_minus_alpha_M_alpha_k_m": [
                round_significant(self.product_lo, digits, "down"),
                round_significant(self.product_hi, digits, "up")],
            "conditions": [c.as_dict(digits) for c in self.conditions],
            "holds": self.holds,
            "failures": [c.name for c in self.failures],
            "margin": round_significant(self.margin, digits),
            "binding": self.binding,
        }

    def manifest_record(self, digits: int = JSON_DIGITS) -> dict:
        """The ``"tuning"`` entry of ``generated/manifest.json``: which tuning the generation
        was checked for, and the verdict."""
        return {
            "gains": _gains_dict(self.gains),
            "epsilon": self.epsilon,
            "verified": self.holds,
            "failures": [c.name for c in self.failures],
            "margin": round_significant(self.margin, digits),
            "binding": self.binding,
            "mass_range_kg": [round_significant(self.mass.lo, digits, "down"),
                              round_significant(self.mass.hi, digits, "up")],
            "checked_by": "bellowpair.verify.tuning.check_tuning",
        }


def _gains_dict(gains: Gains) -> dict:
    return {name: float(getattr(gains, name)) for name in GAIN_NAMES}


def _condition(name, expression, source, quantity, unit, value, required) -> Condition:
    """A condition ``value > required`` from interval enclosures."""
    v_lo, v_hi, req = lower_bound(value), upper_bound(value), upper_bound(required)
    holds = bool(value.a > required.b)
    slack = v_lo - req
    scale = max(abs(v_lo), abs(req))
    rel = slack / scale if scale > 0 else 0.0
    return Condition(name=name, expression=expression, source=source, quantity=quantity,
                     unit=unit, value_lo=v_lo, value_hi=v_hi, required=req, slack=slack,
                     relative_slack=rel, holds=holds)


def _params(phys, model=None):
    """``phys`` resolved: a :class:`PhysicalParams` or :class:`ModelParams` (see
    :func:`.symbolic.resolve`); a ``ParameterError`` for anything else."""
    if phys is not None and not isinstance(phys, (PhysicalParams, ModelParams)):
        raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams or ModelParams")
    from .symbolic import resolve

    return resolve(phys, model)[0]


def check_tuning(gains: Gains, phys=None, epsilon: float = 0.0, *,
                 model=None, mass: MassEnclosure | None = None) -> TuningReport:
    """Check Proposition 2 (with Remark 3) for ``gains`` over the envelope of ``phys``.

    Parameters
    ----------
    gains : Gains
    phys : PhysicalParams or ModelParams, optional
        A :class:`PhysicalParams` (the paper's pair) or a :class:`ModelParams` (its model
        file's volumes and axis at its values).  Default: the model's own values (the
        paper's, Section IV-A, when ``model`` is ``None``).
    epsilon : float
        Remark 3's bound on ``c`` in ``dF/dt = c xdot``, N/m (default 0: constant force).
    model : ModelFile, optional, keyword only
        The model when ``phys`` is ``None`` (else ``phys``' own; they must agree).
    mass : MassEnclosure, optional, keyword only
        ``mass_enclosure(phys)``, computed once by the caller for many gains on one model
        (a sweep); default: computed here (it is most of the check's time).

    Returns
    -------
    TuningReport
        Conditions, in this order:

        :data:`K_I_POSITIVE`
            ``k_i > 0`` (the third minor of eq. (18)).
        :data:`ALPHA_BELOW_R_OVER_M`
            ``alpha < R/M(x)`` for all ``x`` (Remark 3: ``S22 = k_m (R - alpha M) >= 0``).
        :data:`SYLVESTER` (``epsilon = 0``) or :data:`SYLVESTER_TIME_VARYING`
            ``(R - alpha M(x)) alpha k_m > (1 + epsilon k_m)^2 / 4`` for all ``x`` (the second
            minor of eq. (18); of eq. (21) when ``epsilon > 0``).

        The margin is the smallest relative slack, ``slack / max(|worst value|, |bound|)``
        (see :class:`Condition`); the binding condition is the one that attains it.

    Raises
    ------
    ParameterError
        For gains that are not :class:`Gains`, or a negative / non-finite ``epsilon``.
    """
    if not isinstance(gains, Gains):
        raise ParameterError("gains", gains, "a bellowpair.model.Gains")
    phys = _params(phys, model)
    epsilon = real("epsilon", epsilon, lambda e: e >= 0, ">= 0 N/m")
    enc = mass_enclosure(phys) if mass is None else mass
    if not isinstance(enc, MassEnclosure):
        raise ParameterError("mass", enc, "a MassEnclosure (mass_enclosure(phys))")
    with interval_precision() as iv:
        M = iv.mpf([enc.lo, enc.hi])
        R, alpha, k_m, k_i = (iv.mpf(v) for v in (phys.R, gains.alpha, gains.k_m, gains.k_i))
        eps = iv.mpf(epsilon)
        product = (R - alpha * M) * alpha * k_m  # one occurrence of M: the exact range
        required = (1 + eps * k_m) ** 2 / 4
        eps_text = ("1/4" if epsilon == 0
                    else f"(1 + epsilon k_m)^2/4 with epsilon = {epsilon!r} N/m")
        conditions = (
            _condition(K_I_POSITIVE, "k_i > 0", "Proposition 2 (eq. (18), third minor)",
                       "k_i", "1/s", k_i, iv.mpf(0)),
            _condition(ALPHA_BELOW_R_OVER_M, "alpha < R/M(x) for all x",
                       "Remark 3 (S22 = k_m (R - alpha M) >= 0)", "R/M(x)", "1/s", R / M, alpha),
            _condition(SYLVESTER if epsilon == 0 else SYLVESTER_TIME_VARYING,
                       f"(R - alpha M(x)) alpha k_m > {eps_text} for all x",
                       "Proposition 2 (eq. (18), second minor)" if epsilon == 0
                       else "Remark 3 (eq. (21), second minor)",
                       "(R - alpha M(x)) alpha k_m", "", product, required),
        )
    binding = min(conditions, key=lambda c: c.relative_slack)
    return TuningReport(gains=gains, R=float(phys.R), epsilon=float(epsilon), mass=enc,
                        conditions=conditions, product_lo=lower_bound(product),
                        product_hi=upper_bound(product), holds=all(c.holds for c in conditions),
                        margin=binding.relative_slack, binding=binding.name)


# --------------------------------------------------------------------------------------
# 3. the admissible region


def _km_bounds(alpha, q_of_alpha, epsilon):
    """Admissible ``k_m`` interval(s) for each ``alpha`` (numpy arrays; nan where none).

    ``q = (R - alpha M_max) alpha``.  ``epsilon = 0``: ``k_m > 1/(4 q)`` for ``q > 0``.
    ``epsilon > 0``: ``eps^2 k^2 - 2 k (2q - eps) + 1 < 0``, i.e. ``k`` between the roots,
    which are real only for ``q >= epsilon``.
    """
    import numpy as np

    q = q_of_alpha(alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        if epsilon == 0:
            low = np.where(q > 0, 1 / (4 * q), np.nan)
            high = np.full_like(low, np.inf)
        else:
            disc = np.where(q >= epsilon, 4 * q * (q - epsilon), np.nan)
            b = 2 * q - epsilon
            low = (b - np.sqrt(disc)) / epsilon ** 2
            high = (b + np.sqrt(disc)) / epsilon ** 2
    return low, high


def admissible_region_plot(phys, path, gains_marks=None, epsilon: float = 0.0, *,
                           model=None):
    """Plot the admissible region of Proposition 2 in the ``(alpha, k_m)`` plane (PNG).

    Parameters
    ----------
    phys : PhysicalParams or ModelParams, optional
        Gives ``R`` and, through :func:`mass_enclosure`, the mass range; default the
        model's own values (the paper's when ``model`` is ``None``).
    path : str or Path
        The PNG to write (folders are created).
    gains_marks : dict of str to Gains, or Gains, optional
        Tunings to mark besides the two presets (which are always marked), e.g.
        ``{"under test": gains}``; each is drawn filled when it passes
        :func:`check_tuning` and hollow when it fails.
    epsilon : float
        Remark 3's bound, N/m (0: the region of Proposition 2).
    model : ModelFile, optional, keyword only
        As for :func:`check_tuning`.

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    The boundary is computed at the largest mass ``M_max`` (the binding case): for
    ``epsilon = 0``, ``k_m = 1/(4 alpha (R - alpha M_max))`` for ``0 < alpha < R/M_max``.
    The band between ``R/M_max`` and ``R/M_min`` shows how far the mass's variation over the
    stroke moves the limit of Remark 3.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    phys = _params(phys, model)
    epsilon = real("epsilon", epsilon, lambda e: e >= 0, ">= 0 N/m")
    enc = mass_enclosure(phys)
    R, M_lo, M_hi = float(phys.R), enc.lo, enc.hi
    marks = dict(GAIN_PRESETS)
    if isinstance(gains_marks, Gains):
        gains_marks = {"under test": gains_marks}
    for label, g in (gains_marks or {}).items():
        if not isinstance(g, Gains):
            raise ParameterError(f"gains_marks[{label!r}]", g, "a bellowpair.model.Gains")
        marks[label] = g

    fig, ax = plt.subplots(figsize=(7.5, 5.2), dpi=120)
    if R > 0:
        a_lim = R / M_hi
        alpha = np.linspace(a_lim * 1e-4, a_lim * (1 - 1e-9), 4000)
        low, high = _km_bounds(alpha, lambda a: (R - a * M_hi) * a, epsilon)
        k_vals = [g.k_m for g in marks.values()] + list(low[np.isfinite(low)])
        k_min = max(min(k_vals) / 10, 1e-4)
        finite_low = low[np.isfinite(low)]
        k_max = max(max(g.k_m for g in marks.values()) * 30,
                    (np.nanmin(finite_low) * 1e4) if finite_low.size else 10)
        top = np.minimum(high, k_max)
        ok = np.isfinite(low) & (low < top)
        ax.fill_between(alpha, np.clip(low, k_min, k_max), top, where=ok, color="tab:green",
                        alpha=0.25, linewidth=0, label="admissible (all x)")
        ax.plot(alpha[ok], low[ok], color="tab:green",
                label=("k_m = 1/(4 α (R − α M_max))" if epsilon == 0
                       else "(R − α M_max) α k_m = (1 + ε k_m)²/4"))
        if epsilon > 0:  # close the curve: the roots meet where q = epsilon
            ax.plot(np.concatenate([alpha[ok][-1:], alpha[ok][::-1], alpha[ok][:1]]),
                    np.concatenate([low[ok][-1:], high[ok][::-1], low[ok][:1]]),
                    color="tab:green")
        ax.axvline(a_lim, color="tab:red", linestyle="--",
                   label=f"α = R/M_max = {a_lim:.5g} 1/s")
        ax.axvspan(a_lim, R / M_lo, color="tab:red", alpha=0.15,
                   label=f"R/M(x) over the stroke: [{a_lim:.5g}, {R / M_lo:.5g}] 1/s")
        a_max = max(max(g.alpha for g in marks.values()) * 1.1, R / M_lo * 1.15)
    else:
        k_min, k_max, a_max = 1e-3, 1e3, max(g.alpha for g in marks.values()) * 1.5
        ax.text(0.5, 0.5, "R = 0: no admissible tuning", transform=ax.transAxes,
                ha="center", color="tab:red")
    # Presets labelled to the right of their point, other marks above-left (so a tuning under
    # test that equals a preset does not cover the preset's label).
    extra_offsets = [(-10, 10), (-10, -16), (-10, 24), (-10, -30)]
    n_extra = 0
    for label, g in marks.items():
        ok = check_tuning(g, phys, epsilon).holds
        is_test = label not in GAIN_PRESETS
        if is_test:
            offset, ha = extra_offsets[n_extra % len(extra_offsets)], "right"
            n_extra += 1
        else:
            offset, ha = (10, -3), "left"
        ax.plot([g.alpha], [g.k_m], marker="*" if is_test else "o",
                markersize=13 if is_test else 8,
                markerfacecolor=("tab:blue" if ok else "white") if not is_test
                else ("tab:orange" if ok else "white"),
                markeredgecolor="tab:orange" if is_test else "tab:blue", linestyle="none")
        ax.annotate(f"{label} (α={g.alpha:g}, k_m={g.k_m:g})" + ("" if ok else ": fails"),
                    (g.alpha, g.k_m), textcoords="offset points", xytext=offset, ha=ha,
                    fontsize=8)
    ax.set_yscale("log")
    ax.set_xlim(0, a_max)
    ax.set_ylim(k_min, k_max)
    ax.set_xlabel("α [1/s]")
    ax.set_ylabel("k_m [1]")
    eps_txt = "" if epsilon == 0 else f", ε = {epsilon:g} N/m"
    ax.set_title(f"{'Proposition 2' if epsilon == 0 else 'Remark 3'} admissible region: "
                 f"R = {R:g} N·s/m, "
                 f"M ∈ [{M_lo:.6g}, {M_hi:.6g}] kg{eps_txt}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
# 4. gains from a file


def gains_from_file(path) -> dict:
    """The ``[gains]`` table of a TOML file, as ``{name: float}`` (a subset of the gains).

    The table is read by :func:`bellowpair.model.params.gains_table`, as a rig file's
    ``control.gains`` is: some of ``k_p, k_m, k_i, alpha``, perhaps with ``preset = "..."``
    (then every gain: the preset's, changed by the table's).

    Raises
    ------
    ParameterError
        Missing or unreadable file, invalid TOML, no ``[gains]`` table, an unknown key (in
        the table or at the top level), an unknown preset, or a gain that is not a finite
        real number > 0.
    """
    path = Path(path)
    if not path.is_file():
        raise ParameterError("--gains-file", str(path), "an existing TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError("--gains-file", str(path), f"a readable UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("--gains-file", str(path), f"valid TOML ({exc})") from None
    extra = sorted(set(data) - {"gains"})
    if extra:
        raise ParameterError(f"{path}: top-level key {extra[0]!r}", data[extra[0]],
                             "only a [gains] table")
    table = data.get("gains")
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [gains]", table,
                             f"a table with some of {', '.join(GAIN_NAMES)}")
    preset, changes = gains_table(f"{path}: [gains]", table)
    return dict(_gains_dict(GAIN_PRESETS[preset]), **changes) if preset else changes
