"""Celery workers under faults, with real processes: Redis, PostgreSQL, `leafgrow worker` / `leafgrow beat`.

Every test gets a fresh PostgreSQL database (from the migrated template), its own Redis database number
(flushed) or a private redis-server, and its own storage folder. The API is the real app (TestClient) with
a broker, so uploads are enqueued to Redis exactly as in production. Figures (recovery times) are printed:
run with ``-s`` to see them.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import (
    REDIS_URL,
    auth,
    drop_pg_database,
    fresh_pg_database,
    need_server,
    new_farm_key,
    wait_for_scan,
)
from tests.scanfiles import LEAVES, multipart, write_files
from tests.workers.harness import (
    Env,
    RedisServer,
    counts,
    scan_state,
    start_beat,
    start_worker,
    wait_until,
)

pytestmark = [pytest.mark.redis, pytest.mark.postgres, pytest.mark.slow]

_DBS = itertools.cycle(range(9, 16))  # Redis database numbers of this module (0-8 are left to others)


def _redis_db_url() -> str:
    base = need_server("redis", REDIS_URL)
    import redis

    url = base.rsplit("/", 1)[0] + f"/{next(_DBS)}"
    redis.Redis.from_url(url).flushdb()
    return url


@pytest.fixture
def pg_url(pg_template: str) -> Iterator[str]:
    url = fresh_pg_database(pg_template)
    yield url
    drop_pg_database(url)


@pytest.fixture
def procs() -> Iterator[list[Any]]:
    """Every process a test starts; all stopped at teardown."""
    started: list[Any] = []
    yield started
    for p in reversed(started):
        p.stop()


def _env(broker_url: str, pg_url: str, tmp: Path, **extra: str) -> Env:
    return Env(
        broker_url=broker_url,
        database_url=pg_url,
        storage_dir=tmp / "scans",
        data_dir=tmp / "data",
        extra=extra,
    )


class Api:
    """The real API app with a broker, a farm and its admin key."""

    def __init__(self, env: Env) -> None:
        from fastapi.testclient import TestClient

        from service.api.app import create_app

        self.env = env
        self.settings = env.settings()
        self.client = TestClient(create_app(self.settings))
        self.client.__enter__()
        self.key = new_farm_key(env.database_url, "Worker farm")
        self._plants: dict[str, str] = {}

    def plant(self, code: str = "P1") -> str:
        if code not in self._plants:
            r = self.client.post("/api/v1/plants", json={"code": code}, headers=auth(self.key))
            assert r.status_code == 201, r.text
            self._plants[code] = r.json()["id"]
        return self._plants[code]

    def upload(self, tmp: Path, week: int, *, code: str = "P1", files: dict[str, Path] | None = None) -> str:
        files = files or write_files(tmp / f"{code}-w{week}", 1.0 + 0.05 * week)
        mp, data = multipart(files, captured_at=f"2026-03-{2 + 7 * week:02d}T08:00:00Z")
        r = self.client.post(
            f"/api/v1/plants/{self.plant(code)}/scans", files=mp, data=data, headers=auth(self.key)
        )
        assert r.status_code == 202, r.text
        return str(r.json()["id"])

    def wait(self, scan_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
        return wait_for_scan(self.client, self.key, scan_id, timeout_s)

    def close(self) -> None:
        self.client.__exit__(None, None, None)


@pytest.fixture
def api_factory() -> Iterator[Any]:
    made: list[Api] = []

    def make(env: Env) -> Api:
        made.append(Api(env))
        return made[-1]

    yield make
    for a in made:
        a.close()


def _assert_one_result(url: str, scan_id: str, n_leaves: int = len(LEAVES)) -> dict[str, Any]:
    c = counts(url, scan_id)
    assert c["status"] == "done", c
    assert c["leaf_count"] == n_leaves, c
    assert c["observations"] == n_leaves, c  # exactly one set of leaf observations
    assert c["distinct_leaf_ids"] == n_leaves, c  # each observation on its own track
    assert c["plant_observations"] == 1, c
    return c


def _report(line: str) -> None:
    print(f"\n[worker-figures] {line}", flush=True)


# 1 -------------------------------------------------------------------------------------------------------------
def test_upload_is_processed_by_a_worker_process(pg_url, tmp_path, procs, api_factory):
    """API (with broker) -> Redis -> `leafgrow worker` process -> done, measured and readable over HTTP."""
    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    sid = api.upload(tmp_path, 0)  # queued before any worker exists: the message waits in Redis
    assert scan_state(pg_url, sid)[0] == "queued"
    procs.append(start_worker(env, tmp_path, "w1"))
    t0 = time.monotonic()
    done = api.wait(sid)
    _report(
        f"e2e: queued scan done {time.monotonic() - t0:.1f}s after the worker was ready; "
        f"stage_seconds={done['stage_seconds']}"
    )
    assert done["status"] == "done", done
    assert done["attempts"] == 1 and done["progress"] == 100.0 and done["leaf_count"] == len(LEAVES)
    assert done["detector"]["name"] == "uploaded-masks"
    leaves = api.client.get(f"/api/v1/scans/{sid}/leaves", headers=auth(api.key)).json()["items"]
    for lf, (_, _, a, b, _, _) in zip(sorted(leaves, key=lambda x: x["label"]), LEAVES, strict=True):
        assert lf["length_mm"] == pytest.approx(2 * a, abs=1.5)
        assert lf["width_mm"] == pytest.approx(2 * b, abs=1.5)
    _assert_one_result(pg_url, sid)


# 2 -------------------------------------------------------------------------------------------------------------
def test_prefork_child_killed_mid_task_is_redelivered_by_its_worker(pg_url, tmp_path, procs, api_factory):
    """SIGKILL the pool process while the scan is 'measuring': reject_on_worker_lost puts the message back and
    the same worker (a fresh child) finishes it, once."""
    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    w = start_worker(
        env,
        tmp_path,
        "w1",
        faults={
            "LEAFGROW_TEST_SLOW_STAGE": "measuring=60",
            "LEAFGROW_TEST_SLOW_ONCE_DIR": str(tmp_path / "slow-once"),
        },
    )
    procs.append(w)
    sid = api.upload(tmp_path, 0)
    wait_until(lambda: scan_state(pg_url, sid)[1] == "measuring", 60, "stage 'measuring'")
    children = w.children()
    assert len(children) == 1, children
    t_kill = time.monotonic()
    os.kill(children[0], signal.SIGKILL)
    done = api.wait(sid, 60)
    _report(
        f"child SIGKILL in 'measuring' -> done in {time.monotonic() - t_kill:.1f}s (same worker, redelivered)"
    )
    assert done["status"] == "done" and done["attempts"] == 2, done
    assert w.p.poll() is None  # the worker itself survived
    _assert_one_result(pg_url, sid)


def test_worker_killed_mid_task_is_recovered_exactly_once(pg_url, tmp_path, procs, api_factory):
    """kill -9 the whole worker (parent and child) inside a stage, three times on three weekly scans of one
    plant; another worker (its sweeper sees the dead process's lease; beat runs but no longer sweeps)
    finishes each one with exactly one set of observations, and the plant keeps one leaf track per leaf."""
    env = _env(_redis_db_url(), pg_url, tmp_path, LEAFGROW_RESEND_AFTER_S="10")
    api = api_factory(env)
    beat = start_beat(env, tmp_path)
    procs.append(beat)
    times = []
    sids = []
    for week, stage in enumerate(("detecting", "measuring", "tracking")):
        victim = start_worker(
            env, tmp_path, f"victim{week}", faults={"LEAFGROW_TEST_SLOW_STAGE": f"{stage}=60"}
        )
        procs.append(victim)
        sid = api.upload(tmp_path, week)
        sids.append(sid)
        wait_until(lambda sid=sid, stage=stage: scan_state(pg_url, sid)[1] == stage, 60, f"stage {stage!r}")
        t_kill = time.monotonic()
        victim.kill9()
        assert scan_state(pg_url, sid)[0] == "processing"
        rescuer = start_worker(env, tmp_path, f"rescuer{week}")
        procs.append(rescuer)
        done = api.wait(sid, 90)
        times.append(time.monotonic() - t_kill)
        _report(
            f"worker kill -9 in {stage!r} -> done in {times[-1]:.1f}s "
            f"(new worker and its sweeper), attempts={done['attempts']}"
        )
        assert done["status"] == "done" and done["attempts"] == 2, done
        rescuer.stop()
        c = _assert_one_result(pg_url, sid)
        assert c["leaf_tracks"] == len(LEAVES), c  # the same two leaves, tracked week after week
    for sid in sids:
        _assert_one_result(pg_url, sid)
    _report(f"kill -9 recovery via sweeper: {', '.join(f'{t:.1f}s' for t in times)}")


@pytest.mark.skipif(
    os.environ.get("LEAFGROW_TEST_VISIBILITY") != "1",
    reason="takes ~110 s: set LEAFGROW_TEST_VISIBILITY=1 to run it",
)
def test_worker_killed_mid_task_without_sweeper_recovers_after_visibility_timeout(
    pg_url, tmp_path, procs, api_factory
):
    """No sweeper: the killed worker's unacked message is restored (kombu's Redis QoS) once the visibility
    timeout (60 s, the minimum allowed) has passed, and a new worker finishes the scan. kombu checks every
    10 s but really restores only on every 10th check, so this takes up to visibility + ~100 s."""
    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    victim = start_worker(env, tmp_path, "victim", faults={"LEAFGROW_TEST_SLOW_STAGE": "measuring=120"})
    procs.append(victim)
    sid = api.upload(tmp_path, 0)
    wait_until(lambda: scan_state(pg_url, sid)[1] == "measuring", 60, "stage 'measuring'")
    t_kill = time.monotonic()
    victim.kill9()
    procs.append(start_worker(env, tmp_path, "rescuer"))
    done = api.wait(sid, 120)
    _report(
        f"worker kill -9, no sweeper -> done in {time.monotonic() - t_kill:.1f}s (visibility timeout 60 s)"
    )
    assert done["status"] == "done" and done["attempts"] == 2, done
    _assert_one_result(pg_url, sid)


# 3 -------------------------------------------------------------------------------------------------------------
def test_redis_restart_loses_queue_but_no_scan_is_lost(pg_url, tmp_path, procs, api_factory):
    """A private redis-server without persistence is restarted while one scan is processing and two wait in
    the queue (lost with it), and a fourth scan is uploaded while Redis is down (the enqueue fails after the
    commit). The worker, beat and the API reconnect; the sweeper re-enqueues the lost ones; a fifth upload
    after the restart is enqueued directly; all five finish once."""
    redis_srv = RedisServer(tmp_path)
    redis_srv.start()
    try:
        env = _env(redis_srv.url, pg_url, tmp_path, LEAFGROW_RESEND_AFTER_S="10")
        api = api_factory(env)
        w = start_worker(
            env,
            tmp_path,
            "w1",
            faults={
                "LEAFGROW_TEST_SLOW_STAGE": "measuring=4",
                "LEAFGROW_TEST_SLOW_ONCE_DIR": str(tmp_path / "slow-once"),
            },
        )
        procs.append(w)
        procs.append(start_beat(env, tmp_path))
        sids = [api.upload(tmp_path, 0, code=f"P{i}") for i in range(3)]
        wait_until(lambda: any(scan_state(pg_url, s)[1] == "measuring" for s in sids), 60, "a scan measuring")
        queued, unacked = redis_srv.queue_length(), redis_srv.unacked()
        assert queued >= 1 and queued + unacked == 3, (queued, unacked)  # all of it lives only in Redis
        redis_srv.stop()
        t_down = time.monotonic()
        t0 = time.monotonic()
        sids.append(api.upload(tmp_path, 0, code="P3"))  # broker down: 202, row committed, enqueue failed
        upload_down_s = time.monotonic() - t0
        assert scan_state(pg_url, sids[-1])[0] == "queued"
        time.sleep(1.0)
        redis_srv.start()
        assert redis_srv.queue_length() == 0  # everything queued was lost with the restart
        # The API's own producer reconnects: a new upload is enqueued at once, not left to the sweeper.
        after = api.upload(tmp_path, 1, code="P0")
        wait_until(
            lambda: redis_srv.holds(after) or scan_state(pg_url, after)[0] != "queued",
            5,
            "the new upload enqueued",
        )
        sids.append(after)
        results = [api.wait(s, 90) for s in sids]
        _report(
            f"redis restart: all {len(sids)} scans done {time.monotonic() - t_down:.1f}s after Redis went "
            f"down (upload with Redis down took {upload_down_s:.1f}s); attempts="
            f"{[r['attempts'] for r in results]}"
        )
        for r in results:
            assert r["status"] == "done", r
        for s in sids:
            _assert_one_result(pg_url, s)
        assert w.p.poll() is None
    finally:
        for p in procs:
            p.stop()
        redis_srv.stop()


# 4 -------------------------------------------------------------------------------------------------------------
def _stored(url: str, storage_dir: Path, scan_id: str, kind: str) -> Path:
    from sqlalchemy import select

    from service.db.models import ScanFile
    from service.db.session import session_scope

    with session_scope(url) as s:
        key = s.scalar(select(ScanFile.storage_key).where(ScanFile.scan_id == scan_id, ScanFile.kind == kind))
    assert key
    return storage_dir / key


def test_poison_scans_fail_clearly_and_the_worker_goes_on(pg_url, tmp_path, procs, api_factory):
    """Two scans that passed upload validation and whose stored files are then damaged (disk corruption, a
    partial copy): a PLY cut short after its valid header, and a masks PNG that is garbage after its signature.
    Queued before a good scan; the one worker process fails each with a clear message, without retrying it,
    and goes on to finish the good scan."""
    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    short_cloud = api.upload(tmp_path, 0)
    bad_masks = api.upload(tmp_path, 1)
    good = api.upload(tmp_path, 2)
    cloud = _stored(pg_url, env.storage_dir, short_cloud, "cloud")
    cloud.write_bytes(cloud.read_bytes()[: cloud.stat().st_size // 2])
    masks = _stored(pg_url, env.storage_dir, bad_masks, "masks")
    masks.write_bytes(masks.read_bytes()[:40] + b"\x00garbage" * 100)
    w = start_worker(env, tmp_path, "w1")
    procs.append(w)
    r_cloud, r_masks, r_good = api.wait(short_cloud), api.wait(bad_masks), api.wait(good)
    assert r_cloud["status"] == "failed", r_cloud
    assert r_cloud["error"].startswith("cloud: PLY header declares 19200 vertices but file has bytes for"), (
        r_cloud
    )
    assert r_masks["status"] == "failed", r_masks
    assert r_masks["error"].startswith("masks: cannot read"), r_masks
    assert r_cloud["attempts"] == 1 and r_masks["attempts"] == 1  # permanent failures are not retried
    assert r_good["status"] == "done", r_good
    assert w.p.poll() is None and len(w.children()) == 1  # the same worker, still serving
    for sid in (short_cloud, bad_masks):
        c = counts(pg_url, sid)
        assert c["observations"] == 0 and c["plant_observations"] == 0, c
    _assert_one_result(pg_url, good)


def test_scan_that_kills_its_worker_every_time_is_failed_not_looped(pg_url, tmp_path, procs, api_factory):
    """A scan whose processing kills the pool process each time (segfault, OOM kill) would be redelivered
    forever by reject_on_worker_lost; it is failed once its worker died on maintenance.MAX_ATTEMPTS (2)
    attempts. The redelivery to the same worker takes the dead child's lease over at once."""
    from service.usecases.maintenance import MAX_ATTEMPTS

    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    sid = api.upload(tmp_path, 0)
    w = start_worker(env, tmp_path, "w1", faults={"LEAFGROW_TEST_CRASH_STAGE": "detecting"})
    procs.append(w)
    t0 = time.monotonic()
    r = api.wait(sid, 90)
    _report(f"crash-looping scan failed at attempt {r['attempts']} after {time.monotonic() - t0:.1f}s")
    assert r["status"] == "failed", r
    assert r["attempts"] == MAX_ATTEMPTS and r["error"].startswith("worker died twice processing this scan"), r
    assert w.text().count("exited with 'signal 9") == 2  # two real crashes, then no more deliveries ran it
    assert w.p.poll() is None
    c = counts(pg_url, sid)
    assert c["observations"] == 0


# 5 -------------------------------------------------------------------------------------------------------------
def _enqueue_twice_to_two_workers(pg_url: str, tmp_path: Path, procs: list[Any], api_factory: Any) -> str:
    """Two messages for one scan, taken by two worker processes; the first holds it in 'measuring' for 8 s,
    and the second, given the duplicate meanwhile, finds its lease held and does nothing. The duplicate is sent once the
    first delivery is being measured: a worker busy with an unacknowledged task takes no other (prefetch
    1), so the idle one gets it. (Sent at once, the Redis transport can let the first worker reserve both,
    and the duplicate would only ever be a plain 'already done'.)"""
    env = _env(_redis_db_url(), pg_url, tmp_path)
    api = api_factory(env)
    procs.append(
        start_worker(
            env, tmp_path, "w1", faults={"LEAFGROW_TEST_SLOW_STAGE": "measuring=8"}, wait_ready=False
        )
    )
    procs.append(
        start_worker(
            env, tmp_path, "w2", faults={"LEAFGROW_TEST_SLOW_STAGE": "measuring=12"}, wait_ready=False
        )
    )
    for p in procs:
        p.wait_for_log(" ready.", 90)
    sid = api.upload(tmp_path, 0)
    from service.usecases.tasks import get_dispatcher

    wait_until(lambda: counts(pg_url, sid)["stage"] == "measuring", 60, "the first delivery to be measuring")
    get_dispatcher(api.settings).send("scans.process", sid)  # the duplicate
    done = api.wait(sid)
    assert done["status"] == "done", done
    wait_until(lambda: all("succeeded" in p.text() for p in procs), 30, "both tasks to finish")
    outcomes = sorted(m for p in procs for m in re.findall(r"succeeded in [\d.]+s: '(\w+)'", p.text()))
    assert outcomes == ["done", "skipped"], outcomes
    assert counts(pg_url, sid)["attempts"] == 1  # the duplicate did not run: a live worker held the lease
    return sid


def test_same_scan_enqueued_twice_to_two_workers_gives_one_result(pg_url, tmp_path, procs, api_factory):
    """One set of observations, one plant observation, one leaf track per leaf."""
    sid = _enqueue_twice_to_two_workers(pg_url, tmp_path, procs, api_factory)
    c = _assert_one_result(pg_url, sid)
    assert c["leaf_tracks"] == len(LEAVES), c


def test_duplicate_that_finishes_second_leaves_the_scan_at_stage_done(pg_url, tmp_path, procs, api_factory):
    sid = _enqueue_twice_to_two_workers(pg_url, tmp_path, procs, api_factory)
    c = counts(pg_url, sid)
    assert (c["status"], c["stage"], c["progress"]) == ("done", "done", 100.0), c
