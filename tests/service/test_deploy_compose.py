"""deploy/docker-compose.yml (Docker is not available here): its services are the documented ones and every
setting it gives the API replicas is one the service reads, so a renamed setting cannot silently break it."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import urlparse

import yaml

from service.settings import Settings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())


def test_services_are_milvus_with_its_etcd_and_minio_the_replicas_and_a_load_balancer():
    services = compose()["services"]
    assert set(services) == {"etcd", "minio", "milvus", "api", "lb"}
    milvus = services["milvus"]
    assert milvus["image"].startswith("milvusdb/milvus:v2.3")
    assert milvus["command"] == ["milvus", "run", "standalone"]
    assert milvus["environment"]["ETCD_ENDPOINTS"] == "etcd:2379"
    assert milvus["environment"]["MINIO_ADDRESS"] == "minio:9000"
    assert set(milvus["depends_on"]) == {"etcd", "minio"}
    api = services["api"]
    assert api["build"]["dockerfile"] == "Dockerfile"
    assert (DEPLOY / api["build"]["context"] / api["build"]["dockerfile"]).is_file()
    assert api["deploy"]["replicas"] >= 2
    assert "api" in services["lb"]["depends_on"]


def test_every_api_environment_name_is_a_setting_the_service_reads():
    environment = compose()["services"]["api"]["environment"]
    fields = Settings.model_fields
    prefix = Settings.model_config["env_prefix"]
    for name in environment:
        assert name.startswith(prefix), name
        assert name[len(prefix) :].lower() in fields, f"{name} is not a Settings field"
    assert environment["PRFUSION_STORE"] == "milvus"
    literal = {key: value for key, value in environment.items() if "${" not in str(value)}
    Settings(**{key[len(prefix) :].lower(): value for key, value in literal.items()})  # values validate too


def test_the_replicas_reach_milvus_and_nginx_reaches_the_replicas():
    services = compose()["services"]
    uri = urlparse(services["api"]["environment"]["PRFUSION_MILVUS_URI"])
    assert uri.hostname == "milvus" and uri.port == 19530
    conf = (DEPLOY / "nginx.conf").read_text()
    assert re.search(r"server\s+api:8000\b", conf)
    assert "./nginx.conf:/etc/nginx/nginx.conf:ro" in services["lb"]["volumes"]
    assert "/readyz" in " ".join(services["api"]["healthcheck"]["test"])
