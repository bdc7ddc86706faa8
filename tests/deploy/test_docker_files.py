"""No Docker engine runs here, so check that the deployment files parse and are wired as documented."""

from __future__ import annotations

import shlex
from pathlib import Path

import yaml

from service.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[2]


def test_compose_services_health_checks_and_volumes():
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    assert {"api", "worker", "beat", "redis", "postgres", "migrate"} <= set(services)
    for name in ("api", "redis", "postgres"):
        assert "healthcheck" in services[name], name
    for name in ("api", "worker", "beat", "migrate"):
        svc = services[name]
        env = svc["environment"]
        assert env["LEAFGROW_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["LEAFGROW_BROKER_URL"].startswith("redis://")
        cmd = svc["command"]
        assert cmd[0] == "leafgrow" and cmd[1] in COMMANDS, cmd  # a real CLI command
    assert services["api"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    declared = set(doc["volumes"])
    for svc in services.values():
        for v in svc.get("volumes", []):
            assert v.split(":")[0] in declared


def _volumes(svc: dict) -> set[str]:
    return {v.split(":")[0] for v in svc.get("volumes", [])}


def test_api_workers_and_beat_share_only_postgres_redis_and_the_bucket():
    """Each of them can run on a machine of its own: the scan files are in MinIO's bucket, reached by the
    standard AWS variables, and no volume is mounted by two of them."""
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    minio, bucket = services["minio"], services["bucket"]
    stateless = ("api", "worker", "beat")
    for i, a in enumerate(stateless):
        for b in stateless[i + 1 :]:
            assert not _volumes(services[a]) & _volumes(services[b]), (a, b)
    assert "scans" not in declared_volumes(doc)  # the old shared scan folder is gone

    # MinIO: its data on a volume of its own, a health check that needs no curl, an image that still exists
    assert _volumes(minio) == {"miniodata"} and not any(
        _volumes(services[n]) & {"miniodata"} for n in stateless
    )
    assert minio["healthcheck"]["test"] == ["CMD", "mc", "ready", "local"]
    image_default = minio["image"].removeprefix("${LEAFGROW_MINIO_IMAGE:-").removesuffix("}")
    assert not image_default.startswith(("minio/", "docker.io/minio/")), image_default  # gone from Docker Hub
    assert ":" in image_default and not image_default.endswith(":latest")  # a pinned release
    port = minio["command"][minio["command"].index("--address") + 1].lstrip(":")

    creds = minio["environment"]
    bucket_cmd = " ".join(bucket["command"])
    assert bucket["depends_on"]["minio"]["condition"] == "service_healthy"
    assert f"http://minio:{port}" in bucket_cmd
    for name in stateless:
        env = services[name]["environment"]
        url = env["LEAFGROW_STORAGE_URL"]
        assert url.startswith("s3://"), name
        bucket_name = url.removeprefix("s3://").split("/")[0]
        assert f"mc mb --ignore-existing local/{bucket_name}" in bucket_cmd  # the bucket they use is made
        assert env["AWS_ENDPOINT_URL"] == f"http://minio:{port}", name
        assert env["AWS_ACCESS_KEY_ID"] == creds["MINIO_ROOT_USER"], name
        assert env["AWS_SECRET_ACCESS_KEY"] == creds["MINIO_ROOT_PASSWORD"], name
        assert env["AWS_DEFAULT_REGION"], name
        assert "LEAFGROW_STORAGE_DIR" not in env, name  # a local folder would be per machine
    for name in ("api", "worker"):  # they write and read scan files from their first request
        assert services[name]["depends_on"]["bucket"]["condition"] == "service_completed_successfully"


def declared_volumes(doc: dict) -> set[str]:
    return set(doc.get("volumes") or {})


def test_dockerfile_instructions():
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")  # join continuation lines
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    instr = [ln.split()[0] for ln in lines]
    known = {"FROM", "ENV", "RUN", "WORKDIR", "COPY", "ARG", "USER", "EXPOSE", "HEALTHCHECK", "CMD"}
    assert instr[0] == "FROM" and set(instr) <= known, instr
    copied = [shlex.split(ln)[1] for ln in lines if ln.startswith("COPY ")]
    for src in copied:
        assert (ROOT / src).exists(), f"Dockerfile copies {src}, which is missing"
    cmd = next(ln for ln in lines if ln.startswith("CMD "))
    assert '"leafgrow", "serve"' in cmd
