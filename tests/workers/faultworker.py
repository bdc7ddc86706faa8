"""`python -m tests.workers.faultworker worker ...`: the real `leafgrow` CLI with test-only fault injection.

The production pipeline is untouched; this entry point wraps ``process_scan._set_stage`` (called when a
scan enters 'detecting', 'measuring' and 'tracking') before the worker forks its children, so the tests
can hold a task inside a stage (to kill it there) or make the worker process die in a stage:

- ``LEAFGROW_TEST_SLOW_STAGE=measuring=20``: sleep 20 s after entering that stage;
- ``LEAFGROW_TEST_SLOW_ONCE_DIR=<dir>``: ... only on the first attempt of each scan (a marker file per scan),
  so a redelivery on the same worker is not slowed again;
- ``LEAFGROW_TEST_CRASH_STAGE=detecting``: SIGKILL the process running the task on entering that stage
  (a scan whose processing kills its worker every time: segfault, OOM kill).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

from service.usecases import process_scan

_original = process_scan._set_stage


def _faulty_set_stage(url: str, scan_id: str, stage: str) -> None:
    _original(url, scan_id, stage)
    if os.environ.get("LEAFGROW_TEST_CRASH_STAGE") == stage:
        os.kill(os.getpid(), signal.SIGKILL)
    slow = os.environ.get("LEAFGROW_TEST_SLOW_STAGE", "")
    if slow:
        name, _, seconds = slow.partition("=")
        if name == stage:
            once = os.environ.get("LEAFGROW_TEST_SLOW_ONCE_DIR")
            if once:
                marker = Path(once) / scan_id
                if marker.exists():
                    return
                marker.parent.mkdir(parents=True, exist_ok=True)
                marker.touch()
            time.sleep(float(seconds))


process_scan._set_stage = _faulty_set_stage  # type: ignore[assignment]

if __name__ == "__main__":
    from service.cli import main

    raise SystemExit(main(sys.argv[1:]))
