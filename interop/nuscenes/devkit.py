"""The official nuScenes devkit in its own virtual environment.

``nuscenes-devkit`` pins ``numpy<2`` and ``Shapely~=2.0.3``, which the project's environment does not
satisfy, so it lives in a venv of its own (``.venv-nuscenes`` at the repository root; ``make test``
makes it with ``python -m nmp.interop.nuscenes.devkit .venv-nuscenes``).  The project talks to it only
through subprocesses that print JSON: the official scene lists (:func:`official_splits`) and the
round-trip checker (``devkit_check.py``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

__all__ = ["DevkitUnavailable", "REQUIREMENTS", "ensure_venv", "find_devkit_python", "official_splits", "run_json"]

REQUIREMENTS = Path(__file__).with_name("devkit-requirements.txt")
REPO_VENV = Path(__file__).resolve().parents[2] / ".venv-nuscenes"
CHECKER = Path(__file__).with_name("devkit_check.py")

# What pip prints when the index cannot be reached (as opposed to a broken install).
_OFFLINE = (
    "NewConnectionError",
    "Failed to establish",
    "Temporary failure in name resolution",
    "No matching distribution found",
    "Could not find a version",
    "Network is unreachable",
)


class DevkitUnavailable(RuntimeError):
    """The devkit environment could not be made or found; ``offline`` when pip could not reach the index."""

    def __init__(self, message: str, *, offline: bool = False) -> None:
        super().__init__(message)
        self.offline = offline


def _python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def ensure_venv(venv: Path = REPO_VENV) -> Path:
    """Create (or reuse) the devkit venv at ``venv`` from :data:`REQUIREMENTS`; returns its python."""
    venv = Path(venv)
    stamp = venv / ".stamp"
    wanted = REQUIREMENTS.read_text()
    if stamp.is_file() and stamp.read_text() == wanted and _python(venv).is_file():
        stamp.touch()  # make's rule: up to date now
        return _python(venv)
    stamp.unlink(missing_ok=True)
    steps = [
        [sys.executable, "-m", "venv", "--clear", str(venv)],
        [
            str(_python(venv)),
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "--retries",
            "2",
            "--timeout",
            "30",
            "-r",
            str(REQUIREMENTS),
        ],
    ]
    for cmd in steps:
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            out = proc.stdout + proc.stderr
            raise DevkitUnavailable(
                f"could not make the nuScenes devkit environment {venv}: {' '.join(cmd[:4])} … failed:\n{out[-2000:]}",
                offline=any(s in out for s in _OFFLINE),
            )
    stamp.write_text(wanted)
    return _python(venv)


def find_devkit_python(explicit: str | Path | None = None) -> Path | None:
    """A python with ``nuscenes`` importable: ``explicit``, ``$NMP_NUSCENES_PYTHON``, or the repository's venv."""
    for candidate in (explicit, os.environ.get("NMP_NUSCENES_PYTHON"), _python(REPO_VENV)):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def run_json(python: Path, args: list[str], *, timeout: float = 600) -> object:
    """Run ``python ARGS`` and parse the last line of its stdout as JSON."""
    proc = subprocess.run([str(python), *args], capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise DevkitUnavailable(
            f"{python} {' '.join(args[:2])} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def official_splits(python: Path) -> dict[str, list[str]]:
    """The devkit's own scene lists (``nuscenes.utils.splits.create_splits_scenes()``): split → scene names."""
    code = "import json; from nuscenes.utils.splits import create_splits_scenes as c; print(json.dumps(c()))"
    return run_json(python, ["-c", code], timeout=120)  # type: ignore[return-value]


if __name__ == "__main__":  # python -m nmp.interop.nuscenes.devkit VENV  (the Makefile's rule)
    try:
        print(ensure_venv(Path(sys.argv[1]) if len(sys.argv) > 1 else REPO_VENV))
    except DevkitUnavailable as exc:
        print(f"interop.nuscenes.devkit: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
