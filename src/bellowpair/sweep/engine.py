"""Running a sweep on Dask, into a resumable Parquet dataset.

The points go in chunks (``chunk_size`` points a task, :func:`~.points.run_chunk`); each
worker process builds or loads the compiled model once and keeps it for its chunks.  Two
ways to run:

- **embedded** (the default, no server): Dask's local scheduler on a pool of ``workers``
  processes of this machine (``scheduler="processes"``, one pool for the whole sweep);
- **a ``distributed`` scheduler** (``scheduler="tcp://HOST:PORT"``): a
  :class:`distributed.Client` submits the chunks to that cluster's workers.  A worker that
  dies mid-chunk has its chunk run again elsewhere (the scheduler's own recovery); the
  chunk's rows still arrive here once.

Each finished chunk is written at once, atomically, as ``OUT/points/chunk-NNNNNN.parquet``
(``files.write_atomic``: a temporary file, fsync, rename): by the embedded engine's worker
process that ran it (they share this machine's folder; only the chunk's index comes back),
or, from a cluster, here by this process, from the rows its worker returned (the chunks are
submitted at most :data:`IN_FLIGHT` per worker thread ahead, so few are held at once).  ``OUT/sweep.json`` records the spec (sorted JSON with its hash) and is written
first.  Re-running the same spec into the same folder skips every chunk whose file exists
(resumable after a crash or Ctrl-C, with nothing lost or written twice); another spec's
folder is refused.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from bellowpair.files import write_atomic
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer

from .points import result_columns, run_chunk, warm_start

__all__ = ["run_sweep", "read_results", "read_worker_memory", "worker_memory", "SweepRun",
           "IN_FLIGHT", "chunk_path", "SPEC_FILE", "POINTS_DIR", "default_workers"]

SPEC_FILE = "sweep.json"
POINTS_DIR = "points"
#: Chunks submitted ahead per worker thread (enough to keep it busy, few to hold).
IN_FLIGHT = 2


def default_workers() -> int:
    """The embedded engine's processes by default: the machine's cores."""
    return max(1, os.cpu_count() or 1)


@dataclass
class SweepRun:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out_dir : Path
    points, chunks : int
        The spec's.
    skipped : int
        Chunks already in the folder (not run again).
    ran : int
        Chunks run now.
    ran_points : int
        Their points.
    seconds : float
        Wall time of this call [s].
    engine : str
        ``"embedded (N processes)"`` or the scheduler's address.
    """

    out_dir: Path
    points: int
    chunks: int
    skipped: int
    ran: int
    ran_points: int
    seconds: float
    engine: str

    @property
    def points_per_s(self) -> float:
        """The points run now per second of this call."""
        return self.ran_points / self.seconds if self.seconds > 0 else float("inf")


def chunk_path(out_dir, chunk: int) -> Path:
    return Path(out_dir) / POINTS_DIR / f"chunk-{chunk:06d}.parquet"


def _schema(spec, n_actuators: int):
    import pyarrow as pa

    fields = [pa.field(a.name, pa.float64() if a.numeric else pa.string()) for a in spec.axes]
    kinds = {"point": pa.int64(), "chunk": pa.int64(), "settled": pa.bool_(),
             "left_envelope": pa.bool_(), "stalled": pa.bool_(), "verified": pa.bool_(),
             "verified_sampled": pa.bool_(), "error": pa.string(), "model_hash": pa.string()}
    for name in result_columns(n_actuators):
        fields.append(pa.field(name, kinds.get(name, pa.float64())))
    return pa.schema(fields, metadata={"bellowpair.sweep.spec_sha256": spec.sha256})


_CHUNKS_RUN = [0]  # the chunks this process has measured (worker_memory's ``order``)


def worker_memory() -> dict:
    """This process's id, resident memory [bytes] (``/proc/self/statm``; elsewhere the
    peak, ``ru_maxrss``) and ``order``, how many chunks it measured before this one:
    recorded with every chunk, to see that a worker's memory stays flat over a sweep.
    (Measured with pyarrow's Parquet writer loaded, which writes the chunk right after:
    45 MB that would otherwise land between a worker's first and second readings.)"""
    import pyarrow.parquet  # noqa: F401

    _CHUNKS_RUN[0] += 1
    try:
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"pid": os.getpid(), "rss_bytes": rss, "order": _CHUNKS_RUN[0] - 1}


def _write_chunk(out_dir, spec, chunk: int, rows: dict, worker: dict) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = _schema(spec, spec.model.n_actuators)
    meta = dict(schema.metadata)
    meta[b"bellowpair.sweep.worker_pid"] = str(worker["pid"]).encode()
    meta[b"bellowpair.sweep.worker_rss_bytes"] = str(worker["rss_bytes"]).encode()
    meta[b"bellowpair.sweep.worker_order"] = str(worker.get("order", -1)).encode()
    schema = schema.with_metadata(meta)
    table = pa.Table.from_pydict(rows, schema=schema)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return write_atomic(chunk_path(out_dir, chunk), sink.getvalue().to_pybytes())


def _prepare(spec, out_dir: Path) -> list:
    """Check or write ``OUT/sweep.json``; the chunks still to run."""
    record = {"spec": spec.as_dict(), "spec_sha256": spec.sha256, "source": str(spec.source),
              "chunks": spec.n_chunks, "columns": list(spec.axis_names)
              + list(result_columns(spec.model.n_actuators))}
    path = out_dir / SPEC_FILE
    if out_dir.exists() and not out_dir.is_dir():
        raise ParameterError("sweep --out", str(out_dir), "a folder (or a path that does not "
                             "exist)")
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ParameterError("sweep --out", str(out_dir), f"a sweep folder with a "
                                 f"readable {SPEC_FILE} ({exc})") from None
        if old.get("spec_sha256") != spec.sha256:
            raise ParameterError("sweep --out", str(out_dir),
                                 f"a new folder, or this spec's (it holds the results of "
                                 f"another spec: {old.get('source')}, sha256 "
                                 f"{str(old.get('spec_sha256'))[:12]}, not "
                                 f"{spec.sha256[:12]})")
    elif (out_dir / POINTS_DIR).exists() and any((out_dir / POINTS_DIR).iterdir()):
        raise ParameterError("sweep --out", str(out_dir), f"a sweep folder with its "
                             f"{SPEC_FILE} (it has chunks but no record of their spec)")
    else:
        write_atomic(path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return [c for c in range(spec.n_chunks) if not chunk_path(out_dir, c).exists()]


def _chunk_task(spec, chunk: int, warm: dict) -> tuple:
    rows = run_chunk(spec, chunk, warm)
    return chunk, rows, worker_memory()


def run_sweep(spec, out_dir, *, scheduler: str | None = None, workers: int | None = None,
              progress=None) -> SweepRun:
    """Run every chunk of ``spec`` not yet in ``out_dir`` (module docstring).

    Parameters
    ----------
    spec : SweepSpec
    out_dir : str or Path
    scheduler : str, optional
        A ``distributed`` scheduler's address (``tcp://HOST:PORT``); default: embedded.
    workers : int, optional
        The embedded engine's processes (default :func:`default_workers`); not with
        ``scheduler`` (the cluster has its own).
    progress : callable, optional
        ``progress(done, total)`` after each chunk is written (chunks, skipped ones
        included in ``done``).

    Raises
    ------
    ParameterError
        A folder of another spec, bad options, an unreachable scheduler.
    """
    out_dir = Path(out_dir)
    if scheduler is not None and workers is not None:
        raise ParameterError("sweep --workers", workers, "no --workers with --scheduler "
                             "(the cluster's workers run the sweep)")
    if workers is not None:
        workers = integer("sweep --workers", workers, lambda v: 1 <= v <= 512,
                          "an integer in [1, 512]")
    began = time.perf_counter()
    todo = _prepare(spec, out_dir)
    total = spec.n_chunks
    skipped = total - len(todo)
    done = skipped
    say = progress or (lambda d, t: None)
    say(done, total)

    def finished(chunk, rows=None, worker=None):
        nonlocal done
        if rows is not None:  # a remote worker's rows: written here
            _write_chunk(out_dir, spec, chunk, rows, worker)
        done += 1
        say(done, total)

    if scheduler is None:
        n = workers or default_workers()
        engine = f"embedded ({n} process{'es' if n > 1 else ''})"
        if todo:
            _run_embedded(spec, todo, n, out_dir, finished)
    else:
        engine = scheduler
        if todo:
            _run_distributed(spec, todo, scheduler, finished)
    ran_points = sum(min(spec.chunk_size, spec.points - c * spec.chunk_size) for c in todo)
    return SweepRun(out_dir=out_dir, points=spec.points, chunks=total, skipped=skipped,
                    ran=len(todo), ran_points=ran_points, seconds=time.perf_counter() - began,
                    engine=engine)


def _write_task(spec, chunk: int, out_dir: str, warm: dict) -> int:
    """An embedded task: run chunk ``chunk`` and write it (the workers are processes of
    this machine and share its folder); the chunk's index comes back, not its rows."""
    rows = run_chunk(spec, chunk, warm)
    _write_chunk(Path(out_dir), spec, chunk, rows, worker_memory())
    return chunk


def _run_embedded(spec, todo: list, n: int, out_dir: Path, finished) -> None:
    """Dask's local scheduler on one pool of ``n`` processes: every chunk a task that writes
    its own file; the scheduler's ``posttask`` callback (in this process) counts them."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import dask
    from dask.callbacks import Callback

    class _Written(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if isinstance(result, int) and not isinstance(result, bool):
                finished(result)

    context = multiprocessing.get_context("spawn")  # no fork of a threaded parent
    pool = ProcessPoolExecutor(max_workers=n, mp_context=context)
    try:
        warm = warm_start(spec)
        tasks = [dask.delayed(_write_task, pure=True)(spec, c, str(out_dir), warm)
                 for c in todo]
        with _Written():
            dask.compute(*tasks, scheduler="processes", pool=pool, optimize_graph=False)
    finally:
        # Ctrl-C or an error: the chunks not started are dropped, not waited for (the
        # finished ones are written already).
        pool.shutdown(wait=True, cancel_futures=True)


def _run_distributed(spec, todo: list, address: str, finished) -> None:
    """Submit the chunks to a ``distributed`` scheduler, at most :data:`IN_FLIGHT` per
    worker thread ahead, and write each as it completes."""
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout="5s")
    except (OSError, TimeoutError) as exc:
        raise ParameterError("sweep --scheduler", address, f"a reachable distributed "
                             f"scheduler, e.g. tcp://127.0.0.1:8786 ({exc})") from None
    with client:
        threads = max(1, sum(client.nthreads().values()))
        ahead = IN_FLIGHT * threads
        pending = list(todo)
        key = spec.sha256[:12]
        spec_future = client.scatter(spec, broadcast=True)
        # One object (a dict given to scatter alone would be scattered value by value).
        warm_future = client.scatter([warm_start(spec)], broadcast=True)[0]

        def submit(chunk):
            return client.submit(_chunk_task, spec_future, chunk, warm_future,
                                 key=f"bp-{key}-{chunk}", pure=False, retries=2)

        queue = as_completed([submit(pending.pop(0)) for _ in range(min(ahead, len(pending)))])
        for future in queue:
            chunk, rows, worker = future.result()
            future.release()
            finished(chunk, rows, worker)
            if pending:
                queue.add(submit(pending.pop(0)))


def read_worker_memory(out_dir) -> dict:
    """``{pid: [(chunk, rss_bytes), ...]}`` in the order each worker ran its chunks: its
    resident memory after each (the chunks' metadata, :func:`worker_memory`)."""
    import pyarrow.parquet as pq

    out: dict = {}
    for f in sorted((Path(out_dir) / POINTS_DIR).glob("chunk-*.parquet")):
        meta = pq.read_schema(f).metadata or {}
        pid = int(meta[b"bellowpair.sweep.worker_pid"])
        chunk = int(f.stem.split("-")[1])
        rss = int(meta[b"bellowpair.sweep.worker_rss_bytes"])
        order = int(meta.get(b"bellowpair.sweep.worker_order", b"-1"))
        out.setdefault(pid, []).append((order, chunk, rss))
    return {pid: [(chunk, rss) for _o, chunk, rss in sorted(rows)]
            for pid, rows in out.items()}


def read_results(out_dir):
    """The sweep folder's rows as one :class:`pyarrow.Table`, sorted by ``point`` (the
    chunks written so far: a folder being written, or stopped, has fewer than its spec's).

    Raises
    ------
    ParameterError
        No chunk, or a chunk of another spec than the folder's ``sweep.json``.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    folder = Path(out_dir) / POINTS_DIR
    files = sorted(folder.glob("chunk-*.parquet")) if folder.is_dir() else []
    if not files:
        raise ParameterError("sweep folder", str(out_dir), f"a folder with {POINTS_DIR}/"
                             "chunk-*.parquet (bellowpair sweep --out)")
    try:
        expected = json.loads((Path(out_dir) / SPEC_FILE).read_text())["spec_sha256"]
    except (OSError, ValueError, KeyError) as exc:
        raise ParameterError("sweep folder", str(out_dir), f"a sweep folder with a readable "
                             f"{SPEC_FILE} ({exc})") from None
    tables = []
    for f in files:
        table = pq.read_table(f)
        meta = table.schema.metadata or {}
        found = meta.get(b"bellowpair.sweep.spec_sha256", b"").decode()
        if found != expected:
            raise ParameterError("sweep folder", str(f), f"a chunk of the folder's spec "
                                 f"(sha256 {expected[:12]}; this one's is "
                                 f"{found[:12] or 'missing'})")
        tables.append(table)
    table = pa.concat_tables(tables)
    return table.take(pc.sort_indices(table, sort_keys=[("point", "ascending")]))
