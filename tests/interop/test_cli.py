"""nmp-nuscenes lists both directions of the format (the simulator's CLI no longer forwards to it)."""

from __future__ import annotations

import pytest

from nmp.interop.nuscenes.cli import main


def test_the_nuscenes_commands_are_listed(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "import" in out and "export" in out
