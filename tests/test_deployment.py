"""The deployment files: docker-compose.yml has the shape operators rely on; .ci/run runs the README's test command."""

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).parents[1]


def test_compose_server_has_a_volume_a_healthcheck_and_the_fleet_waits_for_it():
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    server, fleet = doc["services"]["server"], doc["services"]["fleet"]
    assert any(v.startswith("nmp-store:") for v in server["volumes"]) and "nmp-store" in doc["volumes"]
    assert "/healthz" in " ".join(server["healthcheck"]["test"])
    assert fleet["depends_on"]["server"]["condition"] == "service_healthy"
    assert fleet["command"][:2] == ["nmp-client", "fleet"] and "http://server:8080" in fleet["command"]


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose (Debian package) not installed")
def test_compose_file_validates():
    proc = subprocess.run(["docker-compose", "config", "-q"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    assert "make test" in readme
    lines = [ln for ln in (ROOT / ".ci/run").read_text().splitlines() if ln and not ln.startswith(("#", "set ", "cd "))]
    assert lines == ["make test"]
