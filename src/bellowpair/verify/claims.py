"""The result of one checked claim."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["Claim", "METHODS", "SUBJECTS", "not_applicable", "NOT_APPLICABLE"]

METHODS = ("exact", "structural", "numeric-sampled", "interval")
SUBJECTS = ("printed", "shipped")
#: How the detail of a claim that means nothing for the model begins.
NOT_APPLICABLE = "not applicable: "


@dataclass
class Claim:
    """One claim and its verdict.

    Attributes
    ----------
    id : str
        Fixed identifier, e.g. ``"prop2.lyapunov_derivative"``.
    subject : str
        ``"printed"`` (the paper as printed) or ``"shipped"`` (what the project generates).
    statement : str
        What is claimed, in one sentence.
    method : str
        One of :data:`METHODS`.
    holds : bool
    detail : str
        One line: why it holds, or where and how it fails.
    residual : str, optional
        The symbolic residual of a false identity (sympy string).
    counterexample : dict, optional
        A concrete state where a false identity fails, and the residual there.
    correction : str, optional
        The smallest correction found that makes the claim hold (itself verified).
    applicable : bool
        ``False`` for a claim that means nothing for the model under test (e.g. the pair's
        proviso ``A1 != -A2`` for one actuator): reported, never dropped, with the reason in
        ``detail``; its ``holds`` is ``True`` (it cannot fail, so it never sets the exit
        status).  See :func:`not_applicable`.
    """

    id: str
    subject: str
    statement: str
    method: str
    holds: bool
    detail: str
    residual: str | None = None
    counterexample: dict | None = None
    correction: str | None = None
    applicable: bool = True

    def __post_init__(self):
        if self.subject not in SUBJECTS:
            raise ValueError(f"subject = {self.subject!r}: expected one of {SUBJECTS}")
        if self.method not in METHODS:
            raise ValueError(f"method = {self.method!r}: expected one of {METHODS}")
        self.holds = bool(self.holds)
        self.applicable = bool(self.applicable)
        if not self.applicable and not self.holds:
            raise ValueError(f"{self.id}: a claim that is not applicable cannot fail")

    @property
    def verdict(self) -> str:
        """``"yes"``, ``"NO"`` or ``"n/a"`` (the table's column)."""
        if not self.applicable:
            return "n/a"
        return "yes" if self.holds else "NO"

    @property
    def fails(self) -> bool:
        """Applicable and does not hold."""
        return self.applicable and not self.holds

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


def not_applicable(cid: str, subject: str, statement: str, method: str, reason: str) -> Claim:
    """The verdict of a claim that means nothing for the model under test: ``holds`` (it
    cannot fail), ``applicable = False``, ``detail = "not applicable: " + reason``."""
    return Claim(cid, subject, statement, method, True, NOT_APPLICABLE + reason,
                 applicable=False)
