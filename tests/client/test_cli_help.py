"""Every ``nmp-client`` subcommand prints its help (a stray ``%`` in a help text used to crash argparse)."""

from __future__ import annotations

import pytest

from nmp.client.cli import build_parser


@pytest.mark.parametrize("command", ["replay", "fleet", "export-map"])
def test_help_of_each_command(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args([command, "--help"])
    assert done.value.code == 0
    assert "usage: nmp-client" in capsys.readouterr().out
