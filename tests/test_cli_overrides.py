"""``--set`` and the scenario flags together (formation/flags.py overrides_from_args,
formation/scenario/overrides.py): an inline table merges, a flag is never lost, and the
processes of a run rebuild the scenario their launcher built; ``formation check`` takes them."""

from __future__ import annotations

import pytest

from formation.cli import build_parser, main, scenario_from_args
from formation.scenario import load


def _scenario(*flags: str):
    """The scenario ``formation run paper FLAGS`` would run."""
    return scenario_from_args(build_parser(everything=False).parse_args(["run", "paper", *flags]))


def _share(sc):
    return sc.fault_config.channels["share"]


@pytest.mark.parametrize(
    ("flags", "loss", "delay_s"),
    [
        # each once lost the first value: a --set of a table replaced it whatever the order
        (["--share-loss", "0.5", "--set", "faults.share={delay_ms=60}"], 0.5, 0.06),
        (["--set", "faults.share={delay_ms=60}", "--share-loss", "0.5"], 0.5, 0.06),
        (["--loss", "0.5", "--set", 'faults={channels=["share"]}'], 0.5, 0.0),
        (["--set", "faults.share.loss=0.2", "--set", "faults.share={delay_ms=60}"], 0.2, 0.06),
        (["--set", "faults.share={delay_ms=60}", "--set", "faults.share.loss=0.2"], 0.2, 0.06),
    ],
    ids=["flag-then-table", "table-then-flag", "default-then-faults", "key-then-table",
         "table-then-key"],
)  # fmt: skip
def test_an_inline_table_merges_into_what_is_set(flags, loss, delay_s):
    share = _share(_scenario(*flags))
    assert (share.loss, share.delay_s) == (pytest.approx(loss), pytest.approx(delay_s))


def test_the_last_set_of_a_key_wins_even_through_a_table():
    """``a={b=1}``, ``a.b=2``, ``a={b=3}``: 3 (a dict keyed by what was typed kept 2)."""
    sc = _scenario("--set", "faults.share={loss=0.1}", "--set", "faults.share.loss=0.2",
                   "--set", "faults.share={loss=0.3}")  # fmt: skip
    assert _share(sc).loss == pytest.approx(0.3)


def test_a_file_table_is_merged_into_too():
    """Python's overrides (sweeps, formation.api, the launcher's children) merge the same way:
    the file's keys stay; an override never shares its dict with the scenario's tables."""
    value = {"delay_ms": 60}
    sc = load("paper", {"faults.share.loss": 0.4, "faults.share": value})
    assert (_share(sc).loss, _share(sc).delay_s) == (pytest.approx(0.4), pytest.approx(0.06))
    assert value == {"delay_ms": 60}
    again = sc.with_overrides({"faults.share": {"jitter_ms": 2}})
    assert (_share(again).loss, _share(again).jitter_s) == (
        pytest.approx(0.4),
        pytest.approx(0.002),
    )


def test_the_processes_rebuild_the_launchers_scenario():
    """The launcher passes every override on as ``--set`` (formation.launcher.scenario_args):
    a plant or agent parsing them builds the faults its launcher built."""
    from formation.launcher import scenario_args

    sc = _scenario("--share-loss", "0.5", "--set", "faults.share={delay_ms=60}", "--crash",
                   "1@0.5+0.5", "--duration", "2")  # fmt: skip
    child = _scenario(*scenario_args(sc)[1:])
    assert child.fault_config == sc.fault_config and child.duration == sc.duration


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--share-loss", "0.5", "--set", "faults.share.loss=0.1"],
         "--share-loss and --set faults.share.loss: both set faults.share.loss; give one"),
        (["--set", "faults={loss=0.2}", "--loss", "0.5"],
         "--loss and --set faults.loss: both set faults.loss"),
        (["--channels", "sensor", "--set", 'faults.channels=["share"]'],
         "--channels and --set faults.channels"),
        (["--seed", "3", "--set", "scenario.seed=5"], "--seed and --set scenario.seed"),
        (["--clock", "lockstep", "--set", "runtime={clock='realtime'}"],
         "--clock and --set runtime.clock"),
        (["--set", "faults={}"], "--set faults: faults is an empty table, which sets nothing"),
        (["--set", "faults={share={}}"], "faults.share is an empty table"),
    ],
    ids=["channel-flag", "default-flag", "channels", "seed", "clock", "empty", "empty-inside"],
)  # fmt: skip
def test_a_set_that_would_lose_a_flag_or_set_nothing_is_refused(tmp_path, capsys, flags,
                                                                message):  # fmt: skip
    """A flag and a --set of the same key: flags are applied first, so the --set won whatever
    the order on the command line (the flag was lost without a word)."""
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.2", "--no-record",
            "--out", str(tmp_path / "r"), *flags]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("formation run: ") and message in err[0], err
    assert not (tmp_path / "r").exists()


def test_check_takes_the_flags_and_sets_of_run(capsys):
    """``formation check paper --set ...`` was refused by argparse: it could not validate the
    scenario a run with overrides would run, nor warn about it."""
    assert main(["check", "paper", "--set", "faults.sensor.loss=2"]) == 2
    assert "faults.sensor.loss: must be in [0, 1]" in capsys.readouterr().err
    assert main(["check", "paper", "--share-loss", "0.2", "--set", "robot.radius_m=0.6",
                 "--crash", "1@20+5", "--duration", "30"]) == 0  # fmt: skip
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("paper.toml: warning: robots 0 and 1 start overlapping (0.17 m)")
    assert "ok (3 robots, 30 s, l1;" in out[1]
    assert main(["check", "paper", "--share-loss", "0.5", "--set", "faults.share.loss=0.1"]) == 2
    assert "--share-loss and --set faults.share.loss" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [["check", "--bogus"], ["run", "--bogus"], ["sweep", "--bogus"], ["report", "x", "--bogus"],
     ["view", "x", "--bogus"], ["router", "tcp/127.0.0.1:7447", "--bogus"],
     ["plant", "--bogus"], ["agent", "--id", "0", "--bogus"]],
    ids=lambda a: a[0],
)  # fmt: skip
def test_an_unknown_argument_names_its_subcommand(capsys, argv):
    """argparse left unknown arguments to the top parser: "formation: error: unrecognized
    arguments" with the top usage, for every subcommand."""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"formation {argv[0]}: error: unrecognized arguments: --bogus" in err
    assert err.startswith(f"usage: formation {argv[0]}")


def test_a_flag_and_a_set_of_the_same_value_agree():
    """What a launcher passes its children: ``--clock`` and ``--seed`` next to the
    scenario's own ``--set`` of the same keys (test_processes' real-time run was refused)."""
    sc = _scenario("--clock", "realtime", "--set", "runtime.clock=realtime", "--seed", "3",
                   "--set", "scenario.seed=3")  # fmt: skip
    assert sc.runtime.clock == "realtime"


@pytest.mark.parametrize(
    ("flags", "said"),
    [
        (["--duration", "0.004"], "scenario.duration_s: 0.004 s is shorter than one control "
                                  "period (timing.control_period_s = 0.005 s) (from --duration)"),
        (["--crash", "1@200"], "(from --crash)"),
        (["--set", "scenario.duration_s=0.004"], "(timing.control_period_s = 0.005 s)"),
    ],
    ids=["duration", "crash", "set"],
)  # fmt: skip
def test_an_error_about_a_key_a_flag_set_names_the_flag(capsys, flags, said):
    """The file's key alone sent users looking in the file for a value they gave as a flag."""
    assert main(["check", "paper", *flags]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.endswith(said), err
    assert ("(from --" in err) == (flags[0] != "--set")


def test_a_quoted_toml_key_is_the_key_it_quotes():
    assert _scenario("--set", 'scenario."duration_s"=5').duration == 5.0
    assert _scenario("--set", "faults.'share'.loss=0.2").fault_config.channels["share"].loss == 0.2


@pytest.mark.parametrize(
    ("key", "said"), [('"a.b"', "a key part with a dot"), ('x."', "not a TOML key")]
)
def test_a_quoted_key_that_names_no_key_is_refused(capsys, key, said):
    assert main(["check", "paper", "--set", f"{key}=5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0] and f"--set {key}" in err[0]
