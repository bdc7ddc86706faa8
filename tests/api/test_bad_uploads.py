"""Bad scan uploads: each kind gets a 4xx whose message names the field and the problem, and leaves
nothing behind (no scan row, no stored file, no temp file: only the empty ``.incoming`` folder).

Decision on 8-bit masks: an 8-bit grey (mode L) or palette PNG is accepted as an instance-label image
with up to 255 leaves; it reads to exactly the same labels as the 16-bit PNG of the same masks (tested
below). 16-bit stays the documented format (more than 255 instances).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from service.config import Settings
from tests.conftest import auth
from tests.scanfiles import H, W, make_scan, multipart, png_bytes, write_files

CAPTURED = "2026-03-02T08:00:00Z"


def leftovers(settings: Settings) -> list[str]:
    """Everything under the storage root except the (empty) .incoming folder itself."""
    root = settings.resolved_storage_dir
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p != root / ".incoming")


def scan_rows(settings: Settings) -> int:
    from service.db.models import Scan, ScanFile
    from service.db.session import session_scope

    with session_scope(settings.resolved_database_url) as s:
        return int(s.scalar(select(func.count()).select_from(Scan)) or 0) + int(
            s.scalar(select(func.count()).select_from(ScanFile)) or 0
        )


def _cam(**over: Any) -> bytes:
    d: dict[str, Any] = {"fx": 800.0, "fy": 800.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}
    d.update(over)
    return json.dumps(d).encode()


def _ascii_ply(body: bytes, n: int = 2, props: str = "float") -> bytes:
    head = f"ply\nformat ascii 1.0\nelement vertex {n}\n" + "".join(f"property {props} {k}\n" for k in "xyz")
    return head.encode() + b"end_header\n" + body


def _unorganized_ply() -> bytes:
    """101 points, no width/height comments: only a camera can grid them."""
    import tempfile

    from service.adapters.ply import write_ply

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        return write_ply(
            Path(tmp) / "u.ply", rng.normal(size=(101, 3)).astype(np.float32) + [0, 0, 400]
        ).read_bytes()


def _depth(bits: int = 16, size: tuple[int, int] = (W, H)) -> tuple[str, bytes, str]:
    d = np.full((size[1], size[0]), 400 if bits == 16 else 200, np.uint16 if bits == 16 else np.uint8)
    return ("depth.png", png_bytes(d), "image/png")


Files = dict[str, tuple[str, bytes, str]]
Case = tuple[str, Callable[[Files, dict[str, str]], tuple[Files, dict[str, str]]], int, str, str | None]


def _set(files: Files, field: str, content: bytes) -> Files:
    return dict(files, **{field: (f"{field}.bin", content, "application/octet-stream")})


def _drop(files: Files, field: str) -> Files:
    return {k: v for k, v in files.items() if k != field}


CASES: list[Case] = [
    # (name, mutate(files, data), status, words that must be in the detail, field)
    ("missing cloud", lambda f, d: (_drop(f, "cloud"), d), 422, "cloud: required", "cloud"),
    ("empty cloud", lambda f, d: (_set(f, "cloud", b""), d), 422, "cloud: empty file", "cloud"),
    ("empty image", lambda f, d: (_set(f, "image", b""), d), 422, "image: empty file", "image"),
    ("png as cloud", lambda f, d: (_set(f, "cloud", f["image"][1]), d), 415, "cloud: unsupported file type", "cloud"),
    ("truncated binary ply", lambda f, d: (_set(f, "cloud", f["cloud"][1][: len(f["cloud"][1]) // 2]), d),
     422, "declares 19200 vertices but file has bytes for", "cloud"),
    ("header claims more vertices", lambda f, d: (_set(f, "cloud", f["cloud"][1].replace(
        b"element vertex 19200", b"element vertex 20000")), d), 422, "declares 20000 vertices", "cloud"),
    ("header claims fewer vertices than width x height", lambda f, d: (_set(f, "cloud", f["cloud"][1].replace(
        b"element vertex 19200", b"element vertex 100")), d), 422, "160x120 = 19200 pixels but declares 100", "cloud"),
    ("absurd vertex count", lambda f, d: (_set(f, "cloud", f["cloud"][1].replace(
        b"element vertex 19200", b"element vertex 99999999999999999999")), d), 422, "file has bytes for", "cloud"),
    ("no end_header", lambda f, d: (_set(f, "cloud", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"), d),
     422, "no end_header", "cloud"),
    ("cloud without points", lambda f, d: (_set(f, "cloud", _ascii_ply(b"", 0)), d), 422, "has no points", "cloud"),
    ("integer coordinates", lambda f, d: (_set(f, "cloud", _ascii_ply(b"1 2 3\n", 1, "int")), d),
     422, "must be float", "cloud"),
    ("garbled ascii body", lambda f, d: (_set(f, "cloud", _ascii_ply(b"a b c\nd e f\n")), d),
     422, "ASCII body cannot be parsed", "cloud"),
    ("image size differs from organized cloud", lambda f, d: (_set(f, "image", png_bytes(
        np.zeros((10, 12, 3), np.uint8))), d), 422, "image: size 12x10 does not match the organized cloud 160x120",
     "image"),
    ("text instead of png image", lambda f, d: (_set(f, "image", b"this is not a picture"), d), 415,
     "image: unsupported file type", "image"),
    ("truncated png image", lambda f, d: (_set(f, "image", f["image"][1][:120]), d), 422, "image:", "image"),
    ("text instead of png masks", lambda f, d: (_set(f, "masks", b"labels?"), d), 415,
     "masks: unsupported file type", "masks"),
    ("masks size mismatch", lambda f, d: (_set(f, "masks", png_bytes(np.zeros((H, W + 1), np.uint16))), d), 422,
     "masks: size 161x120 does not match the scan 160x120", "masks"),
    ("camera not json", lambda f, d: (_set(f, "camera", b"{fx: 800"), d), 422, "camera: invalid JSON", "camera"),
    ("camera json array", lambda f, d: (_set(f, "camera", b"[800, 800]"), d), 415,
     "camera: unsupported file type", "camera"),
    ("camera lacks fx", lambda f, d: (_set(f, "camera", json.dumps({"fy": 1, "cx": 1, "cy": 1, "width": W,
                                                                     "height": H}).encode()), d),
     422, "camera: camera JSON lacks fx", "camera"),
    ("camera negative focal", lambda f, d: (_set(f, "camera", _cam(fx=-5)), d), 422, "focal lengths must be positive",
     "camera"),
    ("camera non-numeric", lambda f, d: (_set(f, "camera", _cam(cx="centre")), d), 422, "non-numeric", "camera"),
    # json reads 1e400 as inf and int(inf) raised OverflowError: that upload was a 500
    ("camera infinite width", lambda f, d: (_set(f, "camera", _cam(width=1e308).replace(b"1e+308", b"1e400")), d),
     422, "camera:", "camera"),
    ("camera size differs", lambda f, d: (_set(f, "camera", _cam(width=W * 2)), d), 422, "camera", "camera"),
    ("camera pose not rigid", lambda f, d: (_set(f, "camera", _cam(pose=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                          [0, 0, 0, 1]])), d),
     422, "rigid transform", "camera"),
    ("camera not utf-8", lambda f, d: (_set(f, "camera", b"{\xff\xfe\x00"), d), 422, "camera: cannot read the uploaded",
     "camera"),
    ("missing captured_at", lambda f, d: (f, {}), 422, "captured_at: required", "captured_at"),
    ("bad captured_at", lambda f, d: (f, {"captured_at": "last tuesday"}), 422,
     "captured_at: not an ISO 8601 date-time", "captured_at"),
    ("bad units", lambda f, d: (f, dict(d, units="inch")), 422, "units: must be 'mm' or 'm'", "units"),
    ("unknown file field", lambda f, d: (dict(f, notes=("notes.txt", b"hello", "text/plain")), d), 422,
     "notes: unexpected file field", None),
    ("unorganized cloud without camera or labels", lambda f, d: (_drop(_set(f, "cloud", _unorganized_ply()), "camera"),
                                                                 d), 422, "needs per-point leaf labels", "cloud"),
    ("unknown label property", lambda f, d: (_drop(_set(f, "cloud", _unorganized_ply()), "camera"),
                                             dict(d, label_property="leafid")), 422, "has no property 'leafid'",
     "label_property"),
    ("cloud options without a cloud", lambda f, d: ({"depth": _depth(16), "camera": f["camera"]},
                                                    dict(d, columns="x,y,z")), 422, "columns: applies to a point cloud",
     "columns"),
    ("text cloud with too many column names", lambda f, d: (_drop(_set(f, "cloud", b"1 2 3\n4 5 6\n7 8 9\n"), "camera"),
                                                            dict(d, columns="x,y,z,label")), 422, "names 4 columns",
     "columns"),
    ("8-bit depth", lambda f, d: ({"depth": _depth(8), "image": f["image"], "camera": f["camera"]}, d), 422,
     "depth: expected a 16-bit PNG", "depth"),
    ("depth size differs from camera", lambda f, d: ({"depth": _depth(16), "image": f["image"],
                                                      "camera": ("c.json", _cam(width=W // 2), "x")}, d), 422,
     "does not match the camera", "depth"),
    ("depth without camera", lambda f, d: ({"depth": ("d.png", png_bytes(np.zeros((H, W), np.uint16)), "image/png"),
                                            "image": f["image"]}, d), 422, "depth: needs a camera", "depth"),
]  # fmt: skip

RAW_CASES = [
    # (name, body, content-type, status, words)
    ("json instead of multipart", b'{"cloud": "x"}', "application/json", 422, "must be multipart/form-data"),
    ("multipart without boundary", b"--X\r\n", "multipart/form-data", 422, "without a boundary"),
    ("garbage multipart", b"\x00\x01 not multipart", "multipart/form-data; boundary=XX", 422, "malformed multipart"),
    ("body ends inside a file", b'--XX\r\nContent-Disposition: form-data; name="cloud"; filename="a.ply"\r\n\r\n'
     b"ply\nformat ascii", "multipart/form-data; boundary=XX", 422, "ended in the middle of the file"),
    ("part without a name", b"--XX\r\nContent-Disposition: form-data\r\n\r\nv\r\n--XX--\r\n",
     "multipart/form-data; boundary=XX", 422, "without a form-data name"),
    ("field given twice", b'--XX\r\nContent-Disposition: form-data; name="units"\r\n\r\nmm\r\n--XX\r\n'
     b'Content-Disposition: form-data; name="units"\r\n\r\nm\r\n--XX--\r\n', "multipart/form-data; boundary=XX", 422,
     "units: given more than once"),
    ("text field not utf-8", b'--XX\r\nContent-Disposition: form-data; name="captured_at"\r\n\r\n\xff\xfe\r\n--XX--\r\n',
     "multipart/form-data; boundary=XX", 422, "captured_at: not valid UTF-8"),
]  # fmt: skip


@pytest.fixture
def plant_id(client, farm_key) -> str:
    r = client.post("/api/v1/plants", json={"code": "BAD-1"}, headers=auth(farm_key))
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def test_bad_uploads_are_4xx_with_a_message_and_leave_nothing(
    client, settings, farm_key, plant_id, tmp_path: Path
):
    good_files, good_data = multipart(write_files(tmp_path / "good"), captured_at=CAPTURED)
    url = f"/api/v1/plants/{plant_id}/scans"
    problems = []
    for name, mutate, status, words, field in CASES:
        files, data = mutate(dict(good_files), dict(good_data))
        r = client.post(url, files=files, data=data, headers=auth(farm_key))
        body = r.json() if r.headers.get("content-type", "").startswith("application/json") else {}
        detail = str(body.get("detail", ""))
        if r.status_code != status or words not in detail or (field and body.get("field") != field):
            problems.append(f"{name}: {r.status_code} {r.text[:200]} (expected {status} with {words!r})")
        if str(settings.resolved_storage_dir) in r.text or "/.incoming" in r.text:
            problems.append(f"{name}: answer shows a server path: {r.text[:200]}")
        if scan_rows(settings) or leftovers(settings):
            problems.append(f"{name}: left {scan_rows(settings)} rows and files {leftovers(settings)}")
    for name, content, ctype, status, words in RAW_CASES:
        r = client.post(url, content=content, headers=dict(auth(farm_key), **{"Content-Type": ctype}))
        if r.status_code != status or words not in r.json().get("detail", ""):
            problems.append(f"{name}: {r.status_code} {r.text[:200]} (expected {status} with {words!r})")
        if scan_rows(settings) or leftovers(settings):
            problems.append(f"{name}: left {scan_rows(settings)} rows and files {leftovers(settings)}")
    assert not problems, "\n".join(problems)
    # the controls: the unmodified upload is accepted, and so are a depth scan and an unorganized cloud
    r = client.post(url, files=good_files, data=good_data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    depth = {"depth": _depth(16), "image": good_files["image"], "camera": good_files["camera"]}
    r = client.post(url, files=depth, data={"captured_at": "2026-03-03T08:00:00Z"}, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    unorg = _set(_drop(good_files, "masks"), "cloud", _unorganized_ply())
    r = client.post(url, files=unorg, data={"captured_at": "2026-03-04T08:00:00Z"}, headers=auth(farm_key))
    assert r.status_code == 202, r.text


def test_unknown_plant_is_404_and_leaves_nothing(client, settings, farm_key, tmp_path: Path):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED)
    r = client.post("/api/v1/plants/0123456789abcdef0123456789abcdef/scans", files=files, data=data,
                    headers=auth(farm_key))  # fmt: skip
    assert r.status_code == 404 and "plant" in r.json()["detail"]
    # a farm that does not create plants on upload: unknown plant_code is 404 too
    from service.db.models import Farm
    from service.db.session import session_scope
    from service.usecases.farms import create_farm

    with session_scope(settings.resolved_database_url) as s:
        farm, key = create_farm(s, "Strict farm", auto_create_plants=False)
    r = client.post("/api/v1/scans", files=files, data=dict(data, plant_code="NOPE-9"), headers=auth(key.key))
    assert r.status_code == 404 and "NOPE-9" in r.json()["detail"], r.text
    r = client.post("/api/v1/scans", files=files, data=data, headers=auth(key.key))
    assert r.status_code == 422 and "plant_code: required" in r.json()["detail"]
    assert scan_rows(settings) == 0 and leftovers(settings) == []
    with session_scope(settings.resolved_database_url) as s:
        assert s.get(Farm, farm.id) is not None


def test_8bit_masks_are_accepted_and_read_like_16bit(client, farm_key, plant_id, tmp_path: Path):
    from service.adapters.images import read_label_png

    labels16 = make_scan()[2]
    p8, p16 = tmp_path / "m8.png", tmp_path / "m16.png"
    p8.write_bytes(png_bytes(labels16.astype(np.uint8)))
    p16.write_bytes(png_bytes(labels16))
    l8, l16 = read_label_png(p8), read_label_png(p16)
    assert l8.dtype == l16.dtype == np.int32
    np.testing.assert_array_equal(l8, l16)
    assert set(np.unique(l8)) == {0, 1, 2}
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED)
    files["masks"] = ("m8.png", p8.read_bytes(), "image/png")
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text


@pytest.fixture
def small_limit_client(settings: Settings):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    small = settings.model_copy(update={"max_upload_mb": 0.05})  # 52 428 bytes per file
    with TestClient(create_app(small)) as c:
        yield c, small


def test_file_over_the_limit_is_413_and_leaves_nothing(small_limit_client, farm_key, tmp_path: Path):
    client, small = small_limit_client
    pid = client.post("/api/v1/plants", json={"code": "BIG-1"}, headers=auth(farm_key)).json()["id"]
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED)
    assert len(files["cloud"][1]) > small.max_upload_bytes  # 288 KB cloud
    r = client.post(f"/api/v1/plants/{pid}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 413, r.text
    assert (
        r.json()["detail"].startswith("cloud: file is larger than the limit") and r.json()["field"] == "cloud"
    )
    assert scan_rows(small) == 0 and leftovers(small) == []
    # small files of the same scan are under the limit: a scan without the big cloud is judged on content
    r = client.post(
        f"/api/v1/plants/{pid}/scans", files=_drop(files, "cloud"), data=data, headers=auth(farm_key)
    )
    assert r.status_code == 422 and "cloud: required" in r.json()["detail"]


def test_limit_is_enforced_while_streaming(tmp_path: Path):
    """receive_form stops reading the body as soon as a file passes the limit (never buffers it all)."""
    from service.adapters.storage import LocalStorage, TooLarge
    from service.usecases.multipart import receive_form

    storage = LocalStorage(tmp_path / "st")
    chunk = b"x" * 65536
    pulled = 0
    total_chunks = 1600  # 100 MiB if it were all read

    async def body():
        nonlocal pulled
        yield b'--B\r\nContent-Disposition: form-data; name="cloud"; filename="c.ply"\r\n\r\n'
        for _ in range(total_chunks):
            pulled += 1
            yield chunk
        yield b"\r\n--B--\r\n"

    with pytest.raises(TooLarge):
        asyncio.run(receive_form("multipart/form-data; boundary=B", body(), storage, file_fields={"cloud"},
                                 limit_bytes=1024 * 1024))  # fmt: skip
    assert pulled <= 1024 * 1024 // len(chunk) + 2  # 17 of 1600 chunks
    assert list((tmp_path / "st" / ".incoming").iterdir()) == []
