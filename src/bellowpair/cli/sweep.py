"""``bellowpair sweep`` and ``bellowpair sweep-report``: arguments and command code."""

from __future__ import annotations

import sys
from pathlib import Path

from .progress import Progress


def add_sweep_arguments(p) -> None:
    p.add_argument("spec", metavar="SPEC.toml", help="the sweep spec (docs/sweep.md)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="a distributed scheduler, e.g. tcp://10.0.0.5:8786 (default: "
                        "embedded, processes of this machine, no server)")
    p.add_argument("--workers", metavar="N", type=int, default=None,
                   help="processes of the embedded engine (default: the machine's cores; "
                        "not with --scheduler)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="the results' folder: sweep.json and points/chunk-*.parquet "
                        "(default build/sweeps/SPEC-NAME); the same spec into the same "
                        "folder resumes, skipping finished chunks")


def add_report_arguments(p) -> None:
    p.add_argument("dir", metavar="DIR", help="a sweep's results folder (bellowpair sweep "
                                              "--out)")
    p.add_argument("--axes", metavar="X,Y", default=None,
                   help="the two axes of the settling map (default: the spec's first two "
                        "numeric axes)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="where the figures and summary.md go (default DIR/report)")


def run_sweep_cli(args) -> int:
    """Run ``bellowpair sweep``: exit 0 when every point is in the folder, 130 on Ctrl-C
    (the finished chunks are kept), 2 on bad input."""
    from bellowpair.model.errors import ParameterError
    from bellowpair.sweep.engine import run_sweep
    from bellowpair.sweep.spec import load_spec

    prog = "bellowpair sweep"
    try:
        spec = load_spec(args.spec)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("build/sweeps") / Path(args.spec).stem
    progress = Progress("sweep", "chunk")
    try:
        run = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers,
                        progress=progress)
    except ParameterError as exc:
        progress.close()
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        progress.close()
        done = len(list((out / "points").glob("chunk-*.parquet")))
        print(f"{prog}: interrupted: {done} of {spec.n_chunks} chunks are in {out}; run the "
              "same command again to resume", file=sys.stderr)
        return 130
    progress.close()
    print(f"sweep: {spec.points} points ({spec.run}, {spec.sampling}, axes "
          f"{', '.join(spec.axis_names)}) in {spec.n_chunks} chunks of {spec.chunk_size}; "
          f"{run.ran} chunks run now, {run.skipped} already done; {run.seconds:.1f} s on "
          f"{run.engine} ({run.points_per_s:.0f} points/s); results in {out}")
    return 0


def run_report_cli(args) -> int:
    """Run ``bellowpair sweep-report``."""
    from bellowpair.model.errors import ParameterError
    from bellowpair.sweep.report import write_report

    prog = "bellowpair sweep-report"
    axes = None
    if args.axes is not None:
        axes = tuple(a.strip() for a in args.axes.split(","))
    try:
        written = write_report(args.dir, out_dir=args.out, axes=axes)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
