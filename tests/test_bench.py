"""bench: the benchmarks' structure, in a smoke run of a few seconds, never the benchmark
itself (``make bench`` is never part of ``make test``).  The smoke run calls the command in
process with ``--quick`` sizes and its host-loop runs cut to half a second of control each
(one sweep rate after the paper's), and checks what it writes and prints.
No assertion on timing (that is for ``make bench`` to report, never for a test to judge): the
host loop's figures are checked for structure and consistency only (p50 <= p99, the sweep's
verdicts follow from its overrun counts, the link limit from its byte counts)."""

import contextlib
import io
import json

import pytest

from bellowpair import bench
from bellowpair.bench import (HARNESS_C, MAX_OVERRUN_FRACTION, PAPER_RATE_HZ,
                              serial_link_limit)
from bellowpair.firmware_host.protocol import (BAUDRATE, FrameError, LegacyAsciiProtocol,
                                               StepReply)
from bellowpair.model.errors import ParameterError

#: Seconds of control per host-loop run in the smoke run (the command's --quick: 3 s and 1.5 s).
CONTROL_S = 0.5
SWEEP_RATES_HZ = (400.0,)
#: The sweep benchmark's points in the smoke run: the scaling runs', the large run's.
SWEEP_POINTS = (1200, 2400)


@pytest.fixture(scope="module")
def quick_bench(tmp_path_factory, repo):
    """``bellowpair bench --quick`` in process (the console script's ``main``), its host-loop
    runs shortened: ``(the JSON it wrote, what it printed)``."""
    from bellowpair.cli import main

    real_run = bench._host_loop_run
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bench, "_host_loop_run",
                   lambda rate_hz, control_s, workdir, variant, **kw:
                   real_run(rate_hz, min(control_s, CONTROL_S), workdir, variant, **kw))
        mp.setattr(bench, "QUICK_SWEEP_RATES_HZ", SWEEP_RATES_HZ)
        mp.setattr(bench, "SWEEP_BENCH_POINTS", {True: SWEEP_POINTS})
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            status = main(["bench", "--quick", "--repo", str(repo), "--out", str(out),
                           "--model", str(repo / "model" / "examples" / "cylinders.toml")])
    assert status == 0
    return json.loads(out.read_text()), printed.getvalue()


@pytest.mark.realtime    # the host loop on the pty emulator
@pytest.mark.subprocess  # the raw-C floor is compiled, `bellowpair generate` timed
def test_bench_quick_writes_every_figure(quick_bench):
    doc, stdout = quick_bench
    step = doc["controller_step"]
    for key in ("extension_ns", "casadi_ns", "python_ns", "raw_c_ns"):
        assert step[key] > 0
    assert set(step["detail"]) == {"extension", "casadi", "python", "raw_c"}
    for s in step["detail"].values():
        assert 0 < s["p10"] <= s["median"] <= s["p90"] and s["n_repeats"] == 3
    assert step["casadi_over_extension"] == pytest.approx(step["casadi_ns"] / step["extension_ns"])
    laws = step["laws"]
    assert set(laws) == {"shipped", "matching", "printed", "cocontraction", "floor"}
    for law, row in laws.items():
        assert row["ns"] > 0
        assert row["over_shipped"] == pytest.approx(row["ns"] / step["extension_ns"])
    assert laws["cocontraction"]["inputs"] == {"P_c": 1000.0, "k_c": 1.0}
    assert "controller step, law floor: extension" in stdout
    assert doc["toolchain"]["generate_s"] > 0
    assert {"cpu", "cores", "python", "casadi", "numpy", "compiler"} <= set(doc["machine"])
    assert doc["quick"] is True
    sim = doc["simulation"]
    assert sim["fast_s"] > 0 and sim["baseline_s"] > 0 and sim["speedup"] > 0
    # The two paths integrate the same closed loop at the same tolerances.
    assert sim["final_state_diff_max_over_atol"] < 1e3, sim["final_state_diff"]
    batch = doc["batch"]
    assert batch["n"] == 100 and batch["mismatch"] is False
    assert batch["settled_fraction"] == 1.0 and batch["worst_final_error_m"] < 1e-6
    assert batch["mismatch_study"]["mismatch"] is True
    sw = doc["sweep"]
    assert (sw["points"], sw["large_points"]) == SWEEP_POINTS
    assert sw["scaling_2_over_1"] == pytest.approx(sw["one_worker_s"] / sw["two_workers_s"])
    assert sw["one_worker_s"] == min(sw["runs_s"]["1a"], sw["runs_s"]["1b"])
    assert sw["overhead_over_threads"] == pytest.approx(
        sw["one_worker_s"] / sw["threads_one_thread_s"] - 1)
    assert sw["large_points_per_s"] == pytest.approx(2400 / sw["large_s"], rel=1e-6)
    assert 1 <= len(sw["large_workers"]) <= 2
    assert sum(w["chunks"] for w in sw["large_workers"]) == 12  # 2400 points, 200 a chunk
    assert all(0 < w["first_rss_mb"] <= w["max_rss_mb"] for w in sw["large_workers"])
    assert "sweep: 2400 points, 2 embedded workers" in stdout
    assert "not_measured" not in doc
    assert "controller step: raw generated C" in stdout
    _check_host_loop(doc["host_loop"], doc["controller_step"]["extension_ns"])
    assert f"host loop at {PAPER_RATE_HZ:g} Hz: compute per control cycle" in stdout
    assert "serial link limit: 6 + 23 bytes at 115200 baud" in stdout  # S2526, -32768
    assert "highest rate with < 1% overruns" in stdout
    assert "one pump's exchange, host / modelled rig / emulator" in stdout
    assert ("the live page's CPU, holding 100 / 3000 rows" in stdout) == (
        doc["host_loop"]["page_by_rows"]["measured"])
    # The quick run tries the paper's rate, then each sweep rate (no bisection).
    assert [r["rate_hz"] for r in doc["host_loop"]["sweep"]] == [PAPER_RATE_HZ, *SWEEP_RATES_HZ]
    assert stdout.splitlines()[-1].startswith("wrote ")
    models = doc["models"]
    assert [(r["model"], r["n_actuators"], r["extension"]) for r in models["per_model"]] == [
        ("N=1 single_piston", 1, "built on demand"), ("N=2 paper_bellows", 2, "installed"),
        ("N=3 three_on_one_axis", 3, "built on demand"),
        ("--model cylinders.toml", 2, "built on demand")]
    for r in models["per_model"]:
        assert r["generate_s"] > 0 and r["controller_ns"] > 0 and r["verify_s"] is None
    assert models["on_demand_over_installed"] == pytest.approx(
        models["on_demand_controller_ns"] / models["installed_controller_ns"])
    assert "model N=3 three_on_one_axis: bellowpair generate --model" in stdout
    assert "controller step: a model built on demand" in stdout


def _check_host_loop(hl, extension_ns):
    """Structure and consistency of bench.json's ``host_loop`` (never its timing)."""
    assert {"compute_p50_s", "compute_p99_s", "max_rate_hz", "link_limit_hz"} <= set(hl)
    assert 0 < hl["compute_p50_s"] <= hl["compute_p99_s"]
    paper = hl["paper_rate"]
    assert paper["rate_hz"] == PAPER_RATE_HZ and paper["status"] == "completed"
    # CONTROL_S of control at 20.84 Hz, every cycle logged.
    assert paper["control_cycles"] == pytest.approx(CONTROL_S * PAPER_RATE_HZ, abs=2)
    assert (hl["compute_p50_s"], hl["compute_p99_s"]) == (paper["compute_p50_s"],
                                                          paper["compute_p99_s"])
    for part in ("compute", "io", "log_write"):
        q = paper["parts"][part]
        assert 0 < q["p50_s"] <= q["p99_s"] <= q["max_s"]
        # A cycle's span (position read to log written) holds all of its parts.
        assert q["p50_s"] <= paper["busy"]["p50_s"]
    assert hl["dominant"] in ("compute", "io", "log_write", "other")
    assert hl["dominant"] == paper["dominant"]
    period = 1 / PAPER_RATE_HZ
    assert hl["compute_p99_over_paper_period"] == pytest.approx(hl["compute_p99_s"] / period)
    assert hl["compute_p50_over_controller_step"] == pytest.approx(
        hl["compute_p50_s"] / (extension_ns * 1e-9))
    # The sweep: ascending, the paper's rate first, each verdict from its own counts.
    rates = [r["rate_hz"] for r in hl["sweep"]]
    assert rates == sorted(rates) and rates[0] == PAPER_RATE_HZ and len(rates) >= 2
    for r in hl["sweep"]:
        assert r["control_cycles"] > 0
        assert r["overrun_fraction"] == r["control_overruns"] / r["control_cycles"]
        assert 0 <= r["overrun_fraction"] <= 1
        assert r["sustained"] == (r["status"] == "completed"
                                  and r["overrun_fraction"] < MAX_OVERRUN_FRACTION)
        assert r["compute_p50_s"] <= r["compute_p99_s"]
    sustained = [r["rate_hz"] for r in hl["sweep"] if r["sustained"]]
    if sustained:
        assert hl["max_rate_hz"] == max(sustained) and hl["max_rate_hz"] > 0
        assert hl["max_rate_over_paper_rate"] == pytest.approx(
            hl["max_rate_hz"] / PAPER_RATE_HZ)
    else:  # a loaded machine: even the paper's rate overran in the short --quick run
        assert hl["max_rate_hz"] is None and hl["max_rate_over_paper_rate"] is None
    if hl["first_rate_not_sustained_hz"] is not None:
        assert hl["first_rate_not_sustained_hz"] > (hl["max_rate_hz"] or 0)
        assert hl["first_rate_not_sustained_hz"] in rates
    # The link limit is the emulated rig's (max_steps 2526, earlier firmware).
    assert hl["variant"] == "earlier"
    assert hl["link"] == serial_link_limit(2526, step_width=4)
    assert hl["link_limit_hz"] == hl["link"]["link_limit_hz"] > 0
    # A typical exchange is no longer than the worst case, so no slower on the wire.
    assert 0 < hl["typical_exchange_bytes"] <= (hl["link"]["request_bytes"]
                                                + hl["link"]["reply_bytes"])
    assert hl["link_limit_typical_hz"] >= hl["link_limit_hz"]
    # The Python cycle beside the C one at the paper's rate, in the same run.
    py = hl["paper_rate_python"]
    assert py["rate_hz"] == PAPER_RATE_HZ and py["status"] == "completed"
    assert hl["compute_python_p99_s"] == py["compute_p99_s"]
    assert hl["compute_p99_python_over_c"] == pytest.approx(
        py["compute_p99_s"] / paper["compute_p99_s"])
    assert hl["log_write_thread"] == paper["parts"]["log_write"]
    assert hl["log_write_inline"] == py["parts"]["log_write"]
    assert set(hl["compare"]) == set(bench.QUICK_PATHS)
    for run in hl["compare"].values():
        assert run["overrun_fraction"] == run["control_overruns"] / run["control_cycles"]
    # Where one pump's exchange goes: both pumps', every control cycle's; the modelled part
    # at least the bytes' time on the wire; no exchange longer than its cycle's io.
    default = hl["compare"][next(iter(bench.PATHS))]
    assert hl["exchange"]["compare_rate"] == default["exchange"]
    for ex, run in ((hl["exchange"]["paper_rate"], paper), (default["exchange"], default)):
        assert ex["exchanges"] == 2 * run["control_cycles"]
        for q in (*ex["parts"].values(), *ex["by"].values()):
            assert q["p50_s"] <= q["p99_s"] <= q["max_s"]
        assert ex["parts"]["request_wire"]["p50_s"] >= 6 * 10 / BAUDRATE - 1e-12  # S0100\n
        assert ex["by"]["modelled"]["p50_s"] >= (6 + 14) * 10 / BAUDRATE - 1e-12
        assert ex["by"]["total"]["p50_s"] <= run["parts"]["io"]["p50_s"]
        assert set(ex["tail"]) == {"host", "modelled", "emulator", "total"}
    for q in hl["cold_cycle"].values():
        assert 0 < q["p50_s"] <= q["p99_s"] <= q["max_s"]
    # The live page open at the paper's rate (and the highest sustained one), or why not.
    page = hl["page"]
    if page["measured"]:
        assert page["rates"][0]["rate_hz"] == PAPER_RATE_HZ
        for r in page["rates"]:
            assert r["open"]["status"] == "completed"
            assert r["closed"]["overrun_fraction"] == next(
                s["overrun_fraction"] for s in hl["sweep"] if s["rate_hz"] == r["rate_hz"])
            # The page followed the run: every row reached it.
            assert r["open"]["page_rows"] == r["open"]["cycles"]
    else:
        assert "chromium" in page["why"] or "selenium" in page["why"]
    # The page's CPU holding a few rows and a long run's worth (3,000 in --quick).
    by_rows = hl["page_by_rows"]
    assert by_rows["measured"] == page["measured"]
    if by_rows["measured"]:
        assert [r["held_rows"] for r in by_rows["runs"]] == [100, 3000]
        for r in by_rows["runs"]:
            assert r["rows"] > r["held_rows"] and r["page_rows"] == r["rows"]  # every row
            assert r["cores"] > 0
        short, long = by_rows["runs"]
        assert by_rows["long_over_short"] == pytest.approx(long["cores"] / short["cores"])


def test_link_limit_is_the_worst_case_exchange_on_the_wire():
    link = serial_link_limit(16000, step_width=4)
    protocol = LegacyAsciiProtocol(16000)
    # The request is what the host sends for the largest target; one step more is refused.
    assert link["request"].encode() == protocol.step_request(16000)
    with pytest.raises(ValueError, match="outside"):
        protocol.step_request(16001)
    # The reply is one the host's parser accepts, every field at its widest.
    (frame,) = protocol.new_parser().feed(link["reply"].encode())
    assert isinstance(frame, StepReply) and frame.steps == 16000
    reply = link["reply"].encode()
    # The widest pressure field is the 16-bit field's -32768 (a wrapped reading).
    assert frame.pressure_dmbar == -32768
    for field, wider in ((1, b"%d" % (frame.pressure_dmbar - 1)),
                         (2, b"%d" % (frame.millis_ms + 1))):
        parts = reply[:-1].split(b",")
        parts[field] = wider
        with pytest.raises(FrameError, match="implausible"):
            protocol.new_parser().feed(b",".join(parts) + b"E")
    assert (link["request_bytes"], link["reply_bytes"]) == (len(link["request"]),
                                                            len(link["reply"]))
    # 8N1: ten bits a byte, the request and its reply in turn.
    assert link["bits_per_exchange"] == 10 * (link["request_bytes"] + link["reply_bytes"])
    assert link["baudrate"] == BAUDRATE == 115200
    assert link["exchange_s"] * link["link_limit_hz"] == pytest.approx(1.0)
    assert link["link_limit_hz"] == pytest.approx(115200 / link["bits_per_exchange"])
    # The newer firmware prints one more digit of step count: one byte more, a lower limit.
    newer = serial_link_limit(16000, step_width=6)
    assert newer["reply_bytes"] == link["reply_bytes"] + 1
    assert newer["link_limit_hz"] < link["link_limit_hz"]
    # A slower line scales the limit down with it.
    assert serial_link_limit(16000, baudrate=9600)["link_limit_hz"] == pytest.approx(
        link["link_limit_hz"] * 9600 / 115200)


@pytest.mark.parametrize("kwargs, match", [
    (dict(baudrate=0), r"baudrate = 0 is not allowed: expected > 0 bit/s$"),
    (dict(baudrate=115200.0), r"baudrate = 115200\.0 is not allowed: expected an integer > 0 "
                              r"bit/s$"),
    (dict(step_width=0), r"step_width = 0 is not allowed: expected > 0 digits$"),
])
def test_link_limit_refuses_a_bad_line(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        serial_link_limit(16000, **kwargs)


def test_link_limit_refuses_a_step_range_the_protocol_refuses():
    with pytest.raises(ValueError, match="min_steps = 5 is below the firmware's floor of 10"):
        serial_link_limit(16000, min_steps=5)


def test_harness_source_calls_the_shipped_controller():
    assert "bp_controller(arg, res, iw, w, 0)" in HARNESS_C


def test_exchange_parts_split_each_exchange_by_whose_time_it_is():
    """One pump's exchange, from the host's times and the emulator's records, made up by
    hand: every part where it belongs, the parts adding up to the exchange."""
    from types import SimpleNamespace

    from bellowpair.bench import EXCHANGE_OWNERS, EXCHANGE_PARTS, _exchange_parts

    bt = 1e-4  # s a byte
    sent, received, timing = [], [], []
    for k in range(100):
        t0 = 10.0 + 0.01 * k
        slow = 2e-3 if k == 37 else 0.0  # one exchange: the host's read 2 ms late
        sent.append((t0, t0 + 40e-6))                            # the host's write call
        timing.append(("read", t0 + 90e-6, t0 + 90e-6 + 6 * bt, 6))  # read 50 us later
        due = t0 + 90e-6 + 6 * bt + 14 * bt                      # the reply at once
        timing.append(("write", due, due + 120e-6, 14))          # written 120 us late
        received.append(due + 120e-6 + 150e-6 + slow)            # read 150 us later
    timed = SimpleNamespace(sent={"LHS": sent}, received={"LHS": received})
    out = _exchange_parts(timed, {"LHS": timing}, range(1, 100), bt)
    assert out["exchanges"] == 99
    p50 = {p: q["p50_s"] for p, q in out["parts"].items()}
    assert p50 == pytest.approx({"host_write": 40e-6, "emulator_read": 50e-6,
                                 "request_wire": 6 * bt, "answer": 0.0,
                                 "reply_wire": 14 * bt, "reply_write": 120e-6,
                                 "host_read": 150e-6}, abs=1e-9)
    assert set(EXCHANGE_PARTS.values()) == set(EXCHANGE_OWNERS)
    by = {o: q["p50_s"] for o, q in out["by"].items()}
    assert by == pytest.approx({"host": 190e-6, "modelled": 20 * bt, "emulator": 170e-6,
                                "total": 190e-6 + 20 * bt + 170e-6}, abs=1e-9)
    assert out["parts"]["host_read"]["max_s"] == pytest.approx(2.15e-3)
    # The slowest 1 % (the one late read) was the host's.
    assert out["tail"] == pytest.approx({"host": 2e-3, "modelled": 0.0, "emulator": 0.0,
                                         "total": 2e-3}, abs=1e-9)
    # An exchange the emulator has no record of is said, not guessed.
    with pytest.raises(RuntimeError, match="pump LHS's request of cycle 5 is not among"):
        _exchange_parts(timed, {"LHS": timing[:10] + timing[12:]}, range(1, 100), bt)
    with pytest.raises(RuntimeError, match="pump LHS's reply of cycle 5 is not among"):
        _exchange_parts(timed, {"LHS": timing[:11] + timing[12:]}, range(1, 100), bt)
