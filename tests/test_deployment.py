"""The deployment files: docker-compose.yml has the shape operators rely on; .ci/run runs the README's test command.

The scale-out shape (profile ``scaleout``: nginx, replicas, SeaweedFS, PostgreSQL; docs/deployment.md) is
checked structurally with pyyaml, and deploy/nginx.conf by ``nginx -t`` where nginx is installed (under
CI=true it must be). No Docker engine runs here, so nothing is started from the compose file.
"""

import os
import re
import shutil
import subprocess
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

ROOT = Path(__file__).parents[1]
NGINX_CONF = ROOT / "deploy" / "nginx.conf"
MiB = 1 << 20


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())  # resolves the <<: anchors as compose does


def _default(value: str) -> str:
    """The value compose uses when the variable is unset: ``${X:-d}`` → d (the rest of the string kept)."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", value)


def _replicas(doc: dict) -> dict[str, dict]:
    """The services that serve with the scale-out backend."""
    return {
        name: svc
        for name, svc in doc["services"].items()
        if svc.get("environment", {}).get("NMP_SERVER_BACKEND") == "s3"
        and svc.get("command", [None])[0] == "nmp-server"
    }


def _upstream_servers(conf: str) -> list[str]:
    """``host:port`` of every ``server`` line in the upstream block that ``proxy_pass`` names."""
    (target,) = set(re.findall(r"proxy_pass\s+http://([\w-]+)\s*;", conf))
    block = re.search(rf"upstream\s+{target}\s*\{{(.*?)\}}", conf, re.S)
    assert block, f"no upstream {target}"
    lines = [ln.split("#")[0] for ln in block.group(1).splitlines()]
    return [m.group(1) for ln in lines if (m := re.match(r"\s*server\s+(\S+?)[\s;]", ln))]


def _nginx_size(value: str) -> int:
    number, unit = re.fullmatch(r"(\d+)([kKmMgG]?)", value).groups()
    return int(number) * {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30}[unit.lower()]


def test_compose_server_has_a_volume_a_healthcheck_and_the_fleet_waits_for_it():
    doc = _compose()
    server, fleet = doc["services"]["server"], doc["services"]["fleet"]
    assert any(v.startswith("nmp-store:") for v in server["volumes"]) and "nmp-store" in doc["volumes"]
    assert "/healthz" in " ".join(server["healthcheck"]["test"])
    assert fleet["depends_on"]["server"]["condition"] == "service_healthy"
    assert fleet["command"][:2] == ["nmp-client", "fleet"] and "http://server:8080" in fleet["command"]


def test_single_server_stays_the_default_and_scaleout_is_a_profile():
    services = _compose()["services"]
    assert "profiles" not in services["server"]  # `docker compose up server` as the README says
    for name in ["lb", "seaweedfs", "postgres", "auth-init", *_replicas(_compose())]:
        assert services[name]["profiles"] == ["scaleout"], name


def test_compose_replicas_share_one_bucket_one_database_and_one_token_key():
    doc = _compose()
    replicas = _replicas(doc)
    assert len(replicas) >= 2
    shared = [
        "NMP_SERVER_S3_URL",
        "NMP_SERVER_S3_BUCKET",
        "NMP_SERVER_S3_REGION",
        "NMP_SERVER_S3_ACCESS_KEY",
        "NMP_SERVER_S3_SECRET_KEY",
        "NMP_SERVER_DATABASE_URL",
        "NMP_SERVER_AUTH_PUBLIC_KEY_FILE",
        "NMP_SERVER_AUTH_DIR",
    ]
    envs = [{k: svc["environment"].get(k) for k in shared} for svc in replicas.values()]
    assert all(env == envs[0] for env in envs) and None not in envs[0].values(), envs
    # ... and they name the store services of this file, with the credentials those services are given
    s3_host = urlsplit(envs[0]["NMP_SERVER_S3_URL"]).hostname
    db = urlsplit(_default(envs[0]["NMP_SERVER_DATABASE_URL"]))
    assert s3_host == "seaweedfs" and db.hostname == "postgres" and db.port == 5432
    seaweed, postgres = doc["services"]["seaweedfs"]["environment"], doc["services"]["postgres"]["environment"]
    assert seaweed["NMP_S3_BUCKET"] == envs[0]["NMP_SERVER_S3_BUCKET"]
    assert seaweed["NMP_S3_ACCESS_KEY"] == envs[0]["NMP_SERVER_S3_ACCESS_KEY"]
    assert seaweed["NMP_S3_SECRET_KEY"] == envs[0]["NMP_SERVER_S3_SECRET_KEY"]
    assert (db.username, db.password, db.path) == (
        postgres["POSTGRES_USER"],
        _default(postgres["POSTGRES_PASSWORD"]),
        "/" + postgres["POSTGRES_DB"],
    )
    # every replica mounts the volume the public key is in, and none the one with the private key
    for name, svc in replicas.items():
        assert "nmp-auth:/auth" in svc["volumes"] and not any(v.startswith("nmp-signing:") for v in svc["volumes"]), (
            name
        )


def test_compose_secrets_are_required_or_marked_dev_only():
    text = (ROOT / "docker-compose.yml").read_text()
    secrets = re.findall(r"\$\{(NMP_S3_ACCESS_KEY|NMP_S3_SECRET_KEY|NMP_POSTGRES_PASSWORD)(:[-?])([^}]*)\}", text)
    assert len(secrets) >= 6
    for name, op, default in secrets:
        assert op == ":?" or default.endswith("-dev-only"), f"${{{name}{op}{default}}}"


def test_compose_replicas_wait_for_healthy_dependencies_and_are_health_checked():
    doc = _compose()
    for name, svc in _replicas(doc).items():
        deps = svc["depends_on"]
        assert deps["seaweedfs"]["condition"] == deps["postgres"]["condition"] == "service_healthy", name
        assert deps["auth-init"]["condition"] == "service_completed_successfully", name
        assert "http://127.0.0.1:8080/healthz" in " ".join(svc["healthcheck"]["test"]), name
        assert svc["command"][-4:] == ["--host", "0.0.0.0", "--port", "8080"], name
        assert svc.get("restart") == "unless-stopped", name
    fleet = doc["services"]["fleet-scaleout"]
    assert fleet["depends_on"]["lb"]["condition"] == "service_healthy" and "http://lb:8080" in fleet["command"]


def test_compose_stateful_services_have_a_volume_and_a_healthcheck():
    doc = _compose()
    for name, data_dir, probe in [
        ("seaweedfs", "/data", "http://127.0.0.1:8333/healthz"),
        ("postgres", "/var/lib/postgresql/data", "pg_isready"),
    ]:
        svc = doc["services"][name]
        named = [v.split(":")[0] for v in svc["volumes"] if v.split(":")[1] == data_dir]
        assert named and named[0] in doc["volumes"], f"{name}: {data_dir} is not on a named volume"
        assert probe in " ".join(svc["healthcheck"]["test"]), name
    assert doc["services"]["postgres"]["image"] == "postgres:15"
    assert doc["services"]["seaweedfs"]["image"].startswith("chrislusf/seaweedfs:")
    # the start script the SeaweedFS service runs exists and makes the replicas' bucket
    script = (ROOT / "deploy" / "seaweedfs-start.sh").read_text()
    assert '-bucket="${NMP_S3_BUCKET}"' in script and "-s3.config=" in script


def test_compose_lb_routes_to_every_replica():
    doc = _compose()
    lb = doc["services"]["lb"]
    assert "./deploy/nginx.conf:/etc/nginx/nginx.conf:ro" in lb["volumes"]
    replicas = _replicas(doc)
    assert sorted(_upstream_servers(NGINX_CONF.read_text())) == sorted(f"{name}:8080" for name in replicas)
    assert {name: lb["depends_on"][name]["condition"] for name in replicas} == dict.fromkeys(
        replicas, "service_healthy"
    )
    assert "/healthz" in " ".join(lb["healthcheck"]["test"])


def test_nginx_passes_requests_through_and_leaves_the_limits_to_the_replicas():
    conf = re.sub(r"#.*", "", NGINX_CONF.read_text())
    directives = dict(re.findall(r"^\s*(\w+)\s+([^;{]*);", conf, re.M))
    # the replica answers its JSON 413, so nginx's limit is just above the replicas' (compose default)
    replica = next(iter(_replicas(_compose()).values()))
    server_limit = int(_default(str(replica["environment"]["NMP_SERVER_MAX_BODY_BYTES"])))
    assert server_limit < _nginx_size(directives["client_max_body_size"]) <= server_limit + 4 * MiB
    # nothing cached, nothing compressed (gzip weakens ETags), conditionals answered by the replica
    assert directives["gzip"] == "off" and directives["if_modified_since"] == "off"
    assert re.findall(r"^\s*proxy_cache\s+(\S+);", conf, re.M) == ["off"]
    # the conditional and idempotency headers travel untouched both ways
    assert not re.search(r"(proxy_set_header|proxy_hide_header|add_header)\s+(If-|ETag|Idempotency)", conf, re.I)
    # a body sent is never sent again to another replica; keep-alive to the replicas (HTTP/1.1)
    assert directives["proxy_request_buffering"] == "off"
    assert directives["proxy_http_version"] == "1.1" and re.search(r'proxy_set_header\s+Connection\s+""', conf)
    assert "non_idempotent" not in directives["proxy_next_upstream"]
    assert int(directives["keepalive"]) > 0
    assert _nginx_size(directives["proxy_read_timeout"].rstrip("s")) > 60  # upload wait + write timeout


def _require_tool(path: str | None, package: str, why: str) -> str:
    """The tool's path; without it, skip here and fail under CI=true (`make test` installs it as root)."""
    if path is None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"{package} is not installed (apt-get install -y {package}); CI must {why}")
        pytest.skip(f"{package} not installed")
    return path


def test_nginx_conf_syntax(tmp_path: Path):
    nginx = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)
    nginx = _require_tool(nginx, "nginx", "check deploy/nginx.conf")
    # The replicas' names resolve only inside compose's network; the pid file goes where we may write.
    conf = re.sub(r"(\bserver\s+)[\w.-]+:(\d+)", r"\g<1>127.0.0.1:\2", NGINX_CONF.read_text())
    conf = re.sub(r"^pid\s+\S+;", f"pid {tmp_path}/nginx.pid;", conf, flags=re.M)
    assert {s.split(":")[0] for s in _upstream_servers(conf)} == {"127.0.0.1"}
    (tmp_path / "nginx.conf").write_text(conf)
    proc = subprocess.run(
        [nginx, "-t", "-q", "-p", str(tmp_path), "-e", "/dev/stderr", "-c", str(tmp_path / "nginx.conf")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def test_compose_file_validates():
    compose = _require_tool(shutil.which("docker-compose"), "docker-compose", "validate docker-compose.yml")
    for args in (["config", "-q"], ["--profile", "scaleout", "--profile", "scaleout-fleet", "config", "-q"]):
        proc = subprocess.run([compose, *args], cwd=ROOT, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    assert "make test" in readme
    lines = [ln for ln in (ROOT / ".ci/run").read_text().splitlines() if ln and not ln.startswith(("#", "set ", "cd "))]
    assert lines == ["make test"]
