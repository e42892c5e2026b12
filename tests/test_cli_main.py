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
