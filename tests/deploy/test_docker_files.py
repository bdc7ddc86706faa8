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
    assert services["worker"]["volumes"] == services["api"]["volumes"]  # workers read the uploaded files
    declared = set(doc["volumes"])
    for svc in services.values():
        for v in svc.get("volumes", []):
            assert v.split(":")[0] in declared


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
