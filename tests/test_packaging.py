"""What ``pip install`` puts in site-packages: one namespace, ``nmp``, and extras that match the parts.

The folders stay at the top of the repository and install as ``nmp.<folder>`` (pyproject.toml's package-dir).
The install tests build the real wheel and resolve the real extras against the package index, as a user's pip
would; they need the index (CI has it).
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
FOLDERS = dict(SETUPTOOLS["package-dir"])  # nmp.<name> -> <folder>


def _package_folders() -> dict[str, Path]:
    """Every folder with an ``__init__.py`` under the mapped folders, by the name it installs as."""
    found = {}
    for name, folder in FOLDERS.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            found[".".join([name, *rel.parts])] = init.parent
    return found


def test_every_package_folder_is_listed_and_installs_under_nmp() -> None:
    assert all(name.startswith("nmp.") for name in FOLDERS)
    assert sorted(SETUPTOOLS["packages"]) == sorted(_package_folders())


def _project_sources() -> list[Path]:
    roots = [REPO / folder for folder in FOLDERS.values()] + [REPO / "tests", REPO / "benchmarks"]
    return [path for root in roots for path in root.rglob("*.py")]


def test_no_module_imports_a_bare_top_level_folder() -> None:
    bare = set(FOLDERS.values())
    offenders = []
    for path in _project_sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            offenders += [f"{path.relative_to(REPO)}:{node.lineno} {n}" for n in names if n.split(".")[0] in bare]
    assert offenders == []


def _pip(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check", *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600, check=True)


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What an sdist holds, copied: setuptools builds in the source folder (build/, *.egg-info), not in the checkout."""
    out = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, out / name)
    for folder in FOLDERS.values():
        shutil.copytree(REPO / folder, out / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return out


@pytest.fixture(scope="module")
def wheel(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _pip("wheel", "--no-deps", "--quiet", "--wheel-dir", str(out), str(source))
    (found,) = out.glob("neural_map_prior-*.whl")
    return found


def test_the_wheel_holds_nmp_only(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as whl:
        tops = {name.split("/")[0] for name in whl.namelist()}
        names = set(whl.namelist())
    assert {t for t in tops if not t.endswith(".dist-info")} == {"nmp"}
    assert "nmp/server/app.py" in names and "nmp/maps/world.py" in names
    assert any(n.startswith("nmp/model/checkpoints/") and n.endswith(".pt") for n in names)  # shipped weights
    assert not any(n.startswith(("nmp/tests", "tests/")) for n in names)  # the test servers stay out


def test_installed_outside_the_repository_only_nmp_imports(wheel: Path, tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    # The dependencies come from this venv's site-packages as a plain path: a path line in a .pth file does not
    # run that folder's .pth files, so this project's editable finder is not loaded, only the wheel below is.
    deps = next(p for p in map(Path, sys.path) if p.name == "site-packages" and p.is_dir())
    (site / "deps.pth").write_text(f"{deps}\n")
    _pip("install", "--no-deps", "--quiet", "--target", str(site), str(wheel), cwd=tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    probe = (
        "import importlib.util, json, nmp.server, nmp.client, nmp.model, nmp.maps; "
        "print(json.dumps({'server': importlib.util.find_spec('server') is not None, "
        "'file': nmp.server.__file__}))"
    )
    run = subprocess.run([python, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    seen = json.loads(run.stdout)
    assert seen["server"] is False  # `import server` fails: nothing generic in site-packages
    assert Path(seen["file"]).is_relative_to(site)  # the installed copy, not the checkout


def _resolved(extra: str, source: Path, tmp_path: Path) -> set[str]:
    """The distributions ``pip install '.[extra]'`` into an empty venv would install (resolved, not installed)."""
    report = tmp_path / f"{extra}.json"
    _pip("install", "--dry-run", "--ignore-installed", "--quiet", "--report", str(report), f".[{extra}]", cwd=source)
    return {item["metadata"]["name"].lower() for item in json.loads(report.read_text())["install"]}


def test_the_server_extra_pulls_no_torch_and_the_client_extra_does(source: Path, tmp_path: Path) -> None:
    server = _resolved("server", source, tmp_path)
    assert {"fastapi", "zarr", "uvicorn"} <= server
    assert server.isdisjoint({"torch", "matplotlib", "scipy", "scikit-image", "shapely"})
    assert "torch" in _resolved("client", source, tmp_path)  # the check sees torch where an extra asks for it
