"""Property-based API tests generated from the OpenAPI document (schemathesis 4, in-process ASGI).

A farm owns one of everything (tests/api/test_tenancy.seed_farm); every operation is called with a valid
admin key and generated data, a few positive examples (schema-valid; path ids replaced by the farm's real
ids so the handlers run past the 404) and a few negative ones (schema-invalid). schemathesis' checks
apply: no 5xx, every status code documented, content types and bodies as documented, valid data
accepted, invalid data rejected.

Known gaps are a ledger (``KNOWN``): each names the fix and whoever owns the route file; the test fails
on any finding not in the ledger, and also when a ledger entry is no longer observed (it was fixed:
delete the entry). Upload operations skip ``positive_data_acceptance``: schema-valid random bytes in
the binary fields are rightly refused (415/422); the schema cannot say "a PLY file".
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from hypothesis.errors import Unsatisfiable

from service.config import Settings
from tests.api.test_tenancy import KIND, PATH_PARAMS, Seed, seed_farm
from tests.api.test_tenancy import receiver as _receiver

receiver = _receiver  # the loopback webhook receiver fixture
POSITIVE_EXAMPLES = 5
NEGATIVE_EXAMPLES = 3

# (failure signature, "METHOD /path" or "*") -> what is wrong and the fix
KNOWN: dict[tuple[str, str], str] = {
    ("ST202", "POST /api/v1/webhooks"): "semantic check beyond the schema: a well-formed http(s) URL whose host "
    "does not resolve or is a local/private address (SSRF guard) is answered 422",
    ("ST202", "PUT /api/v1/farm/alert-rules"): "semantic check beyond the schema: AlertRules validates ranges "
    "(e.g. a negative min_drop_fraction) and answers 422",
}  # fmt: skip


@pytest.fixture
def st_env(tmp_path: Path, receiver: str) -> Iterator[tuple[Any, str, Seed]]:
    from service.api.app import create_app
    from service.db.migrate import upgrade
    from service.db.session import dispose_engines, session_scope
    from service.usecases.farms import create_farm
    from service.usecases.tasks import shutdown_dispatcher

    url = f"sqlite:///{tmp_path / 'st.db'}"
    upgrade(url)
    cfg = Settings(data_dir=tmp_path / "data", database_url=url, storage_dir=tmp_path / "scans",
                   upload_rate_per_minute=100000)  # fmt: skip
    with session_scope(url) as s:
        farm, key = create_farm(s, "Schemathesis farm")
        farm_id = farm.id
    seed = seed_farm(cfg, farm_id, tmp_path, "ST", receiver)
    app = create_app(cfg)
    yield app, key.key, seed
    shutdown_dispatcher(cfg)
    dispose_engines()


def _excluded(op: Any) -> list[Any]:
    from schemathesis.specs.openapi.checks import positive_data_acceptance

    body = (op.definition.raw.get("requestBody") or {}).get("content", {})
    return [positive_data_acceptance] if "multipart/form-data" in body else []


def _negatable(op: Any) -> bool:
    raw = op.definition.raw
    return bool(raw.get("requestBody")) or any(p.get("in") == "query" for p in raw.get("parameters", []))


def _signature(f: BaseException) -> str:
    code = getattr(f, "code", type(f).__name__)
    msg = str(getattr(f, "message", "")) + str(f)
    if code == "ST108":
        import re

        m = re.search(r"response schema for status code (\d+)", msg)
        return f"ST108@{m.group(1)}" if m else "ST108"
    if code == "ST103":
        import re

        m = re.search(r"Received: (\d+)", msg)
        return f"ST103:{m.group(1)}" if m else "ST103"
    return str(code)


def _runner(op: Any, key: str, mode: Any, seed: Seed, n: int) -> Any:
    from hypothesis import given
    from schemathesis import GenerationMode

    excluded = _excluded(op)

    @settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=op.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        if mode == GenerationMode.POSITIVE and case.path_parameters:
            for name in list(case.path_parameters):
                attr = PATH_PARAMS.get(name, "")
                case.path_parameters[name] = (
                    KIND if attr is None else getattr(seed, attr, case.path_parameters[name])
                )
        case.call_and_validate(headers={"Authorization": f"Bearer {key}"}, excluded_checks=excluded)

    return run


def test_api_conforms_to_its_schema(st_env: tuple[Any, str, Seed]) -> None:
    from schemathesis import GenerationMode

    app, key, seed = st_env
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) >= 20
    found: dict[tuple[str, str], str] = {}
    other: list[str] = []
    for mode, n in (
        (GenerationMode.POSITIVE, POSITIVE_EXAMPLES),
        (GenerationMode.NEGATIVE, NEGATIVE_EXAMPLES),
    ):
        for op in ops:
            label = f"{op.method.upper()} {op.path}"
            if mode == GenerationMode.NEGATIVE and not _negatable(op):
                continue  # only free-form string path ids: hypothesis would search long for an invalid one
            try:
                _runner(op, key, mode, seed, n)()
            except Unsatisfiable:
                continue  # no schema-invalid value exists (e.g. a free-form string path parameter)
            except BaseExceptionGroup as group:
                for f in group.exceptions:
                    found[(_signature(f), label)] = f"[{mode.value}] {str(f)[:600]}"
            except Exception as exc:  # noqa: BLE001 - a single failure or a crash of the app
                if getattr(exc, "code", None):
                    found[(_signature(exc), label)] = f"[{mode.value}] {str(exc)[:600]}"
                else:
                    other.append(f"[{mode.value}] {label}: {type(exc).__name__}: {str(exc)[:600]}")

    def known(sig: str, label: str) -> bool:
        return (sig, label) in KNOWN or (sig, "*") in KNOWN

    new = [f"{sig} {label}: {text}" for (sig, label), text in found.items() if not known(sig, label)]
    assert not other and not new, "\n\n".join(other + new)
    seen = {(sig, lab) for sig, label in found for lab in (label, "*")}
    fixed = [
        f"{k}: {why[:80]}..."
        for k, why in KNOWN.items()
        if k not in seen and not why.startswith("(seen only")
    ]
    assert not fixed, "fixed, remove from KNOWN: " + "; ".join(fixed)
