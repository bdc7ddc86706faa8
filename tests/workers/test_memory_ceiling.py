"""The worker's memory ceiling, with a real `leafgrow worker` (LEAFGROW_WORKER_MAX_MEMORY_MB=2048): its pool
child runs under that address-space limit, a scan whose estimate (from its files' headers) is over the
ceiling fails once with the reason and is not retried, and the scan queued after it is done by the same
child."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import drop_pg_database, fresh_pg_database
from tests.workers.bigscan import big_scan_files
from tests.workers.harness import Env, RedisServer, counts, start_worker, wait_until
from tests.workers.recovery import Service, one_result

pytestmark = [pytest.mark.redis, pytest.mark.postgres, pytest.mark.slow]


@pytest.fixture
def pg_url(pg_template: str) -> Iterator[str]:
    url = fresh_pg_database(pg_template)
    yield url
    drop_pg_database(url)


def _address_space_limit(pid: int) -> int:
    text = Path(f"/proc/{pid}/limits").read_text()
    m = re.search(r"^Max address space\s+(\d+)", text, re.M)
    assert m, text
    return int(m.group(1))


def test_a_scan_over_the_ceiling_fails_once_and_the_next_is_done(pg_url, tmp_path):
    redis_srv = RedisServer(tmp_path)
    redis_srv.start()
    env = Env(
        redis_srv.url,
        pg_url,
        tmp_path / "scans",
        tmp_path / "data",
        {"LEAFGROW_WORKER_MAX_MEMORY_MB": "2048"},
    )
    svc = Service(env, tmp_path).start()
    worker = None
    try:
        worker = start_worker(env, tmp_path, "w1")
        (child,) = worker.children()
        assert _address_space_limit(child) == 2048 * 1024 * 1024
        big = svc.upload(big_scan_files(tmp_path / "big", 2000))
        sibling = svc.upload()
        wait_until(
            lambda: counts(pg_url, sibling)["status"] in ("done", "failed"), 90, "the sibling scan", 0.2
        )
        c = counts(pg_url, big)
        assert (c["status"], c["attempts"], c["observations"]) == ("failed", 1, 0), c
        assert c["error"].startswith(
            "too large to process: a 2000x2000 grid and 1,000 points would need about "
            "2,539 MB, more than this worker's memory ceiling of 2,048 MB"
        ), c["error"]
        one_result(pg_url, sibling)
        assert worker.children() == [child]  # the same pool process did both
        assert worker.text().count(big) >= 1 and "Retry in" not in worker.text()  # never retried
    finally:
        if worker is not None:
            worker.stop()
        svc.stop()
        redis_srv.stop()
