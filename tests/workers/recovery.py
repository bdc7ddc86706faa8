"""Recovery trials with real processes, shared by tests/faults/test_worker_recovery.py and bench/recovery.py:
`leafgrow serve` (broker mode) + one `leafgrow worker` + Redis + PostgreSQL, no beat.

- :func:`kill_trial`: a worker is SIGKILLed (its whole process group) while a scan is 'measuring'; a new
  worker is started; the seconds from the kill until the scan is done, and its rows checked (one result).
  ``other_machine``: the victim's leases name another machine than the API's and the rescuer's, so nobody
  can see that its process is gone and the scan waits for its lease to run out (as when the worker's
  machine itself is lost); otherwise the rescuer takes over the dead process's lease at once.
- :func:`redis_outage_trial`: Redis stopped, ``n`` uploads (each a 202), Redis started: the seconds from
  its return until every scan is done.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.scanfiles import LEAVES, multipart, write_files
from tests.workers.harness import PY, Env, Proc, RedisServer, counts, free_port, start_worker, wait_until


@dataclass
class Service:
    """`leafgrow serve` with a broker, a farm, its admin key and one plant."""

    env: Env
    tmp: Path
    machine: str | None = None
    proc: Proc | None = None
    port: int = 0
    key: str = ""
    plant: str = ""
    _weeks: int = 0
    _seen: dict[str, Any] = field(default_factory=dict)

    def start(self) -> Service:
        self.port = free_port()
        more = {"LEAFGROW_LEASE_HOST": self.machine} if self.machine else {}
        argv = [str(Path(PY).parent / "leafgrow"), "serve", "--host", "127.0.0.1", "--port", str(self.port)]
        self.proc = Proc(argv, self.env.as_env(LEAFGROW_UPLOAD_RATE_PER_MINUTE="1000", **more),
                         self.tmp / f"serve-{uuid.uuid4().hex[:4]}.log")  # fmt: skip
        self.proc.wait_for_log("leafgrow serving on", 90)
        wait_until(self._healthy, 60, "serve to answer /healthz", 0.2)
        if not self.key:
            from tests.conftest import new_farm_key

            self.key = new_farm_key(self.env.database_url, "Recovery farm")
            r = self._client().post("/api/v1/plants", json={"code": "R1"}, headers=self._auth())
            assert r.status_code == 201, r.text
            self.plant = r.json()["id"]
        return self

    def _client(self) -> Any:
        import httpx

        return httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=60)

    def _auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}

    def _healthy(self) -> bool:
        import httpx

        try:
            return self._client().get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    def upload(self, files: dict[str, Path] | None = None) -> str:
        """A new scan of the plant (the synthetic two-leaf scan unless ``files``; a distinct content and date
        each time); 202 asserted."""
        self._weeks += 1
        w = self._weeks
        files = files or write_files(self.tmp / f"scan-{w}", 1.0 + 0.01 * (w % 40))
        mp, data = multipart(files, captured_at=f"2026-01-01T08:{w // 60:02d}:{w % 60:02d}Z")
        with self._client() as c:
            r = c.post(f"/api/v1/plants/{self.plant}/scans", files=mp, data=data, headers=self._auth())
        assert r.status_code == 202, r.text
        return str(r.json()["id"])

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop()


def one_result(url: str, scan_id: str) -> dict[str, Any]:
    """The scan is done with exactly one set of rows."""
    c = counts(url, scan_id)
    assert c["status"] == "done", c
    assert c["observations"] == len(LEAVES) == c["distinct_leaf_ids"], c
    assert c["plant_observations"] == 1, c
    return c


def kill_trial(svc: Service, env: Env, tmp: Path, n: int, *, other_machine: bool = False,
               timeout_s: float = 180.0) -> tuple[float, dict[str, Any]]:  # fmt: skip
    """One SIGKILL of a worker's whole process group mid-scan; (recovery seconds, the scan's counts)."""
    faults = {
        "LEAFGROW_TEST_SLOW_STAGE": "measuring=120",
        "LEAFGROW_TEST_SLOW_ONCE_DIR": str(tmp / "slow-once"),
    }
    if other_machine:
        faults["LEAFGROW_LEASE_HOST"] = "victim-machine"
    victim = start_worker(env, tmp, f"victim{n}", faults=faults)
    rescuer = None
    try:
        sid = svc.upload()
        url = env.database_url
        wait_until(lambda: counts(url, sid)["stage"] == "measuring", 60, "the scan to be measuring", 0.1)
        t_kill = time.monotonic()
        victim.kill9()
        assert counts(url, sid)["status"] == "processing"
        more = {"LEAFGROW_LEASE_HOST": svc.machine} if svc.machine else {}
        rescuer = start_worker(Env(env.broker_url, env.database_url, env.storage_dir, env.data_dir,
                                   {**env.extra, **more}), tmp, f"rescuer{n}", wait_ready=False)  # fmt: skip
        wait_until(
            lambda: counts(url, sid)["status"] in ("done", "failed"), timeout_s, "the scan to finish", 0.1
        )
        seconds = time.monotonic() - t_kill
        return seconds, one_result(url, sid)
    finally:
        victim.stop()
        if rescuer is not None:
            rescuer.stop()


def redis_outage_trial(svc: Service, redis_srv: RedisServer, url: str, n: int = 10,
                       timeout_s: float = 120.0) -> tuple[float, float, list[str]]:  # fmt: skip
    """Redis stopped, ``n`` uploads, Redis started: (seconds from its return until all are done, seconds the
    uploads took while it was down, their ids)."""
    redis_srv.stop()
    t0 = time.monotonic()
    ids = [svc.upload() for _ in range(n)]
    upload_s = time.monotonic() - t0
    assert all(counts(url, s)["status"] == "queued" for s in ids)
    redis_srv.start()
    t_back = time.monotonic()
    wait_until(lambda: all(counts(url, s)["status"] in ("done", "failed") for s in ids), timeout_s,
               f"all {n} scans to finish", 0.2)  # fmt: skip
    seconds = time.monotonic() - t_back
    for s in ids:
        one_result(url, s)
    return seconds, upload_s, ids
