"""bellowpair.cli.watch: ``bellowpair watch`` and the loop commands' ``--watch`` options
refuse what cannot work, in one line with exit 2, before anything is served or moves (the
page itself: tests/watch)."""

import argparse
import re
import socket

import pytest

from bellowpair.cli.watch import (add_watch_arguments, add_watch_option,
                                  check_watch_options, run_watch)
from bellowpair.model.errors import ParameterError


def _args(*argv):
    p = argparse.ArgumentParser(prog="bellowpair watch")
    add_watch_arguments(p)
    return p.parse_args([str(a) for a in argv])


def test_the_defaults_serve_loopback_and_thin_to_the_page_rate():
    from bellowpair.watch.page import PAGE_RATE_HZ

    args = _args("run.csv")
    assert (args.host, args.port, args.page_rate_hz, args.replay_speed) == (
        "127.0.0.1", 5006, PAGE_RATE_HZ, None)


@pytest.mark.parametrize("argv, message", [
    (["--band-mm", "0"], r"--band-mm = 0\.0 is not allowed: expected a finite width > 0 mm"),
    (["--replay-speed", "-1"], r"--replay-speed = -1\.0 is not allowed"),
    (["--page-rate-hz", "nan"], r"--page-rate-hz = nan is not allowed: expected in "
                                r"\[0, 1000\] Hz \(0: every row\)"),
    (["--page-rate-hz", "-5"], r"--page-rate-hz = -5\.0"),
    (["--port", "70000"], r"watch --port = 70000 is not allowed: expected in \[0, 65535\]"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv, message):
    assert run_watch(_args(tmp_path / "run.csv", *argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bellowpair watch: ")
    assert re.search(message, err), err


def test_a_port_in_use_is_named(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert run_watch(_args(tmp_path / "run.csv", "--port", port)) == 2
    err = capsys.readouterr().err
    assert re.search(rf"watch --port = {port} is not allowed: expected a free port on "
                     r"127\.0\.0\.1", err), err


@pytest.mark.parametrize("argv, name", [
    (["--watch", "--watch-port", "-1"], "--watch-port"),
    (["--watch", "--watch-linger-s", "inf"], "--watch-linger-s"),
    (["--watch", "--watch-linger-s", "-2"], "--watch-linger-s"),
])
def test_the_loop_commands_watch_options_are_checked_before_anything_moves(argv, name):
    p = argparse.ArgumentParser()
    add_watch_option(p)
    with pytest.raises(ParameterError, match=rf"^{name} = "):
        check_watch_options(p.parse_args(argv))
    check_watch_options(p.parse_args(argv[1:]))  # without --watch they are not used
