"""Recovery without beat, with real processes: `leafgrow serve` (broker mode), one `leafgrow worker`, a
private redis-server, PostgreSQL. A worker SIGKILLed (its whole process group) mid-scan: a new worker
finishes the scan, once (at once on the same machine; after the lease runs out when nobody can see the
dead process). Redis stopped while 10 scans are uploaded: all done within 60 s of its return. Figures are
printed (``-s``); bench/recovery.py repeats the kill 20+ times."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from tests.conftest import drop_pg_database, fresh_pg_database
from tests.workers.harness import Env, RedisServer
from tests.workers.recovery import Service, kill_trial, redis_outage_trial

pytestmark = [pytest.mark.redis, pytest.mark.postgres, pytest.mark.slow]


@pytest.fixture
def pg_url(pg_template: str) -> Iterator[str]:
    url = fresh_pg_database(pg_template)
    yield url
    drop_pg_database(url)


@pytest.fixture
def stack(pg_url, tmp_path) -> Iterator[Any]:
    """(start(**env) -> (service, env), the private Redis); everything stopped at teardown."""
    redis_srv = RedisServer(tmp_path)
    redis_srv.start()
    services: list[Service] = []

    def start(**extra: str) -> tuple[Service, Env]:
        env = Env(redis_srv.url, pg_url, tmp_path / "scans", tmp_path / "data", extra)
        services.append(Service(env, tmp_path).start())
        return services[-1], env

    yield start, redis_srv
    for s in services:
        s.stop()
    redis_srv.stop()


def _report(line: str) -> None:
    print(f"\n[recovery-figures] {line}", flush=True)


def test_worker_group_killed_mid_scan_is_finished_once_by_a_new_worker(stack, tmp_path):
    start, _ = stack
    svc, env = start()
    seconds, c = kill_trial(svc, env, tmp_path, 0)
    _report(f"worker group SIGKILL in 'measuring', new worker on the same machine: done in {seconds:.1f}s")
    assert c["attempts"] == 2, c  # the killed attempt and the one that finished


def test_worker_lost_with_its_machine_is_recovered_when_the_lease_runs_out(stack, tmp_path):
    """Nobody can see the dead process: the scan waits for its lease (10 s here) and the next sweep."""
    start, _ = stack
    svc, env = start(LEAFGROW_LEASE_S="10", LEAFGROW_SWEEP_INTERVAL_S="5")
    seconds, c = kill_trial(svc, env, tmp_path, 0, other_machine=True)
    _report(f"worker group SIGKILL, lease 10 s, sweep every 5 s, other machine: done in {seconds:.1f}s")
    assert c["attempts"] == 2, c


def test_uploads_while_redis_is_down_are_done_within_a_minute_of_its_return(stack, tmp_path):
    from tests.workers.harness import start_worker

    start, redis_srv = stack
    svc, env = start()
    worker = start_worker(env, tmp_path, "w1")
    try:
        seconds, upload_s, ids = redis_outage_trial(svc, redis_srv, env.database_url, 10, timeout_s=60)
    finally:
        worker.stop()
    _report(
        f"Redis down: 10 uploads (202) took {upload_s:.1f}s; all 10 done {seconds:.1f}s after Redis returned"
    )
    assert len(set(ids)) == 10
