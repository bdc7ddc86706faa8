"""Fuzz the scan readers (short version of bench/fuzz.py): PLY, PNG image/masks/depth, COCO, camera JSON.

Property: every input gives a parsed result or ``ScanFormatError`` naming the reader's field; never
another exception, never a hang (each example runs under a 10 s SIGALRM guard). 200 derandomized
examples per reader, so a failure reproduces. Readers with a known crash are strict xfails pinned by an
explicit crashing example: they turn into failures the moment the reader is fixed (remove the mark then).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings

from bench.fuzz import READERS, CaseTimeout, Crash, run_case

EXAMPLES = 200

# reader -> (a crashing input found by bench/fuzz.py, why). Empty: every crash class bench/fuzz.py found
# (COCO item/id/RLE checks, PLY with 0 coloured vertices, camera int(inf)) is fixed and has a regression
# test in tests/adapters/test_{coco,ply,camera}.py. Add a pinned example here when the fuzzer finds a new one.
KNOWN_CRASHES: dict[str, tuple[bytes, str]] = {}


def _params() -> list:
    out = []
    for name in sorted(READERS):
        marks = []
        if name in KNOWN_CRASHES:
            marks.append(pytest.mark.xfail(strict=True, raises=Crash, reason=KNOWN_CRASHES[name][1]))
        out.append(pytest.param(name, marks=marks, id=name))
    return out


@pytest.mark.parametrize("name", _params())
def test_reader_parses_or_rejects(name: str, tmp_path_factory: pytest.TempPathFactory) -> None:
    workdir: Path = tmp_path_factory.mktemp("fuzz")
    strategy = READERS[name][0]()
    known = KNOWN_CRASHES.get(name, (b"", ""))[0]

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])  # fmt: skip
    @given(strategy)
    @example(known)
    def check(data: bytes) -> None:
        try:
            assert run_case(name, data, workdir, timeout_s=10.0) in ("parsed", "rejected")
        except CaseTimeout as exc:
            raise AssertionError(f"{name} hung on {data[:200]!r}") from exc

    check()


def test_fuzz_guard_catches_crashes_and_hangs(tmp_path: Path) -> None:
    """The harness itself: a non-ScanFormatError is a Crash, a slow reader a CaseTimeout."""
    import time

    import bench.fuzz as fz
    from service.adapters.errors import ScanFormatError

    def boom(_p: Path) -> None:
        raise KeyError("x")

    def wrong_field(_p: Path) -> None:
        raise ScanFormatError("nope", field="image")

    def slow(_p: Path) -> None:
        time.sleep(5)

    def reject(_p: Path) -> None:
        raise ScanFormatError("bad", field="cloud")

    for fn, want in ((boom, Crash), (wrong_field, Crash), (slow, CaseTimeout)):
        fz.READERS["_probe"] = (fz.ply_inputs, fn, "cloud")
        try:
            with pytest.raises(want):
                run_case("_probe", b"ply", tmp_path, timeout_s=0.2)
        finally:
            del fz.READERS["_probe"]
    fz.READERS["_probe"] = (fz.ply_inputs, reject, "cloud")
    try:
        assert run_case("_probe", b"ply", tmp_path) == "rejected"
    finally:
        del fz.READERS["_probe"]
