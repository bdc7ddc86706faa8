"""Upload rate limits: a sliding 60 s window per API key.

* ``MemoryRateLimiter`` counts in this process (the embedded default: one API process).
* ``RedisRateLimiter`` counts in Redis, so every API process and replica behind a load balancer shares one
  budget per key (a sorted set per key, trimmed and counted atomically in one MULTI). It is chosen when the
  service runs with a Redis broker (``LEAFGROW_BROKER_URL=redis://...``), or explicitly with
  ``LEAFGROW_RATE_LIMIT_URL``.

``hit(key, limit)`` records one request and returns ``None`` when it is allowed, or the seconds until the
oldest request in the window expires (for ``Retry-After``) when it is not; refused requests are not
counted. If Redis cannot be reached the limiter lets the request through and logs it: a robot's scan is
worth more than the limit, and the upload itself is still bounded by size.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import deque
from typing import Any, Protocol

log = logging.getLogger("leafgrow.api")
WINDOW_S = 60.0


class RateLimiter(Protocol):
    def hit(self, key: str, limit: int) -> float | None: ...


class MemoryRateLimiter:
    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self._hits: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def hit(self, key: str, limit: int) -> float | None:
        now = time.monotonic()
        with self._lock:
            q = self._hits.setdefault(key, deque())
            while q and now - q[0] >= self.window_s:
                q.popleft()
            if len(q) >= limit:
                return max(0.0, self.window_s - (now - q[0]))
            q.append(now)
            if len(self._hits) > 10_000:  # forget idle keys
                for k in [k for k, v in self._hits.items() if not v or now - v[-1] >= self.window_s]:
                    del self._hits[k]
            return None


_LUA = """
local k, now, win, limit = KEYS[1], tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3])
redis.call('ZREMRANGEBYSCORE', k, '-inf', now - win)
if redis.call('ZCARD', k) >= limit then
  local oldest = redis.call('ZRANGE', k, 0, 0, 'WITHSCORES')
  return tostring(win - (now - tonumber(oldest[2])))
end
redis.call('ZADD', k, now, ARGV[4])
redis.call('PEXPIRE', k, math.ceil(win * 1000) + 1000)
return false
"""


class RedisRateLimiter:
    def __init__(self, url: str, window_s: float = WINDOW_S, prefix: str = "leafgrow:rate:") -> None:
        import redis

        self.window_s = window_s
        self.prefix = prefix
        self._redis: Any = redis.Redis.from_url(url, socket_timeout=1.0, socket_connect_timeout=1.0)
        self._script = self._redis.register_script(_LUA)
        self._warned = 0.0

    def hit(self, key: str, limit: int) -> float | None:
        import redis

        try:
            sec, usec = self._redis.time()  # one clock for every API process
            now = float(sec) + float(usec) / 1e6
            member = f"{now:.6f}-{uuid.uuid4().hex[:8]}"
            out = self._script(keys=[self.prefix + key], args=[now, self.window_s, limit, member])
        except redis.RedisError as exc:
            if time.monotonic() - self._warned > 60:
                log.warning("rate limiter: Redis unavailable (%s); not limiting", type(exc).__name__)
                self._warned = time.monotonic()
            return None
        return None if out is None else max(0.0, float(out))


def make_rate_limiter(url: str | None) -> RateLimiter:
    if url and url.startswith(("redis://", "rediss://", "unix://")):
        return RedisRateLimiter(url)
    return MemoryRateLimiter()
