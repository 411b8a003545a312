"""bellowpair.cli.pid: ``bellowpair pid-tune`` (its two functions, as the command line wires
them): a relay tuning on the in-process emulator written with its provenance, and bad input
refused with exit 2 before anything moves."""

import argparse
import json

import pytest

from bellowpair.cli.pid import add_pid_tune_arguments, run_pid_tune
from bellowpair.firmware_host.pid import PIDController


def _args(*argv):
    parser = argparse.ArgumentParser(prog="bellowpair")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pid-tune")
    add_pid_tune_arguments(p)
    p.set_defaults(func=run_pid_tune)
    return parser.parse_args(["pid-tune", *[str(a) for a in argv]])


@pytest.mark.slow
def test_pid_tune_writes_a_tuning_that_loads_on_its_rig(tmp_path, capsys):
    out = tmp_path / "pid.json"
    args = _args("--out", out, "--load-g", 50, "--centre-s", 3, "--relay-s", 5)
    assert args.func(args) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0].startswith("relay: K_u = ") and "T_u = " in text[0]
    assert text[1].startswith("tyreus-luyben: k_p = ")
    assert text[-1] == f"wrote {out}"
    data = json.loads(out.read_text())
    assert data["provenance"]["load"].startswith("50 g on the pulley")
    assert (tmp_path / "pid_relay.csv").is_file()
    from bellowpair.cli.rig import config_from_args

    pid = PIDController.load(out, config_from_args(args))
    assert pid.gains.k_p_m_per_m == data["gains"]["k_p_m_per_m"]
    # an existing tuning is not replaced without --overwrite (nothing moves)
    assert args.func(args) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (("--out", "pid.txt"), ".json"),
    (("--amplitude-mm", -0.1), "amplitude"),
    (("--hysteresis-mm", 0.5), "hysteresis"),
    (("--relay-s", 0), "--relay-s"),
    (("--load-g", -1), "--load-g"),
    (("--set", "syringe.max_steps=-1"), "max_steps"),
])
def test_pid_tune_refuses_bad_input_with_exit_2(tmp_path, capsys, argv, message):
    argv = tuple(tmp_path / a if a == "pid.txt" else a for a in argv)
    if "--out" not in argv:
        argv += ("--out", tmp_path / "pid.json")
    args = _args(*argv)
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("bellowpair pid-tune: ") and message in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "pid.json").exists()
