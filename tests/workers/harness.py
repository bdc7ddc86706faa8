"""Real processes for the worker tests: `leafgrow worker` / `leafgrow beat` subprocesses, a private
redis-server, and direct database checks (rows per scan)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.conftest import ROOT

PY = str(Path(sys.executable))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f}s waiting for {what}")
        time.sleep(interval_s)


@dataclass
class Env:
    """The LEAFGROW_* environment shared by the API (as Settings) and the worker processes."""

    broker_url: str
    database_url: str
    storage_dir: Path
    data_dir: Path
    extra: dict[str, str] = field(default_factory=dict)

    def as_env(self, **more: str) -> dict[str, str]:
        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith("LEAFGROW_") or k.startswith("LEAFGROW_TEST_")
        }
        env.update(
            LEAFGROW_BROKER_URL=self.broker_url,
            LEAFGROW_DATABASE_URL=self.database_url,
            LEAFGROW_STORAGE_DIR=str(self.storage_dir),
            LEAFGROW_DATA_DIR=str(self.data_dir),
            LEAFGROW_VISIBILITY_TIMEOUT_S="60",
            LEAFGROW_TASK_TIME_LIMIT_S="50",
            LEAFGROW_TASK_SOFT_TIME_LIMIT_S="45",
            PYTHONUNBUFFERED="1",
        )
        env.update(self.extra)
        env.update(more)
        return env

    def settings(self, **overrides: Any) -> Any:
        from service.config import Settings

        kw: dict[str, Any] = dict(
            broker_url=self.broker_url,
            database_url=self.database_url,
            storage_dir=self.storage_dir,
            data_dir=self.data_dir,
            upload_rate_per_minute=1000,
            visibility_timeout_s=60,
            task_time_limit_s=50,
            task_soft_time_limit_s=45,
        )
        kw.update(overrides)
        return Settings(**kw)


class Proc:
    """A `leafgrow` subprocess in its own process group, its output in a log file."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path) -> None:
        self.log = log
        self._fh = open(log, "ab")  # noqa: SIM115
        self.p = subprocess.Popen(
            argv, env=env, cwd=ROOT, stdout=self._fh, stderr=subprocess.STDOUT, start_new_session=True
        )

    @property
    def pid(self) -> int:
        return self.p.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for_log(self, needle: str, timeout_s: float = 60.0) -> None:
        def seen() -> bool:
            if self.p.poll() is not None:
                raise AssertionError(f"process exited ({self.p.returncode}):\n{self.text()[-3000:]}")
            return needle in self.text()

        wait_until(seen, timeout_s, f"{needle!r} in {self.log.name}", 0.1)

    def children(self) -> list[int]:
        import psutil

        try:
            return [c.pid for c in psutil.Process(self.pid).children(recursive=False)]
        except psutil.NoSuchProcess:
            return []

    def kill9(self) -> None:
        """SIGKILL the whole process group: the worker parent and its prefork children, no cleanup."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pid, signal.SIGKILL)
        self.p.wait(10)

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.pid, signal.SIGTERM)
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill9()
            except ProcessLookupError:
                pass
        with contextlib.suppress(
            ProcessLookupError, PermissionError
        ):  # leftovers (a child whose parent died)
            os.killpg(self.pid, signal.SIGKILL)
        self._fh.close()


def start_worker(
    env: Env,
    tmp: Path,
    name: str,
    *,
    concurrency: int = 1,
    faults: dict[str, str] | None = None,
    wait_ready: bool = True,
) -> Proc:
    """`leafgrow worker` (through tests/workers/faultworker.py when faults are given)."""
    argv = ([PY, "-m", "tests.workers.faultworker"] if faults else [str(Path(PY).parent / "leafgrow")]) + [
        "worker",
        f"--concurrency={concurrency}",
        f"--hostname={name}@%h",
        "--loglevel=INFO",
    ]
    proc = Proc(argv, env.as_env(**(faults or {})), tmp / f"{name}.log")
    if wait_ready:
        proc.wait_for_log(" ready.", 90.0)
    return proc


def start_beat(env: Env, tmp: Path, **more: str) -> Proc:
    argv = [
        str(Path(PY).parent / "leafgrow"),
        "beat",
        "--loglevel=INFO",
        f"--schedule={tmp / 'beat-schedule'}",
    ]
    return Proc(argv, env.as_env(**more), tmp / "beat.log")


class RedisServer:
    """A private redis-server (persistence off): restarting it loses every queued message."""

    def __init__(self, tmp: Path) -> None:
        self.port = free_port()
        self.dir = tmp / "redis"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.p: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        exe = shutil.which("redis-server")
        assert exe, "redis-server not installed"
        self.p = subprocess.Popen(
            [
                exe,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.dir),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        import redis

        def up() -> bool:
            try:
                return bool(redis.Redis(port=self.port, socket_timeout=0.5).ping())
            except redis.RedisError:
                return False

        wait_until(up, 20.0, "redis-server to answer")

    def stop(self) -> None:
        if self.p is not None and self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)
        self.p = None

    def queue_length(self, queue: str = "scans") -> int:
        import redis

        return int(redis.Redis(port=self.port).llen(queue))

    def holds(self, scan_id: str) -> bool:
        """A message for this scan is in the 'scans' queue or delivered and unacknowledged."""
        import redis

        r = redis.Redis(port=self.port)
        return any(scan_id.encode() in m for m in [*r.lrange("scans", 0, -1), *r.hvals("unacked")])

    def unacked(self) -> int:
        """Messages delivered to a worker and not yet acknowledged (kombu's Redis QoS hash)."""
        import redis

        return int(redis.Redis(port=self.port).hlen("unacked"))


def counts(url: str, scan_id: str) -> dict[str, Any]:
    """Rows belonging to one scan (and its plant) straight from the database."""
    from sqlalchemy import func, select

    from service.db.models import Leaf, LeafObservation, PlantObservation, Scan
    from service.db.session import session_scope

    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None
        obs = s.scalar(
            select(func.count()).select_from(LeafObservation).where(LeafObservation.scan_id == scan_id)
        )
        pobs = s.scalar(
            select(func.count()).select_from(PlantObservation).where(PlantObservation.scan_id == scan_id)
        )
        leaves = s.scalar(select(func.count()).select_from(Leaf).where(Leaf.plant_id == scan.plant_id))
        distinct = s.scalar(
            select(func.count(func.distinct(LeafObservation.leaf_id))).where(
                LeafObservation.scan_id == scan_id
            )
        )
        return {
            "status": scan.status,
            "stage": scan.stage,
            "progress": scan.progress,
            "error": scan.error,
            "attempts": scan.attempts,
            "leaf_count": scan.leaf_count,
            "observations": obs,
            "plant_observations": pobs,
            "leaf_tracks": leaves,
            "distinct_leaf_ids": distinct,
            "stage_seconds": scan.stage_seconds,
            "updated_at": scan.updated_at,
        }


def scan_state(url: str, scan_id: str) -> tuple[str, str, int]:
    from service.db.models import Scan
    from service.db.session import session_scope

    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None
        return scan.status, scan.stage, scan.attempts
