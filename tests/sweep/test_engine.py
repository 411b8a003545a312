"""sweep.engine: the same points on the embedded engine and on a real distributed cluster of
worker processes on loopback; a worker killed mid-sweep; resumption; another spec's folder
refused."""

import json
import os
import signal
import threading

import numpy as np
import pytest

from bellowpair.model.errors import ParameterError
from bellowpair.sweep.engine import SPEC_FILE, chunk_path, read_results, run_sweep
from bellowpair.sweep.spec import load_spec

pytestmark = [pytest.mark.slow, pytest.mark.subprocess]  # worker processes

SPEC = ('[sweep]\nsampling = "random"\npoints = {points}\nseed = 7\nduration_s = 10.0\n'
        'chunk_size = {chunk}\n[axes]\nk_p = [0.5, 8.0]\nalpha = [2.0, 25.0]\n'
        'R_factor = [0.8, 1.2]\nforce = ["F1", "F2"]\n')


def _spec(tmp_path, points=60, chunk=6, name="spec.toml"):
    path = tmp_path / name
    path.write_text(SPEC.format(points=points, chunk=chunk))
    return load_spec(path)


def _columns(table) -> dict:
    return {name: table.column(name).to_pylist() for name in table.column_names}


def _same(a, b) -> None:
    """Equal tables, NaN equal to NaN."""
    ca, cb = _columns(a), _columns(b)
    assert list(ca) == list(cb)
    for name in ca:
        x, y = ca[name], cb[name]
        if x and isinstance(x[0], float):
            assert np.array_equal(np.array(x), np.array(y), equal_nan=True), name
        else:
            assert x == y, name


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("embedded")
    spec = _spec(tmp)
    run = run_sweep(spec, tmp / "out", workers=2)
    return spec, run, read_results(tmp / "out")


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=50) as c:
        yield c


def test_the_embedded_engine_writes_every_point_once(embedded):
    spec, run, table = embedded
    assert run.ran == spec.n_chunks == 10 and run.skipped == 0 and run.ran_points == 60
    assert table.column("point").to_pylist() == list(range(60))
    assert set(table.column_names) >= {"k_p", "alpha", "R_factor", "force", "settled",
                                       "settling_s", "final_error_m", "verified",
                                       "peak_pressure_1_pa", "model_hash"}
    assert table.schema.metadata[b"bellowpair.sweep.spec_sha256"] == spec.sha256.encode()
    record = json.loads((run.out_dir / SPEC_FILE).read_text())
    assert record["spec_sha256"] == spec.sha256 and record["chunks"] == 10
    settled = table.column("settled").to_pylist()
    assert 0 < sum(settled) < 60  # the axes span settling and failing tunings


def test_each_chunk_records_its_workers_memory(embedded):
    from bellowpair.sweep.engine import read_worker_memory

    spec, run, _table = embedded
    memory = read_worker_memory(run.out_dir)
    assert 1 <= len(memory) <= 2 and os.getpid() not in memory  # the workers' processes
    chunks = sorted(c for rows in memory.values() for c, _rss in rows)
    assert chunks == list(range(spec.n_chunks))
    for rows in memory.values():
        rss = [r for _c, r in rows]
        assert all(50e6 < r < 4e9 for r in rss)  # a Python with NumPy and the extension
        assert max(rss) - rss[0] < 64e6  # flat over its chunks (make bench: over 100,000)


def test_a_distributed_cluster_gives_the_same_rows(embedded, cluster, tmp_path):
    spec, _run, table = embedded
    run = run_sweep(_spec(tmp_path), tmp_path / "out", scheduler=cluster.scheduler_address)
    assert run.ran == 10 and run.engine == cluster.scheduler_address
    _same(read_results(tmp_path / "out"), table)


def test_a_worker_killed_mid_sweep_loses_and_duplicates_nothing(embedded, cluster, tmp_path):
    from distributed import Client

    spec, _run, table = embedded
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
    killed = []

    def progress(done, total):
        if done >= 2 and not killed:  # two chunks written: kill one worker (SIGKILL)
            victim = sorted(pids.values())[0]
            killed.append(victim)
            os.kill(victim, signal.SIGKILL)

    run = run_sweep(_spec(tmp_path), tmp_path / "out", scheduler=cluster.scheduler_address,
                    progress=progress)
    assert killed and run.ran == 10
    got = read_results(tmp_path / "out")
    assert got.column("point").to_pylist() == list(range(60))  # none lost, none twice
    _same(got, table)


def test_a_sweep_resumes_where_it_stopped(embedded, tmp_path):
    spec, _run, table = embedded
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    first = run_sweep(spec, out, workers=1)
    assert first.ran == 10
    for c in (3, 8):  # as if it had been stopped before these
        chunk_path(out, c).unlink()
    again = run_sweep(spec, out, workers=1)
    assert (again.ran, again.skipped) == (2, 8)
    _same(read_results(out), table)
    done = run_sweep(spec, out, workers=1)
    assert (done.ran, done.skipped) == (0, 10)


def test_another_specs_folder_is_refused(embedded, tmp_path):
    spec, run, _table = embedded
    other = _spec(tmp_path, points=61, name="other.toml")
    with pytest.raises(ParameterError, match=r"sweep --out = .*another spec: .*spec.toml"):
        run_sweep(other, run.out_dir, workers=1)
    with pytest.raises(ParameterError, match=r"sweep --workers = 1 .*no --workers with "
                                             r"--scheduler"):
        run_sweep(spec, tmp_path / "x", scheduler="tcp://127.0.0.1:1", workers=1)


def test_an_unreachable_scheduler_is_one_line(tmp_path):
    with pytest.raises(ParameterError, match=r"sweep --scheduler = 'tcp://127.0.0.1:9' .*a "
                                             r"reachable distributed scheduler"):
        run_sweep(_spec(tmp_path), tmp_path / "out", scheduler="tcp://127.0.0.1:9")


@pytest.mark.realtime
def test_ctrl_c_keeps_the_finished_chunks_and_the_same_command_resumes(tmp_path):
    """The console script, interrupted (SIGINT) once some chunks are written: exit 130,
    one line saying how many are in the folder; run again, it skips them and completes."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    exe = Path(sys.executable).with_name("bellowpair")
    spec = _spec(tmp_path, points=200, chunk=5)
    out = tmp_path / "out"
    cmd = [str(exe), "sweep", str(spec.source), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((out / "points").glob("chunk-*.parquet"))) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted:" in lines[0] and "of 40 chunks" in lines[0]
    kept = len(list((out / "points").glob("chunk-*.parquet")))
    assert 3 <= kept < 40 and f"{kept} of 40" in lines[0]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{40 - kept} chunks run now, {kept} already done" in again.stdout
    assert read_results(out).column("point").to_pylist() == list(range(200))


def test_a_chunk_of_another_spec_in_the_folder_is_refused(embedded, tmp_path):
    import shutil

    spec, run, _table = embedded
    other = _spec(tmp_path, points=12, chunk=6, name="other.toml")
    run_sweep(other, tmp_path / "other", workers=1)
    mixed = tmp_path / "mixed"
    shutil.copytree(run.out_dir, mixed)
    shutil.copy(chunk_path(tmp_path / "other", 1), chunk_path(mixed, 1))
    with pytest.raises(ParameterError, match=r"chunk-000001.parquet' .*a chunk of the "
                                             r"folder's spec"):
        read_results(mixed)


def test_the_hash_does_not_depend_on_where_the_spec_lies(tmp_path):
    a = _spec(tmp_path)
    (tmp_path / "elsewhere").mkdir()
    b = _spec(tmp_path / "elsewhere")
    assert a.source != b.source and a.sha256 == b.sha256
