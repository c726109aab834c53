"""nmp-sim's forwarding of the nuScenes commands (the format itself is tested in tests/interop/)."""

from __future__ import annotations

import pytest

from interop.nuscenes import cli as nuscenes_cli
from sim.cli import main


@pytest.mark.parametrize("command", ["import", "export"])
def test_nuscenes_commands_forward_every_argument(monkeypatch, command):
    seen: list[list[str]] = []
    monkeypatch.setattr(nuscenes_cli, "main", lambda argv: seen.append(list(argv)) or 7)
    assert main([f"{command}-nuscenes", "IN", "OUT", "--help"]) == 7
    assert seen == [[command, "IN", "OUT", "--help"]]


def test_the_nuscenes_commands_are_listed(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "import-nuscenes" in out and "export-nuscenes" in out
