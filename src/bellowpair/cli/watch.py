"""``bellowpair watch``, and the ``--watch`` of ``rig`` and ``rig-demo``: the live page of a
run, served in a process of its own (:mod:`bellowpair.watch`)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

__all__ = ["add_watch_arguments", "run_watch", "add_watch_option", "check_watch_options",
           "Watcher"]


def add_watch_arguments(p: argparse.ArgumentParser) -> None:
    from bellowpair.watch.page import BAND_MM, PAGE_RATE_HZ
    from bellowpair.watch.server import DEFAULT_PORT, LOOPBACK

    p.add_argument("log", metavar="LOG.csv",
                   help="a run log, being written or finished (waited for if not there yet)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"the page's port (default {DEFAULT_PORT}; 0: a free one)")
    p.add_argument("--host", default=LOOPBACK,
                   help=f"the address to bind (default {LOOPBACK}, loopback only; the page "
                        "is read-only)")
    p.add_argument("--band-mm", type=float, default=BAND_MM,
                   help="the band drawn around x*, mm (default %(default)g)")
    p.add_argument("--replay-speed", type=float, default=None,
                   help="replay the log at this many times its own pace (default: follow "
                        "it as it is written; a finished log appears whole)")
    p.add_argument("--page-rate-hz", type=float, default=PAGE_RATE_HZ,
                   help="the most rows per second of the run the page shows: a faster "
                        "loop's are thinned, each shown row with the longest period and any "
                        "overrun of those it stands for (default %(default)g; 0: every row)")


def run_watch(args) -> int:
    from bellowpair.model.errors import ParameterError
    from bellowpair.watch.server import LOOPBACK, serve

    prog = "bellowpair watch"
    try:
        if not (math.isfinite(args.band_mm) and args.band_mm > 0):
            raise ParameterError("--band-mm", args.band_mm, "a finite width > 0 mm")
        if args.replay_speed is not None and not (math.isfinite(args.replay_speed)
                                                  and args.replay_speed > 0):
            raise ParameterError("--replay-speed", args.replay_speed, "a finite factor > 0")
        if not (math.isfinite(args.page_rate_hz) and 0 <= args.page_rate_hz <= 1000):
            raise ParameterError("--page-rate-hz", args.page_rate_hz,
                                 "in [0, 1000] Hz (0: every row)")
        if args.host not in (LOOPBACK, "localhost", "::1"):
            print(f"{prog}: serving on {args.host}, not only this machine: anyone who "
                  "reaches it sees the run (read-only)", file=sys.stderr)
        serve(Path(args.log), host=args.host, port=args.port, band_mm=args.band_mm,
              replay_speed=args.replay_speed,
              page_rate_hz=args.page_rate_hz if args.page_rate_hz > 0 else None)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0


def add_watch_option(p: argparse.ArgumentParser) -> None:
    """``--watch``, ``--watch-port``, ``--watch-linger-s`` of the loop's commands."""
    p.add_argument("--watch", action="store_true",
                   help="serve the run's live page beside the loop (bellowpair watch, in "
                        "its own process: it never slows the loop)")
    p.add_argument("--watch-port", type=int, default=0,
                   help="its port (default 0: a free one; the address is printed)")
    p.add_argument("--watch-linger-s", type=float, default=5.0,
                   help="how long the page stays up after the run, s (default 5; Ctrl-C "
                        "ends it sooner)")


def check_watch_options(args) -> None:
    """Refuse, before anything moves, a ``--watch-port`` or ``--watch-linger-s`` that
    cannot work (ParameterError naming it)."""
    from bellowpair.model.errors import ParameterError

    if not getattr(args, "watch", False):
        return
    if not 0 <= args.watch_port <= 65535:
        raise ParameterError("--watch-port", args.watch_port, "in [0, 65535]")
    if not (math.isfinite(args.watch_linger_s) and 0 <= args.watch_linger_s <= 3600):
        raise ParameterError("--watch-linger-s", args.watch_linger_s, "in [0, 3600] s")


class Watcher:
    """``bellowpair watch LOG`` as a child process for the length of a ``with`` block (and
    ``linger_s`` after it, for the page to show the end): its address printed on start
    (:class:`bellowpair.watch.server.WatchProcess`)."""

    def __init__(self, log_path, *, port: int = 0, linger_s: float = 5.0, prog: str,
                 out=sys.stdout):
        from bellowpair.watch.server import WatchProcess

        self.process = WatchProcess(log_path, port=port)
        self.linger_s, self.prog, self.out = linger_s, prog, out

    def __enter__(self) -> "Watcher":
        url = self.process.start()
        print(f"{self.prog}: live page {url}", file=self.out, flush=True)
        return self

    def __exit__(self, *exc) -> bool:
        try:
            if exc[0] is None:
                time.sleep(max(0.0, self.linger_s))
        except KeyboardInterrupt:
            pass
        finally:
            self.process.stop()
        return False
