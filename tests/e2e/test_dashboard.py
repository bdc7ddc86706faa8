"""The growers' dashboard in a real headless browser (Debian chromium driven by Playwright).

A live server (uvicorn in a thread, embedded SQLite + in-process worker) gets five weekly scans of plant
R1-07 with two exact elliptical leaves (tests/scanfiles.py): both grow week by week, then leaf 2 shrinks
in the last week, which raises a ``leaf_shrink`` alert. Plant R2-01 gets one scan with only a coloured
organized PLY and masks (no colour image), so its scan page must say so.

Screenshots of the four pages go to docs/img/dashboard_*.png with LEAFGROW_SCREENSHOTS=1.
Without /usr/bin/chromium (or $LEAFGROW_CHROMIUM) the browser tests skip (CI=true: they fail). The route tests (tenancy of the
dashboard's API routes, OpenAPI listing) need no browser.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from service.config import Settings
from tests.scanfiles import H, W, write_files

ROOT = Path(__file__).resolve().parents[2]
# Screenshots go to docs/img only when asked (LEAFGROW_SCREENSHOTS=1), so a test run leaves the tree clean.
UPDATE_SHOTS = os.environ.get("LEAFGROW_SCREENSHOTS", "").lower() in ("1", "true", "yes")
IMG_DIR = ROOT / "docs" / "img"
CHROMIUM = Path(os.environ.get("LEAFGROW_CHROMIUM", "/usr/bin/chromium"))  # Debian chromium
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
# (leaf 1 scale, leaf 2 scale) per weekly scan: both grow, leaf 2 shrinks by ~25 % in the last week (and
# gets narrower by 20 %, as a curling leaf does: the shrink rule wants the width to drop too).
WEEKS = [(1.0, 1.0), (1.08, 1.15), (1.16, 1.3), (1.24, 1.45), (1.3, 1.08)]
WIDTH2 = [1.0, 1.0, 1.0, 1.0, 0.8]
LAUNCH_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
]


def scan_files(
    out: Path, scale1: float, scale2: float, *, width2: float = 1.0, image: bool = True
) -> dict[str, Path]:
    """Scan files whose leaf 1 has length scale ``scale1`` and leaf 2 ``scale2`` (width scale ``width2``)
    (tests/scanfiles.py), without a camera file (and without the image when ``image`` is False)."""
    files = write_files(out, (scale1, scale2), width_scale=(1.0, width2))
    del files["camera"]
    if not image:
        del files["image"]
    return files


@dataclass
class Live:
    base: str
    key: str
    other_key: str
    read_key: str
    db_url: str
    tmp: Path
    plant_id: str
    bare_plant_id: str
    scan_ids: list[str]
    bare_scan_id: str

    def get(self, path: str, key: str | None = None, **kw) -> httpx.Response:  # type: ignore[no-untyped-def]
        return httpx.get(
            self.base + path, headers={"Authorization": f"Bearer {key or self.key}"}, timeout=30, **kw
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    import uvicorn

    from service.api.app import create_app
    from service.db.migrate import upgrade
    from service.db.session import dispose_engines, session_scope
    from service.usecases.farms import create_farm, issue_key

    tmp = tmp_path_factory.mktemp("dashboard")
    url = f"sqlite:///{tmp / 'leafgrow.db'}"
    upgrade(url)
    settings = Settings(
        data_dir=tmp, database_url=url, storage_dir=tmp / "scans", upload_rate_per_minute=1000
    )
    with session_scope(url) as s:
        farm, key = create_farm(s, "Greenhouse 3")
        read_only = issue_key(s, farm, name="viewer", scopes="read")
        _, other = create_farm(s, "Someone else")
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True, name="dashboard-server")
    thread.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
    h = {"Authorization": f"Bearer {key.key}"}
    with httpx.Client(base_url=base, headers=h, timeout=30) as c:
        plant = c.post(
            "/api/v1/plants", json={"code": "R1-07", "cultivar": "Moneymaker", "location": "Row 1"}
        )
        assert plant.status_code == 201, plant.text
        bare = c.post("/api/v1/plants", json={"code": "R2-01", "cultivar": "Moneymaker", "location": "Row 2"})
        assert bare.status_code == 201, bare.text
        # Recent dates, so the plants are not overdue.
        start = time.time() - (len(WEEKS) - 1) * 7 * 86400 - 3600

        def upload(plant_id: str, files: dict[str, Path], when: float) -> str:
            stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(when))
            types = {"cloud": "application/octet-stream", "image": "image/png", "masks": "image/png"}
            r = c.post(
                f"/api/v1/plants/{plant_id}/scans",
                data={"captured_at": stamp},
                files={k: (p.name, p.read_bytes(), types[k]) for k, p in files.items()},
            )
            assert r.status_code == 202, r.text
            return str(r.json()["id"])

        scan_ids = [
            upload(plant.json()["id"], scan_files(tmp / f"w{i}", a, b, width2=w2), start + i * 7 * 86400)
            for i, ((a, b), w2) in enumerate(zip(WEEKS, WIDTH2, strict=True))
        ]
        bare_scan = upload(bare.json()["id"], scan_files(tmp / "bare", 1.0, 1.0, image=False), start)
        deadline = time.monotonic() + 60
        for sid in [*scan_ids, bare_scan]:
            while True:
                body = c.get(f"/api/v1/scans/{sid}").json()
                if body["status"] in ("done", "failed"):
                    assert body["status"] == "done", body
                    break
                assert time.monotonic() < deadline, f"scan not done: {body}"
                time.sleep(0.1)
    try:
        yield Live(
            base=base,
            key=key.key,
            other_key=other.key,
            read_key=read_only.key,
            db_url=url,
            tmp=tmp,
            plant_id=plant.json()["id"],
            bare_plant_id=bare.json()["id"],
            scan_ids=scan_ids,
            bare_scan_id=bare_scan,
        )
    finally:
        server.should_exit = True
        thread.join(timeout=20)
        dispose_engines()


# --- the dashboard's own API routes (no browser needed) ---------------------------------------------


def test_overlay_route_is_authenticated_and_farm_scoped(live: Live) -> None:
    sid = live.scan_ids[-1]
    r = live.get(f"/api/v1/scans/{sid}/overlay.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.headers["x-leafgrow-background"] == "image"
    img = np.asarray(Image.open(__import__("io").BytesIO(r.content)).convert("RGB"))
    assert img.shape[1] >= 720 and img.shape[0] * W == img.shape[1] * H  # enlarged, same aspect
    # Another farm's key sees no such scan; no key or a bad key is refused, like the API.
    assert live.get(f"/api/v1/scans/{sid}/overlay.png", key=live.other_key).status_code == 404
    assert httpx.get(f"{live.base}/api/v1/scans/{sid}/overlay.png").status_code == 401
    assert live.get(f"/api/v1/scans/{sid}/overlay.png", key="lg_not-a-key").status_code == 401
    bare = live.get(f"/api/v1/scans/{live.bare_scan_id}/overlay.png")
    assert bare.status_code == 200 and bare.headers["x-leafgrow-background"] == "none"
    recent = live.get("/api/v1/dashboard/scans").json()["items"]
    assert {s["id"] for s in recent} == {*live.scan_ids, live.bare_scan_id}
    assert live.get("/api/v1/dashboard/scans", key=live.other_key).json()["items"] == []
    assert live.get("/api/v1/dashboard/scans?active=true").json()["items"] == []


def test_overlay_draws_each_mask_in_its_leaf_colour(live: Live) -> None:
    from service.web.overlay import leaf_colour

    sid = live.scan_ids[0]
    leaves = live.get(f"/api/v1/scans/{sid}/leaves").json()["items"]
    img = np.asarray(
        Image.open(__import__("io").BytesIO(live.get(f"/api/v1/scans/{sid}/overlay.png").content)).convert(
            "RGB"
        )
    ).astype(int)
    assert len(leaves) == 2
    for lf in leaves:
        colour = np.array(leaf_colour(lf["leaf_number"], lf["label"]))
        n = int((np.abs(img - colour).sum(axis=-1) <= 3).sum())  # outline pixels in the exact colour
        assert n > 200, (lf["leaf_number"], n)


def test_dashboard_routes_are_documented(live: Live) -> None:
    schema = httpx.get(f"{live.base}/openapi.json").json()
    assert "/api/v1/scans/{scan_id}/overlay.png" in schema["paths"]
    assert "/api/v1/dashboard/scans" in schema["paths"]
    op = schema["paths"]["/api/v1/scans/{scan_id}/overlay.png"]["get"]
    assert "image/png" in op["responses"]["200"]["content"]
    page = httpx.get(live.base + "/")
    assert page.status_code == 200 and "app.js" in page.text and live.key not in page.text
    js = httpx.get(live.base + "/static/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000


# --- in the browser -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    if not CHROMIUM.exists():
        msg = f"Debian chromium not installed ({CHROMIUM}; `apt-get install -y chromium`)"
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


class Tab:
    """A browser page signed in with the farm's key that records console errors and page errors."""

    def __init__(self, browser, live: Live, key: str | None = None) -> None:  # type: ignore[no-untyped-def]
        self.shot_dir = IMG_DIR if UPDATE_SHOTS else live.tmp / "shots"
        self.ctx = browser.new_context(
            viewport={"width": 1280, "height": 900}, device_scale_factor=1, accept_downloads=True
        )
        if key is not None:
            self.ctx.add_init_script(f"localStorage.setItem('leafgrow.apiKey', {json.dumps(key)})")
        self.page = self.ctx.new_page()
        self.page.set_default_timeout(15000)
        self.errors: list[str] = []
        self.page.on(
            "console", lambda m: self.errors.append(f"console: {m.text}") if m.type == "error" else None
        )
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.live = live

    def goto(self, hash_: str) -> None:
        self.page.goto(f"{self.live.base}/{hash_}")

    def shot(self, name: str) -> None:
        self.shot_dir.mkdir(parents=True, exist_ok=True)
        path = self.shot_dir / f"dashboard_{name}.png"
        self.page.screenshot(path=str(path), full_page=True)
        assert path.stat().st_size > 10_000

    def close(self) -> None:
        self.ctx.close()


@pytest.fixture
def tab(browser, live: Live) -> Iterator[Tab]:  # type: ignore[no-untyped-def]
    t = Tab(browser, live, key=live.key)
    yield t
    t.close()
    assert t.errors == [], t.errors


@pytest.fixture
def tab_reader(browser, live: Live) -> Iterator[Tab]:  # type: ignore[no-untyped-def]
    t = Tab(browser, live, key=live.read_key)
    yield t
    t.close()
    assert t.errors == [], t.errors


@pytest.mark.browser
def test_sign_in_with_a_key(browser, live: Live) -> None:  # type: ignore[no-untyped-def]
    t = Tab(browser, live)
    try:
        t.goto("")
        t.page.wait_for_selector("#api-key")
        t.page.fill("#api-key", "lg_wrong")
        t.page.click("#signin-submit")
        t.page.wait_for_selector("text=This key was not recognised.")
        t.page.fill("#api-key", live.key)
        t.page.click("#signin-submit")
        t.page.wait_for_selector("#plants-table")
        assert t.page.evaluate("localStorage.getItem('leafgrow.apiKey')") == live.key
        assert t.page.locator("#plants-table tbody tr").count() == 2
        t.page.click("#signout")
        t.page.wait_for_selector("#api-key")
        assert t.page.evaluate("localStorage.getItem('leafgrow.apiKey')") is None
        # The failed sign-in answered 401; the browser logs that as a console error. Nothing else may fail.
        assert [e for e in t.errors if "401" not in e] == [], t.errors
    finally:
        t.close()


@pytest.mark.browser
def test_overview_lists_plants_scans_and_alerts(tab: Tab, live: Live) -> None:
    tab.goto("")
    tab.page.wait_for_selector("#plants-table")
    rows = tab.page.locator("#plants-table tbody tr")
    assert rows.count() == 2
    assert "R1-07" in rows.nth(0).inner_text() and "1 open" in rows.nth(0).inner_text()
    assert "On schedule" in rows.nth(0).inner_text()
    assert "No scans are being measured" in tab.page.locator("#in-progress").inner_text()
    assert tab.page.locator("#nav-alerts").inner_text() == "1"
    # A worker is half-way through a scan: the overview picks it up by polling, then sees it finish.
    set_scan_state(live, live.bare_scan_id, "processing", "measuring", 50.0)
    try:
        tab.page.wait_for_selector("#in-progress .progress", timeout=20000)
        assert "measuring · 50%" in tab.page.locator("#in-progress").inner_text()
        assert "R2-01" in tab.page.locator("#in-progress").inner_text()
        tab.shot("overview")
    finally:
        set_scan_state(live, live.bare_scan_id, "done", "done", 100.0)
    tab.page.wait_for_selector("#in-progress >> text=No scans are being measured", timeout=10000)


def set_scan_state(live: Live, scan_id: str, status: str, stage: str, progress: float) -> None:
    from datetime import UTC, datetime, timedelta

    from service.db.models import Scan
    from service.db.session import session_scope

    with session_scope(live.db_url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None
        scan.status, scan.stage, scan.progress = status, stage, progress
        if status == "processing":  # a live worker holds it: the service's sweeper leaves it alone
            scan.lease_owner = "test-worker"
            scan.lease_expires_at = datetime.now(UTC) + timedelta(hours=1)


@pytest.mark.browser
def test_read_only_key_cannot_acknowledge(tab_reader: Tab, live: Live) -> None:
    tab_reader.goto("#/alerts")
    tab_reader.page.wait_for_selector("[data-ack]")
    tab_reader.page.click("[data-ack]")
    tab_reader.page.wait_for_selector("text=an admin key is needed")
    assert [a["status"] for a in live.get("/api/v1/alerts").json()["items"]] == ["open"]
    # The refused POST shows up as a console error (403); nothing else may fail.
    tab_reader.errors[:] = [e for e in tab_reader.errors if "403" not in e]


@pytest.mark.browser
def test_plant_chart_has_one_series_per_leaf(tab: Tab, live: Live) -> None:
    tab.goto(f"#/plants/{live.plant_id}")
    tab.page.wait_for_selector("#growth-chart[data-state=ready][data-metric=length_mm]")
    n_leaves = len(live.get(f"/api/v1/plants/{live.plant_id}/leaves").json()["items"])
    assert n_leaves == 2
    kinds = tab.page.evaluate("document.getElementById('growth-chart').data.map(t => t.meta && t.meta.kind)")
    assert kinds.count("leaf") == n_leaves
    assert kinds.count("band") == 2 * n_leaves  # upper and lower edge of each ± sigma band
    assert kinds.count("alerts") == 1
    points = tab.page.evaluate(
        "document.getElementById('growth-chart').data"
        ".filter(t => t.meta && t.meta.kind === 'leaf').map(t => t.y.length)"
    )
    assert points == [len(WEEKS)] * n_leaves
    # The alert marker sits on leaf 2's last (shrunken) point.
    last_l2 = tab.page.evaluate(
        "document.getElementById('growth-chart').data"
        ".filter(t => t.meta && t.meta.kind === 'leaf')[1].y.slice(-1)[0]"
    )
    marker_y = tab.page.evaluate(
        "document.getElementById('growth-chart').data.find(t => t.meta && t.meta.kind === 'alerts').y"
    )
    assert marker_y == [pytest.approx(last_l2)]
    assert tab.page.locator("#leaves-table tbody tr").count() == n_leaves
    assert tab.page.locator("text=Scan history").count() == 1
    tab.shot("plant")
    for metric in ("width_mm", "area_mm2", "surface_length_mm"):
        tab.page.click(f"#metric-switch button[data-metric={metric}]")
        tab.page.wait_for_selector(f"#growth-chart[data-metric={metric}]")
        kinds = tab.page.evaluate(
            "document.getElementById('growth-chart').data.map(t => t.meta && t.meta.kind)"
        )
        assert kinds.count("leaf") == n_leaves, metric
    tab.page.click("#metric-switch button[data-metric=height]")
    tab.page.wait_for_selector("#growth-chart[data-metric=height]")
    kinds = tab.page.evaluate("document.getElementById('growth-chart').data.map(t => t.meta && t.meta.kind)")
    assert kinds == ["height"]
    with tab.page.expect_download() as dl:
        tab.page.click("#csv-download")
    csv = Path(dl.value.path()).read_text()
    assert csv.splitlines()[0].startswith("plant_code,leaf,leaf_id")
    assert len(csv.strip().splitlines()) == 1 + n_leaves * len(WEEKS)


@pytest.mark.browser
def test_scan_page_shows_overlay_and_measurements(tab: Tab, live: Live) -> None:
    sid = live.scan_ids[-1]
    tab.goto(f"#/scans/{sid}")
    assert overlay_width(tab, sid) >= 720
    rows = tab.page.locator("#scan-leaves tbody tr")
    assert rows.count() == 2
    api_leaves = live.get(f"/api/v1/scans/{sid}/leaves").json()["items"]
    assert f"{api_leaves[0]['length_mm']:.1f} mm" in rows.nth(0).inner_text()
    assert tab.page.locator("#no-image-notice").count() == 0
    tab.shot("scan")
    assert tab.page.locator("#scan-newer").count() == 0  # the newest scan
    tab.page.click("#scan-older")
    assert overlay_width(tab, live.scan_ids[-2]) >= 720
    older = live.get(f"/api/v1/scans/{live.scan_ids[-2]}/leaves").json()["items"]
    assert f"{older[1]['length_mm']:.1f} mm" in tab.page.locator("#scan-leaves tbody tr").nth(1).inner_text()
    # Only a coloured point cloud was uploaded: a notice, and the masks on a plain background.
    tab.goto(f"#/scans/{live.bare_scan_id}")
    tab.page.wait_for_selector("#no-image-notice")
    assert overlay_width(tab, live.bare_scan_id) > 0


def overlay_width(tab: Tab, scan_id: str) -> int:
    """naturalWidth of the scan page's overlay image of ``scan_id``, once it has loaded."""
    sel = f"#scan-overlay[data-scan-id='{scan_id}']"
    tab.page.wait_for_selector(sel)
    tab.page.wait_for_function("(sel) => document.querySelector(sel).complete", arg=sel)
    return int(tab.page.evaluate("(sel) => document.querySelector(sel).naturalWidth", sel))


@pytest.mark.browser
def test_acknowledge_an_alert(tab: Tab, live: Live) -> None:
    open_alerts = live.get("/api/v1/alerts?status=open").json()["items"]
    assert [a["kind"] for a in open_alerts] == ["leaf_shrink"]
    alert_id = open_alerts[0]["id"]
    tab.goto("#/alerts")
    tab.page.wait_for_selector(f"[data-ack='{alert_id}']")
    tab.shot("alerts")
    tab.page.click(f"[data-ack='{alert_id}']")
    tab.page.wait_for_selector(f".alert.acknowledged[data-alert-id='{alert_id}']")
    assert live.get("/api/v1/alerts?status=open").json()["items"] == []
    acked = live.get("/api/v1/alerts?status=acknowledged").json()["items"]
    assert [a["id"] for a in acked] == [alert_id]
    tab.page.wait_for_selector("#nav-alerts", state="hidden")


@pytest.mark.browser
def test_correct_the_tracker_from_the_plant_page(tab: Tab, live: Live) -> None:
    """Split a leaf's curve from its last scan, then merge the new leaf back: the table, the chart and the
    API follow each step (the module's data is left as it was, but for the merged-away track)."""
    leaves = live.get(f"/api/v1/plants/{live.plant_id}/leaves").json()["items"]
    first = leaves[0]
    tab.goto(f"#/plants/{live.plant_id}")
    tab.page.wait_for_selector("#growth-chart[data-state=ready]")
    tab.page.click(f"details[data-fix='{first['leaf_id']}'] summary")
    sel = f"select[data-split-from='{first['leaf_id']}']"
    last_date = tab.page.eval_on_selector(sel, "s => s.options[s.options.length - 1].value")
    tab.page.select_option(sel, last_date)
    tab.page.click(f"button[data-split='{first['leaf_id']}']")
    tab.page.wait_for_function("() => document.querySelectorAll('#leaves-table tbody tr').length === 3")
    tab.page.wait_for_selector("#growth-chart[data-state=ready]")
    after = live.get(f"/api/v1/plants/{live.plant_id}/leaves").json()["items"]
    assert len(after) == 3
    new = next(lf for lf in after if lf["leaf_id"] not in {x["leaf_id"] for x in leaves})
    assert new["observation_count"] == 1 and new["first_seen_at"][:10] == last_date[:10]
    kinds = tab.page.evaluate("document.getElementById('growth-chart').data.map(t => t.meta && t.meta.kind)")
    assert kinds.count("leaf") == 3
    # merging into a leaf seen in the same scan is refused with the API's reason
    tab.page.click(f"details[data-fix='{new['leaf_id']}'] summary")
    tab.page.select_option(f"select[data-merge-into='{new['leaf_id']}']", leaves[1]["leaf_id"])
    tab.page.click(f"button[data-merge='{new['leaf_id']}']")
    tab.page.wait_for_selector("text=both leaves were observed in the same scan")
    tab.errors[:] = [e for e in tab.errors if "409" not in e]  # the refused POST is a console error
    tab.page.select_option(f"select[data-merge-into='{new['leaf_id']}']", first["leaf_id"])
    tab.page.click(f"button[data-merge='{new['leaf_id']}']")
    tab.page.wait_for_function("() => document.querySelectorAll('#leaves-table tbody tr').length === 2")
    back = live.get(f"/api/v1/plants/{live.plant_id}/leaves").json()["items"]
    assert [(lf["leaf_id"], lf["observation_count"]) for lf in back] == [
        (lf["leaf_id"], lf["observation_count"]) for lf in leaves
    ]
