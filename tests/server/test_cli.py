"""Settings from the environment, the argument parser, and the socket the CLI binds."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmp.server.cli import bind_socket, build_parser, main
from nmp.server.settings import ServerSettings, get_settings


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("NMP_SERVER_STORE", str(tmp_path))
    monkeypatch.setenv("NMP_SERVER_BACKEND", "memory")
    monkeypatch.setenv("NMP_SERVER_PORT", "9123")
    settings = ServerSettings()
    assert (settings.store, settings.backend, settings.port) == (tmp_path, "memory", 9123)
    assert settings.max_body_bytes == 64 << 20
    monkeypatch.setenv("NMP_SERVER_BACKEND", "nope")
    with pytest.raises(ValueError):
        ServerSettings()


def test_get_settings_is_cached() -> None:
    assert get_settings() is get_settings()


def test_parser_leaves_unset_options_to_the_environment() -> None:
    args = build_parser().parse_args(["--store", "/data", "--port", "0"])
    assert (args.store, args.port, args.host, args.backend, args.access_log) == ("/data", 0, None, None, None)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--backend", "ftp"])


def test_backend_s3_names_the_settings_it_lacks(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in ("NMP_SERVER_S3_URL", "NMP_SERVER_S3_BUCKET", "NMP_SERVER_DATABASE_URL"):
        monkeypatch.delenv(name, raising=False)
    assert main(["--backend", "s3", "--s3-url", "http://127.0.0.1:1", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "s3_bucket (NMP_SERVER_S3_BUCKET, --bucket)" in err and "database_url" in err and "s3_url" not in err


def test_port_zero_binds_a_free_port() -> None:
    sock = bind_socket("127.0.0.1", 0)
    try:
        assert sock.getsockname()[1] > 0
    finally:
        sock.close()
