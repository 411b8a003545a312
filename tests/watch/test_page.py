"""watch.page: what the live page streams, from a log being written (no browser: the
feed's and the session's bookkeeping); the server on loopback serves the page, its script
and uPlot from the package, and each page's news as JSON."""

import json
import re
import threading
import time
import urllib.error
import urllib.request

import pytest

from bellowpair.firmware_host.runlog import RunLog
from bellowpair.watch.page import PageFeed, PageSession
from bellowpair.watch.server import start_server


def _row(log, i, phase="control"):
    row = {c: 0.0 for c in log.columns}
    row.update(t=0.05 * i, x=1e-3 * i, x_star=2e-3, P1=1500.0, P2=-500.0, F_tilde=0.4,
               F_hat=0.3, period=0.048, steps1=100 + i, steps1_target=101 + i, steps2=50,
               steps2_target=50, phase=phase, overrun=int(i == 3))
    return row


def _log(path):
    from bellowpair.firmware_host.loop import CycleRecord

    return RunLog(path, CycleRecord.extra_columns(), overwrite=True)


def test_the_feed_streams_each_new_row_once_in_the_pages_units(tmp_path):
    path = tmp_path / "run.csv"
    feed = PageFeed(path, band_mm=0.05)
    assert feed.update() is None and "waiting for" in feed.status(None)  # no log yet
    log = _log(path)
    for i in range(5):
        log.write(_row(log, i, "hold" if i < 2 else "control"))
    first = feed.update()
    assert first["t"] == [0.0, 0.05, 0.1, 0.15000000000000002, 0.2]
    assert first["x_mm"][4] == pytest.approx(4.0) and first["x_star_mm"][0] == pytest.approx(2.0)
    assert first["band_lo_mm"][0] == pytest.approx(1.95)
    assert first["P1_kpa"][0] == pytest.approx(1.5) and first["period_ms"][0] == pytest.approx(48)
    assert first["steps1_target"][4] == 105.0
    assert feed.rows == 5 and feed.overruns == 1 and feed.phase == "control"
    assert feed.update()["t"] == []  # nothing new: nothing streamed again
    log.write(_row(log, 5))
    assert feed.update()["t"] == [0.25]
    assert feed.end_reason is None and "running" in feed.status(20.0)
    log.close("pump LHS on /dev/ttyACM0: over_pressure fault")
    feed.update()
    assert feed.end_reason == "pump LHS on /dev/ttyACM0: over_pressure fault"
    assert "ended: pump LHS" in feed.status(20.0)


def test_a_new_run_into_the_same_file_starts_the_page_again(tmp_path):
    path = tmp_path / "run.csv"
    feed = PageFeed(path)
    log = _log(path)
    for i in range(4):
        log.write(_row(log, i))
    log.close("completed")
    assert len(feed.update()["t"]) == 4 and feed.end_reason == "completed"
    log = _log(path)  # --overwrite: truncated, a new header
    log.write(_row(log, 0))
    new = feed.update()
    assert feed.restarted and new["t"] == [0.0] and feed.rows == 1
    assert feed.end_reason is None


def test_a_finished_log_is_replayed_at_its_own_pace(tmp_path):
    path = tmp_path / "run.csv"
    log = _log(path)
    for i in range(10):  # t = 0 .. 0.45 s
        log.write(_row(log, i))
    log.close("completed")
    now = [100.0]
    feed = PageFeed(path, replay_speed=2.0, clock=lambda: now[0])
    assert feed.update()["t"] == [0.0]
    now[0] += 0.11  # 0.22 s of the log at twice its pace
    assert feed.update()["t"] == [0.05, 0.1, 0.15000000000000002, 0.2]
    assert feed.end_reason is None  # not before the replay has shown every row
    now[0] += 1.0
    assert len(feed.update()["t"]) == 5 and feed.end_reason == "completed"


def test_a_log_that_cannot_be_read_is_said_on_the_page(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("t,x\n0,1\n")  # not a RunLog's header
    feed = PageFeed(path)
    assert feed.update() is None
    assert "cannot be read" in feed.status(None) and "missing required column" in feed.error


def _get(url):
    try:
        with urllib.request.urlopen(url, timeout=20) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("Content-Type"), exc.read()


def _session(text):
    return json.loads(re.search(r'<script id="config" type="application/json">(.*?)</script>',
                                text).group(1))["session"]


def _next_event(stream):
    """The next event's data (JSON) on a server-sent-events stream; comments skipped."""
    for line in stream:
        if line.startswith(b"data: "):
            return json.loads(line[len(b"data: "):])
    raise AssertionError("the stream ended")


@pytest.fixture
def served(tmp_path):
    log = _log(tmp_path / "run.csv")
    server = start_server(tmp_path / "run.csv", port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield log, server, f"http://127.0.0.1:{server.port}"
    server.stop()
    thread.join(5)
    assert not thread.is_alive()


def test_the_server_binds_loopback_and_serves_the_page_and_its_news(served):
    log, server, base = served
    for i in range(3):
        log.write(_row(log, i))
    assert server.address == "127.0.0.1" and server.server_address[0] == "127.0.0.1"
    code, ctype, body = _get(base + "/")
    text = body.decode()
    assert code == 200 and ctype.startswith("text/html")
    assert "<title>bellowpair watch: run.csv</title>" in text
    # Everything the page loads is the server's own: no address elsewhere.
    loads = re.findall(r'(?:src|href)="([^"]+)"', text)
    assert sorted(loads) == ["static/page.css", "static/page.js", "static/uPlot.iife.min.js",
                             "static/uPlot.min.css"]
    for name in loads:
        code, ctype, content = _get(f"{base}/{name}")
        assert code == 200 and len(content) > 200
        if name.startswith("static/page."):  # ours: asks only its own server
            assert not re.search(r"\b(?:https?|wss?):", content.decode())
    assert len(_get(base + "/static/uPlot.iife.min.js")[2]) > 40_000
    # Each page its own session and stream: its news, JSON, non-finite values as null.
    sid = _session(text)
    row = _row(log, 3)
    row["F_tilde"] = float("nan")
    log.write(row)
    with urllib.request.urlopen(f"{base}/events?session={sid}", timeout=20) as stream:
        assert stream.headers.get("Content-Type") == "text/event-stream"
        news = _next_event(stream)
        assert news["columns"][:2] == ["row", "t"] and news["rows"]["row"] == [1, 2, 3, 4]
        assert news["rows"]["F_tilde"][3] is None
        assert news["rows"]["x_mm"][3] == pytest.approx(3)
        assert "rows: 4" in news["status"] and news["end_reason"] is None
        # One stream per session.
        assert _get(f"{base}/events?session={sid}")[0] == 410
        log.close("completed")
        news = _next_event(stream)  # nothing is sent until there is news: the end
        assert news["rows"]["row"] == [] and news["end_reason"] == "completed"
        assert "ended: completed" in news["status"]
    # A page whose stream broke takes a new session: the log from its first row.
    other = json.loads(_get(base + "/session")[2])["session"]
    assert other != sid
    with urllib.request.urlopen(f"{base}/events?session={other}", timeout=20) as stream:
        news = _next_event(stream)
        assert news["rows"]["row"] == [1, 2, 3, 4] and news["end_reason"] == "completed"
    # An unknown session, a file outside static/ and any other path are refused.
    assert _get(f"{base}/events?session=nobody")[0] == 410
    assert _get(f"{base}/static/../page.py")[0] == 404
    assert _get(f"{base}/static/missing.js")[0] == 404
    assert _get(f"{base}/run.csv")[0] == 404


def test_a_quiet_stream_says_it_is_there_and_a_page_that_went_is_forgotten(served,
                                                                            monkeypatch):
    from bellowpair.watch import server as srv

    log, server, base = served
    monkeypatch.setattr(srv, "HEARTBEAT_S", 0.3)
    log.write(_row(log, 0))
    log.close("completed")
    sid = _session(_get(base + "/")[2].decode())
    stream = urllib.request.urlopen(f"{base}/events?session={sid}", timeout=20)
    assert _next_event(stream)["end_reason"] == "completed"
    assert next(line for line in stream if line.strip()) == b": still here\n"
    assert sid in server.sessions
    stream.close()  # the page goes: the next heartbeat's write fails, the session goes
    deadline = time.monotonic() + 10
    while sid in server.sessions and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sid not in server.sessions


def test_a_session_says_its_status_at_most_once_a_second_and_a_restart_once(tmp_path):
    path = tmp_path / "run.csv"
    now = [0.0]
    session = PageSession(path, clock=lambda: now[0])
    first = session.poll()
    assert first["columns"] is None and first["rows"] is None
    assert "waiting for" in first["status"]
    log = _log(path)
    log.write(_row(log, 0))
    news = session.poll()
    assert news["rows"]["row"] == [1] and "rows: 1" in news["status"]
    log.write(_row(log, 1))
    now[0] += 0.2
    news = session.poll()
    assert news["rows"]["row"] == [2] and news["status"] is None  # not yet: 0.2 s
    now[0] += 1.0
    assert "rows: 2" in session.poll()["status"]
    log.close("completed")
    log = _log(path)  # a new run into the same file
    log.write(_row(log, 0))
    now[0] += 0.2
    news = session.poll()
    assert news["restarted"] and news["rows"]["row"] == [1]
    assert session.poll() is None  # nothing new: no restart said again, nothing at all


def test_the_server_forgets_idle_pages_and_keeps_at_most_its_limit(tmp_path, monkeypatch):
    from bellowpair.watch import server as srv

    server = start_server(tmp_path / "run.csv", port=0)
    try:
        monkeypatch.setattr(srv, "MAX_SESSIONS", 3)
        ids = [server.new_session() for _ in range(5)]
        assert set(server.sessions) == set(ids[2:])
        assert server.claim(ids[0]) is None and server.claim(ids[4]) is not None
        assert server.claim(ids[4]) is None  # its stream has it
        # A session whose stream never opened is forgotten; a streaming one is not.
        for sid in (ids[3], ids[4]):
            server.sessions[sid].last_seen -= srv.SESSION_IDLE_S + 1
        assert server.claim(ids[3]) is None and ids[3] not in server.sessions
        assert ids[4] in server.sessions
        server.release(ids[4])
        assert ids[4] not in server.sessions
    finally:
        server.stop()


def test_a_fast_loops_rows_are_thinned_to_the_page_rate_keeping_overruns_and_the_end(
        tmp_path):
    path = tmp_path / "fast.csv"
    log = _log(path)
    rate = 322.0
    feed = PageFeed(path, page_rate_hz=30.0)
    every = PageFeed(path, page_rate_hz=None)
    shown = {"row": [], "t": [], "period_ms": [], "overrun": []}
    for i in range(644):  # 2 s of a 322 Hz loop, read in batches as the page would
        row = _row(log, 0)
        row.update(t=i / rate, period=(0.020 if i == 100 else 1 / rate), overrun=int(i == 101))
        log.write(row)
        if i % 64 == 63:
            new = feed.update()
            for c in shown:
                shown[c].extend(new[c])
    log.close("completed")
    new = feed.update()
    for c in shown:
        shown[c].extend(new[c])
    # At most 30 rows per second of the run, 1/30 s apart or more; the log's own numbers.
    gaps = [b - a for a, b in zip(shown["t"], shown["t"][1:])]
    assert 55 <= len(shown["t"]) <= 62 and min(gaps[:-1]) >= 1 / 30.0
    assert shown["row"] == sorted(set(shown["row"])) and shown["row"][0] == 1
    # The long period and the overrun of rows not shown are carried by the next one shown.
    k = next(i for i, r in enumerate(shown["row"]) if r >= 101)
    assert shown["period_ms"][k] == pytest.approx(20.0) and shown["overrun"][k] == 1.0
    assert sum(shown["overrun"]) == 1.0 and feed.overruns == 1
    # The run's last row is on the page, and every row counted and timed.
    assert shown["row"][-1] == 644 and shown["t"][-1] == pytest.approx(643 / rate)
    assert feed.rows == 644 and feed.end_reason == "completed"
    assert feed.rate_hz() == pytest.approx(rate, rel=0.05)  # every row's period, not the shown
    # None: every row, unchanged.
    assert every.update()["row"] == list(range(1, 645))


def test_the_paper_rate_passes_the_page_row_for_row(tmp_path):
    path = tmp_path / "paper.csv"
    log = _log(path)
    for i in range(50):
        row = _row(log, i)
        row["t"] = i / 20.84 + (0.004 if i % 2 else 0.0)  # a jittering 48 ms period
        log.write(row)
    assert PageFeed(path).update()["row"] == list(range(1, 51))
