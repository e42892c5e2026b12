"""The CLI entry point's exit codes."""

import pytest

from swishbench import cli


def test_interrupt_exits_130_and_says_what_is_kept(monkeypatch, capsys):
    monkeypatch.setattr(cli, "app", lambda standalone_mode: 130)  # what click returns after Ctrl-C
    with pytest.raises(SystemExit) as e:
        cli.main()
    assert e.value.code == 130
    assert "committed batches are kept" in capsys.readouterr().err


def test_a_clean_run_exits_0(monkeypatch):
    monkeypatch.setattr(cli, "app", lambda standalone_mode: 0)
    cli.main()  # no SystemExit


@pytest.mark.parametrize("argv, says", [
    (["plan", "--bogus"], "No such option: --bogus"),
    (["run", "--players"], "requires an argument"),
    (["no-such-command"], "No such command"),
])
def test_usage_errors_are_a_message_and_exit_2_not_a_traceback(monkeypatch, capsys, argv, says):
    monkeypatch.setattr("sys.argv", ["swishbench", *argv])
    with pytest.raises(SystemExit) as e:
        cli.main()
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert says in err and "Traceback" not in err, err


@pytest.mark.parametrize("command, target, says", [
    (["run", "default_scene.toml"], "swishbench.harness.session.prepare", "--json {out}"),
    (["sweep", "default_scene.toml"], "swishbench.harness.session.prepare", "--json {out}"),
    (["learning-curve", "quick.toml"], "swishbench.harness.learning.curve.learning_curve", "learning-curve"),
])
def test_a_record_that_cannot_be_validated_stops_the_command_before_it_measures(monkeypatch, capsys, tmp_path,
                                                                                command, target, says):
    import sys

    def measured(*_a, **_k):
        raise AssertionError("measured although its record could not have been validated")

    monkeypatch.setitem(sys.modules, "jsonschema", None)  # import jsonschema raises ImportError
    monkeypatch.setattr(target, measured)
    out = tmp_path / "r.json"
    monkeypatch.setattr("sys.argv", ["swishbench", *command, "--json", str(out)])
    with pytest.raises(SystemExit) as e:
        cli.main()
    err = " ".join(capsys.readouterr().err.split())  # the console wraps long lines
    assert e.value.code != 0 and not out.exists()
    assert says.format(out=out) in err and "jsonschema, which is not installed" in err and "Traceback" not in err, err
