"""The result of one checked claim."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["Claim", "METHODS", "SUBJECTS"]

METHODS = ("exact", "structural", "numeric-sampled", "interval")
SUBJECTS = ("printed", "shipped")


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

    def __post_init__(self):
        if self.subject not in SUBJECTS:
            raise ValueError(f"subject = {self.subject!r}: expected one of {SUBJECTS}")
        if self.method not in METHODS:
            raise ValueError(f"method = {self.method!r}: expected one of {METHODS}")
        self.holds = bool(self.holds)

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}
