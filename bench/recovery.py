"""Recovery after a worker is SIGKILLed mid-scan, repeated: `leafgrow serve` (broker mode) + one
`leafgrow worker` at a time + a private redis-server + PostgreSQL, no beat (tests/workers/recovery.py).

Each trial starts a worker, uploads a scan, kills the worker's whole process group while the scan is
'measuring', starts a new worker and times the kill -> 'done'; every scan must end done with exactly one
set of observations. ``--other-machine``: the killed worker's leases name another machine, so the scan
waits for its lease to run out (the case of a lost machine); by default the new worker, on the same
machine, takes the dead process's lease over at once. ``--redis``: also the Redis outage trial (Redis
stopped, 10 uploads, Redis started: seconds until all are done).

    eval "$(bash scripts/services.sh)"
    .venv/bin/python bench/recovery.py --trials 20
    .venv/bin/python bench/recovery.py --trials 20 --other-machine
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _fresh_database(admin_url: str) -> str:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"lg_recovery_{uuid.uuid4().hex[:8]}"
    eng = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    eng.dispose()
    return make_url(admin_url).set(database=name).render_as_string(hide_password=False)


def _drop_database(admin_url: str, url: str) -> None:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from service.db.session import dispose_engines

    dispose_engines()
    eng = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    eng.dispose()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--other-machine", action="store_true", help="nobody can see the dead process")
    ap.add_argument("--redis", action="store_true", help="also the Redis outage trial (10 uploads)")
    args = ap.parse_args()
    admin = os.environ.get("LEAFGROW_TEST_POSTGRES_URL")
    if not admin:
        print('set LEAFGROW_TEST_POSTGRES_URL (eval "$(bash scripts/services.sh)")', file=sys.stderr)
        return 2

    from service.config import Settings
    from tests.workers.harness import Env, RedisServer, start_worker
    from tests.workers.recovery import Service, kill_trial, redis_outage_trial

    defaults = Settings()
    tmp = Path(tempfile.mkdtemp(prefix="lg-recovery-"))
    url = _fresh_database(admin)
    redis_srv = RedisServer(tmp)
    redis_srv.start()
    env = Env(redis_srv.url, url, tmp / "scans", tmp / "data")
    svc = Service(env, tmp).start()
    times: list[float] = []
    mode = "other machine (lease runs out)" if args.other_machine else "same machine (dead process seen)"
    print(f"lease {defaults.lease_s} s (renewed every {defaults.lease_s / 3:.0f} s), sweep every "
          f"{defaults.sweep_interval_s:.0f} s, {mode}", flush=True)  # fmt: skip
    try:
        for i in range(args.trials):
            seconds, c = kill_trial(svc, env, tmp, i, other_machine=args.other_machine)
            times.append(seconds)
            print(f"trial {i + 1:2d}: done {seconds:5.1f} s after the kill (attempts {c['attempts']}, "
                  f"{c['observations']} observations, 1 plant observation)", flush=True)  # fmt: skip
        if times:
            print(f"recovery over {len(times)} trials: median {statistics.median(times):.1f} s, max "
                  f"{max(times):.1f} s, min {min(times):.1f} s; 0 lost, 0 duplicated", flush=True)  # fmt: skip
        if args.redis:
            worker = start_worker(env, tmp, "redis-w")
            try:
                t0 = time.monotonic()
                seconds, upload_s, _ = redis_outage_trial(svc, redis_srv, url, 10)
                print(
                    f"redis outage: 10 uploads (202) in {upload_s:.1f} s with Redis down; all 10 done "
                    f"{seconds:.1f} s after Redis returned ({time.monotonic() - t0:.1f} s in all)",
                    flush=True,
                )
            finally:
                worker.stop()
    finally:
        svc.stop()
        redis_srv.stop()
        _drop_database(admin, url)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
