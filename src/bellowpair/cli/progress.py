"""Progress on long commands: a tqdm bar on the terminal, nothing when the output is not
one (logs and CI stay clean).  One helper for every command (sweep, experiments,
calibrate, excite, identify, bench)."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


class Progress:
    """A progress bar on stderr when stderr is a terminal; silent otherwise.

    ``progress(done, total)`` sets the bar to ``done`` of ``total`` (absolute counts, so a
    caller that reports the same count twice moves nothing); :meth:`write` prints a line
    above the bar (on stdout without a terminal, as the commands always did).

    Parameters
    ----------
    label : str
        The bar's name.
    unit : str
        What is counted (``"run"``, ``"chunk"``, ``"s"``).
    stream : file, optional
        Where the bar goes (default ``sys.stderr``).
    """

    def __init__(self, label: str, unit: str = "it", *, stream=None):
        self.label, self.unit = label, unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = None
        self._drawn = -1.0  # monotonic time of the last redraw

    def __call__(self, done: float, total: float | None = None) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=0, desc=self.label, unit=self.unit,
                            file=self.stream, leave=True, dynamic_ncols=True)
        if total is not None and self.bar.total != total:
            self.bar.total = total
        self.bar.n = done
        now = time.monotonic()  # at most ten redraws a second (a loop calls every cycle)
        if now - self._drawn >= 0.1 or (total is not None and done >= total):
            self._drawn = now
            self.bar.refresh()

    def write(self, line: str) -> None:
        """A line of the command's output, above the bar."""
        if self.bar is not None:
            self.bar.write(line, file=sys.stdout)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> "Progress":
        self._redirect = self._stand_in = None
        if self.enabled:  # log lines above the bar, not through it
            import logging

            from tqdm.contrib.logging import logging_redirect_tqdm

            if not logging.root.handlers:  # logging's last resort, made redirectable
                self._stand_in = logging.StreamHandler(sys.stderr)
                self._stand_in.setLevel(logging.WARNING)
                logging.root.addHandler(self._stand_in)
            self._redirect = logging_redirect_tqdm()
            self._redirect.__enter__()
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        if getattr(self, "_redirect", None) is not None:
            self._redirect.__exit__(*exc)
            self._redirect = None
        if getattr(self, "_stand_in", None) is not None:
            import logging

            logging.root.removeHandler(self._stand_in)
            self._stand_in = None
        return False
