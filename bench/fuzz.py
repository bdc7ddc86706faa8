"""Fuzz the scan readers: PLY, PNG (image / masks / depth), COCO JSON and camera JSON.

Every input must give a parsed result or ``ScanFormatError`` (naming the right field), never another
exception and never a hang (each case runs under a SIGALRM guard). Inputs come from hypothesis
strategies that mix three kinds: structured files with random fields (PLY headers with random formats,
counts, types and bodies; PNGs of every Pillow mode; COCO and camera dicts with random JSON values),
valid files with random mutations (truncation, byte flips, insertions, header token swaps), and raw
random bytes.

    .venv/bin/python bench/fuzz.py                 # 13 000 cases in total (10 readers), prints a table
    .venv/bin/python bench/fuzz.py --cases 20000 --reader ply.read_vertices
    .venv/bin/python bench/fuzz.py --quick         # 100 per reader

Output: parsed / rejected / crashed / timed-out counts per reader, and the first traceback of every
distinct crash (exception type + place). Exit code 1 when anything crashed or hung.

``tests/adapters/test_fuzz_readers.py`` runs the same strategies with a few hundred examples each.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import strategies as st

# --- per-case time guard ----------------------------------------------------------------------------


class CaseTimeout(Exception):
    pass


@contextlib.contextmanager
def time_guard(seconds: float) -> Iterator[None]:
    """Raise CaseTimeout when the block runs longer than ``seconds`` (main thread, POSIX only)."""

    def _alarm(_sig: int, _frame: Any) -> None:
        raise CaseTimeout(f"case took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# --- mutations ----------------------------------------------------------------------------------------


@st.composite
def mutated(draw: st.DrawFn, base: bytes) -> bytes:
    """A few random edits of ``base``: truncate, flip, insert, delete, duplicate a slice."""
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "dup", "zero"]))
        n = len(data)
        pos = draw(st.integers(0, max(n - 1, 0)))
        if op == "truncate":
            del data[pos:]
        elif op == "flip" and n:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
        elif op == "dup":
            data[pos:pos] = data[pos : pos + draw(st.integers(1, 64))]
        elif op == "zero":
            k = draw(st.integers(1, 32))
            data[pos : pos + k] = bytes(len(data[pos : pos + k]))
    return bytes(data)


# --- PLY --------------------------------------------------------------------------------------------

PLY_TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "int16",
             "uint16", "int32", "uint32", "float32", "float64"]  # fmt: skip
PROP_NAMES = ["x", "y", "z", "red", "green", "blue", "nx", "label", "instance", "class", "r", "g", "b"]


def _valid_ply(n: int, w: int | None, h: int | None, rgb: bool, fmt: str, extra: bool, seed: int) -> bytes:
    from service.adapters.ply import write_ply

    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 100, size=(n, 3)).astype(np.float32)
    if n:
        xyz[rng.random(n) < 0.1] = np.nan
    colours = rng.integers(0, 256, size=(n, 3), dtype=np.uint8) if rgb else None
    comments = (f"width {w}", f"height {h}") if w is not None and h is not None else ()
    props = {"label": rng.integers(0, 5, size=n).astype(np.int32)} if extra else None
    with tempfile.TemporaryDirectory() as tmp:
        p = write_ply(Path(tmp) / "v.ply", xyz, colours, binary=fmt != "ascii", big_endian=fmt == "be",
                      comments=comments, extra_props=props)  # fmt: skip
        return p.read_bytes()


@st.composite
def valid_ply(draw: st.DrawFn) -> bytes:
    organized = draw(st.booleans())
    if organized:
        w, h = draw(st.integers(1, 12)), draw(st.integers(1, 12))
        n = w * h
    else:
        w = h = None
        n = draw(st.integers(0, 60))
    return _valid_ply(n, w, h, draw(st.booleans()), draw(st.sampled_from(["le", "be", "ascii"])), draw(st.booleans()),
                      draw(st.integers(0, 2**16)))  # fmt: skip


@st.composite
def structured_ply(draw: st.DrawFn) -> bytes:
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "binary", "ascii 2.0"]))
    lines = ["ply", f"format {fmt} 1.0"]
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(["width", "height", "obj_info width", "note", "width=", "height:"]))
        val = draw(st.one_of(st.integers(-5, 40), st.sampled_from(["x", "1e3", "99999999999999999999", ""])))
        lines.append(("" if key.startswith("obj_info") else "comment ") + f"{key} {val}")
    total_rows = 0
    row_bytes = 0
    for _ in range(draw(st.integers(0, 3))):
        name = draw(st.sampled_from(["vertex", "vertex", "face", "edge"]))
        count = draw(st.one_of(st.integers(0, 40), st.sampled_from([2**31, 2**32 + 1, 10**20, -1])))
        lines.append(f"element {name} {count}")
        for _ in range(draw(st.integers(0, 6))):
            kind = draw(st.sampled_from(["scalar"] * 6 + ["list", "bogus"]))
            pname = draw(st.sampled_from(PROP_NAMES))
            if kind == "scalar":
                t = draw(st.sampled_from(PLY_TYPES))
                lines.append(f"property {t} {pname}")
                row_bytes += np.dtype({"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4",
                                       "uint": "u4", "float": "f4", "double": "f8"}.get(t, "f4")).itemsize  # fmt: skip
            elif kind == "list":
                lines.append(
                    f"property list {draw(st.sampled_from(PLY_TYPES))} {draw(st.sampled_from(PLY_TYPES))} {pname}"
                )
            else:
                lines.append(
                    draw(st.sampled_from(["property float", "property vec3 x", "property", "propertyx y"]))
                )
        total_rows += max(0, min(count, 40))
    if draw(st.booleans()):
        lines.append(draw(st.sampled_from(["bogus line", "element", "comment", ""])))
    header = "\n".join(lines) + "\nend_header\n"
    if fmt.startswith("ascii"):
        tokens = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-300, 300).map(str),
                           st.sampled_from(["nan", "inf", "-", "a", "1e999", "0x10", ""]))  # fmt: skip
        rows = draw(st.lists(st.lists(tokens, max_size=8).map(" ".join), max_size=max(total_rows + 3, 3)))
        body = ("\n".join(rows) + draw(st.sampled_from(["\n", ""]))).encode()
    else:
        need = total_rows * max(row_bytes, 1)
        size = draw(st.one_of(st.just(need), st.integers(0, need + 64)))
        body = draw(st.binary(min_size=min(size, 4096), max_size=min(size, 4096)))
    return header.encode("ascii", "replace") + body


def ply_inputs() -> st.SearchStrategy[bytes]:
    return st.one_of(
        structured_ply(),
        valid_ply(),
        valid_ply().flatmap(mutated),
        st.binary(max_size=512),
        st.binary(max_size=512).map(lambda b: b"ply\n" + b),
    )


# --- PNG --------------------------------------------------------------------------------------------

PIL_MODES = ["1", "L", "P", "RGB", "RGBA", "LA", "I", "I;16", "F", "CMYK", "YCbCr", "I;16B"]


@st.composite
def valid_image(draw: st.DrawFn) -> bytes:
    from PIL import Image

    mode = draw(st.sampled_from(PIL_MODES))
    w, h = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    fmt = draw(st.sampled_from(["PNG", "PNG", "PNG", "JPEG", "TIFF", "BMP", "GIF"]))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    try:
        if mode in ("I;16", "I;16B"):
            im = Image.fromarray(rng.integers(0, 65536, size=(h, w), dtype=np.uint16))
        elif mode == "I":
            im = Image.fromarray(rng.integers(-(2**31), 2**31 - 1, size=(h, w), dtype=np.int32))
        elif mode == "F":
            im = Image.fromarray(rng.normal(size=(h, w)).astype(np.float32))
        else:
            base = Image.fromarray(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8))
            im = base.convert(mode)
        buf = io.BytesIO()
        im.save(buf, format=fmt)
        return buf.getvalue()
    except (OSError, ValueError, KeyError):  # mode not writable in that format: fall back to PNG RGB
        buf = io.BytesIO()
        Image.new("RGB", (w, h)).save(buf, format="PNG")
        return buf.getvalue()


@st.composite
def png_chunks(draw: st.DrawFn) -> bytes:
    """A PNG signature followed by random (often well-formed) chunks: IHDR fields, bit depths, colour types."""
    import struct
    import zlib

    def chunk(tag: bytes, data: bytes, good_crc: bool = True) -> bytes:
        crc = zlib.crc32(tag + data) if good_crc else draw(st.integers(0, 2**32 - 1))
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", crc & 0xFFFFFFFF)

    w = draw(st.sampled_from([0, 1, 2, 7, 16, 2**31 - 1, 2**32 - 1, 50000]))
    h = draw(st.sampled_from([0, 1, 3, 16, 2**31 - 1, 70000]))
    depth = draw(st.sampled_from([1, 2, 4, 8, 16, 3, 32]))
    ctype = draw(st.sampled_from([0, 2, 3, 4, 6, 1, 7]))
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, draw(st.sampled_from([0, 1, 2])))
    raw = draw(st.binary(max_size=256))
    idat = zlib.compress(raw) if draw(st.booleans()) else raw
    parts = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", ihdr, draw(st.booleans()) or True)]
    if ctype == 3 and draw(st.booleans()):
        parts.append(chunk(b"PLTE", draw(st.binary(max_size=48))))
    parts.append(chunk(b"IDAT", idat, draw(st.booleans())))
    if draw(st.booleans()):
        parts.append(chunk(b"IEND", b""))
    return b"".join(parts)


def png_inputs() -> st.SearchStrategy[bytes]:
    return st.one_of(
        valid_image(),
        valid_image().flatmap(mutated),
        png_chunks(),
        st.binary(max_size=256).map(lambda b: b"\x89PNG\r\n\x1a\n" + b),
        st.binary(max_size=256),
    )


# --- JSON (COCO, camera) ----------------------------------------------------------------------------

json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=12),
)  # fmt: skip
json_values = st.recursive(json_scalars, lambda c: st.one_of(st.lists(c, max_size=5),
                                                              st.dictionaries(st.text(max_size=8), c, max_size=5)),
                           max_leaves=20)  # fmt: skip
number_like = st.one_of(
    st.integers(-5, 100), st.floats(-1e6, 1e6),
    st.sampled_from([0, -1, 1e308, 1e-308, 2**63, 10**30, float("inf"), float("-inf"), float("nan")]),
    json_values,
)  # fmt: skip


def _dumps(v: Any, draw: st.DrawFn) -> bytes:
    text = json.dumps(v, allow_nan=True)
    if draw(st.integers(0, 9)) == 0:  # values json.dumps never writes but json.loads reads
        text = text.replace("1e+308", "1e400").replace("0.5", "NaN")
    return text.encode()


@st.composite
def coco_dict(draw: st.DrawFn) -> bytes:
    H, W = FUZZ_COCO_SIZE
    n_img = draw(st.integers(0, 3))
    images = []
    for i in range(n_img):
        im: dict[str, Any] = {"id": draw(st.one_of(st.just(i + 1), number_like))}
        if draw(st.booleans()):
            im["height"], im["width"] = draw(st.sampled_from([(H, W), (W, H), (H, W + 1)]))
        if draw(st.booleans()):
            im["file_name"] = draw(st.one_of(st.just(f"img{i}.png"), json_values))
        images.append(im if draw(st.integers(0, 9)) else draw(json_values))
    anns = []
    for j in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["poly", "poly", "rle", "rle_list", "junk"]))
        if kind == "poly":
            seg: Any = draw(
                st.lists(st.lists(st.one_of(st.floats(-5, 40), number_like), max_size=12), max_size=3)
            )
        elif kind == "rle":
            seg = {"size": draw(st.sampled_from([[H, W], [W, H], [H, W, 1]])),
                   "counts": draw(st.one_of(st.text(alphabet="0123456789:;<=>?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_`abcdefghijklmnopqrstuvwxyz", max_size=20),
                                            st.text(max_size=8)))}  # fmt: skip
        elif kind == "rle_list":
            seg = {
                "size": [H, W],
                "counts": draw(st.lists(st.one_of(st.integers(0, H * W), number_like), max_size=8)),
            }
        else:
            seg = draw(json_values)
        ann: dict[str, Any] = {"id": draw(st.one_of(st.just(j + 1), number_like)), "segmentation": seg,
                               "image_id": draw(st.one_of(st.just(1), number_like))}  # fmt: skip
        anns.append(ann if draw(st.integers(0, 9)) else draw(json_values))
    d: dict[str, Any] = {"annotations": anns if draw(st.integers(0, 9)) else draw(json_values)}
    if draw(st.booleans()):
        d["images"] = images if draw(st.integers(0, 9)) else draw(json_values)
    return _dumps(d, draw)


FUZZ_COCO_SIZE = (12, 16)  # H, W the COCO reader is asked for


def coco_inputs() -> st.SearchStrategy[bytes]:
    return st.one_of(coco_dict(), coco_dict().flatmap(mutated), json_values.map(lambda v: json.dumps(v).encode()),
                     st.binary(max_size=128))  # fmt: skip


@st.composite
def camera_dict(draw: st.DrawFn) -> bytes:
    d: dict[str, Any] = {}
    for k, default in (("fx", 800.0), ("fy", 800.0), ("cx", 8.0), ("cy", 6.0), ("width", 16), ("height", 12)):
        choice = draw(st.integers(0, 5))
        if choice == 0:
            continue
        d[k] = default if choice < 4 else draw(number_like)
    c = draw(st.integers(0, 4))
    if c == 1:
        d["pose"] = np.eye(4).tolist()
    elif c == 2:
        rot = np.linalg.qr(np.random.default_rng(draw(st.integers(0, 999))).normal(size=(3, 3)))[0]
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
        d["pose"] = pose.tolist()
    elif c >= 3:
        d["pose"] = draw(st.one_of(json_values, st.lists(st.lists(number_like, max_size=5), max_size=5)))
    return _dumps(d, draw)


def camera_inputs() -> st.SearchStrategy[bytes]:
    return st.one_of(camera_dict(), camera_dict().flatmap(mutated), json_values.map(lambda v: json.dumps(v).encode()),
                     st.binary(max_size=64))  # fmt: skip


# --- readers ------------------------------------------------------------------------------------------


def _readers() -> dict[str, tuple[Callable[[], st.SearchStrategy[bytes]], Callable[[Path], Any], str]]:
    from service.adapters import camera, coco, images, ply, scan_io

    H, W = FUZZ_COCO_SIZE
    return {
        "ply.validate_cloud": (ply_inputs, scan_io.validate_cloud, "cloud"),
        "ply.read_vertices": (ply_inputs, ply.read_vertices, "cloud"),
        "png.image_size": (png_inputs, images.image_size, "image"),
        "png.read_image": (png_inputs, images.read_image, "image"),
        "png.read_label_png": (png_inputs, images.read_label_png, "masks"),
        "png.read_depth_png": (png_inputs, images.read_depth_png, "depth"),
        "png.label_image_size": (png_inputs, images.label_image_size, "masks"),  # upload check of masks
        "png.depth_image_size": (png_inputs, images.depth_image_size, "depth"),  # upload check of depth
        "coco.coco_labels": (coco_inputs, lambda p: coco.coco_labels(p, height=H, width=W), "coco"),
        "camera.load_camera": (camera_inputs, camera.load_camera, "camera"),
    }


READERS = _readers()


class Crash(Exception):
    """A reader raised something other than ScanFormatError (or the wrong field)."""


def run_case(name: str, data: bytes, workdir: Path, timeout_s: float = 10.0) -> str:
    """Write ``data`` to a file, run the reader: 'parsed' or 'rejected'; raises Crash or CaseTimeout."""
    from service.adapters.errors import ScanFormatError

    _, reader, field_ = READERS[name]
    import warnings

    path = workdir / f"case-{os.getpid()}.bin"
    path.write_bytes(data)
    try:
        with time_guard(timeout_s), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # as in production: Pillow's TIFF/EXIF warnings are not errors
            reader(path)
        return "parsed"
    except ScanFormatError as exc:
        if exc.field != field_:
            raise Crash(
                f"{name}: ScanFormatError with field {exc.field!r}, expected {field_!r}: {exc}"
            ) from exc
        return "rejected"
    except CaseTimeout:
        raise
    except Exception as exc:  # noqa: BLE001
        raise Crash(f"{name}: {type(exc).__name__}: {exc}") from exc
    finally:
        path.unlink(missing_ok=True)


# --- the benchmark ------------------------------------------------------------------------------------


@dataclass
class Tally:
    counts: Counter[str] = field(default_factory=Counter)
    crashes: dict[str, tuple[str, bytes]] = field(default_factory=dict)  # signature -> (traceback, input)


def _signature(exc: BaseException) -> str:
    cause = exc.__cause__ or exc
    tb = traceback.extract_tb(cause.__traceback__)
    where = next(
        (f"{Path(f.filename).name}:{f.lineno}" for f in reversed(tb) if "/service/" in f.filename), "?"
    )
    return f"{type(cause).__name__} at {where}"


def fuzz_reader(name: str, cases: int, workdir: Path, *, seed: int = 0, timeout_s: float = 10.0) -> Tally:
    from hypothesis import HealthCheck, Phase, given, settings

    tally = Tally()
    strategy = READERS[name][0]()

    @settings(max_examples=cases, deadline=None, phases=[Phase.generate], database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(strategy)
    def one(data: bytes) -> None:
        try:
            tally.counts[run_case(name, data, workdir, timeout_s)] += 1
        except CaseTimeout:
            tally.counts["timed out"] += 1
            tally.crashes.setdefault(f"timeout ({name})", ("", data))
        except Crash as exc:
            tally.counts["crashed"] += 1
            sig = _signature(exc)
            if sig not in tally.crashes:
                tally.crashes[sig] = ("".join(traceback.format_exception(exc.__cause__ or exc)), data)

    from hypothesis import seed as hseed

    hseed(seed)(one)()
    return tally


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--cases", type=int, default=1300, help="cases per reader (10 readers; default 1300 = 13 000)"
    )
    ap.add_argument("--reader", action="append", choices=sorted(READERS), help="only these readers")
    ap.add_argument("--quick", action="store_true", help="100 cases per reader")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds per case before it counts as a hang")
    ap.add_argument("--show", type=int, default=3, help="tracebacks to print per reader")
    args = ap.parse_args(argv)
    cases = 100 if args.quick else args.cases
    names = args.reader or sorted(READERS)
    total: Counter[str] = Counter()
    bad = 0
    print(
        f"{'reader':22s} {'cases':>6s} {'parsed':>7s} {'rejected':>8s} {'crashed':>7s} {'hung':>5s} {'s':>6s}"
    )
    with tempfile.TemporaryDirectory(prefix="leafgrow-fuzz-") as tmp:
        for name in names:
            t0 = time.perf_counter()
            tally = fuzz_reader(name, cases, Path(tmp), seed=args.seed, timeout_s=args.timeout)
            c = tally.counts
            n = sum(c.values())
            total.update(c)
            print(f"{name:22s} {n:6d} {c['parsed']:7d} {c['rejected']:8d} {c['crashed']:7d} {c['timed out']:5d} "
                  f"{time.perf_counter() - t0:6.1f}", flush=True)  # fmt: skip
            for i, (sig, (tb, data)) in enumerate(tally.crashes.items()):
                bad += 1
                if i < args.show:
                    print(f"  CRASH {sig}; input {data[:160]!r}{'...' if len(data) > 160 else ''}")
                    print("    " + tb.strip().splitlines()[-1] if tb else "    (timeout)")
    n = sum(total.values())
    print(f"{'total':22s} {n:6d} {total['parsed']:7d} {total['rejected']:8d} {total['crashed']:7d} "
          f"{total['timed out']:5d}")  # fmt: skip
    print(f"distinct crash signatures: {bad}")
    return 1 if total["crashed"] or total["timed out"] else 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
