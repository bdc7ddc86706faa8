"""Dashboard routes (under ``/api/v1``, in the OpenAPI schema with the tag ``dashboard``).

``GET /api/v1/scans/{scan_id}/overlay.png``
    The scan's colour image with the measured leaf masks drawn over it (translucent fill, outline and the
    leaf's name "L3", or "#label" for an untracked mask), rendered by :func:`service.web.overlay.render_overlay`.
    Without a colour image the masks are drawn on a labelled cloud's rendered view, or on a plain
    background; the header ``X-Leafgrow-Background`` says which (``image``, ``view``, ``none``).
``GET /api/v1/dashboard/scans``
    The farm's latest scans by capture time (all plants), optionally only those still queued or processing: the
    overview's "scans in progress" list, without one request per plant.

Both use ``require("read")`` exactly like the API (Bearer key, scope ``read`` or ``admin``) and only ever
look at rows of the key's farm: another farm's scan answers 404, like ``GET /scans/{id}``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Annotated

from fastapi import APIRouter, Depends, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from service.adapters.storage import NotFound, Storage
from service.api.deps import Principal, require
from service.api.errors import not_found
from service.api.routers.scans import get_scan, scan_out
from service.api.schemas import ScanList
from service.db.repositories import scans as scans_repo
from service.web.overlay import render_overlay

router = APIRouter(tags=["dashboard"])
ReadKey = Annotated[Principal, Depends(require("read"))]


@router.get(
    "/scans/{scan_id}/overlay.png",
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "colour image with the measured leaf masks; header "
            "X-Leafgrow-Background is 'image', 'view' (a labelled cloud's rendered view) or 'none'",
        },
        404: {"description": "scan not found, or not measured yet (no label image)"},
    },
)
async def scan_overlay(scan_id: str, p: ReadKey) -> Response:
    """The scan's colour image with the detected leaf masks, outlines and leaf names drawn over it."""
    scan = get_scan(p, scan_id)  # 404 for a scan of another farm
    files = {f.kind: f for f in scan.files}
    lab_file = files.get("labels")
    if lab_file is None:
        raise not_found("label image of this scan (it has not been measured yet)")
    names = scans_repo.leaf_names(p.session, scan.id, p.farm.id)
    backgrounds = [(kind, files[kind].storage_key) for kind in ("image", "view") if kind in files]
    drawn = await run_in_threadpool(_draw, p.uow.state.storage, lab_file.storage_key, backgrounds, names)
    if drawn is None:
        raise not_found("label image of this scan (it has not been measured yet)")
    png, background = drawn
    return Response(
        png,
        media_type="image/png",
        headers={
            "Cache-Control": "private, max-age=60",
            "X-Leafgrow-Background": background,
        },
    )


def _draw(
    storage: Storage, labels_key: str, backgrounds: Sequence[tuple[str, str]], names: dict[int, tuple[str, int | None]]
) -> tuple[bytes, str] | None:
    """(PNG, background kind) drawn from the stored files (local paths from ``open_local``: temporary
    downloads on a bucket), or None when the label image is missing. The first background that exists is
    used: a labelled cloud without a camera image has its rendered view."""
    with contextlib.ExitStack() as stack:
        try:
            labels_path = stack.enter_context(storage.open_local(labels_key))
        except NotFound:
            return None
        for kind, key in backgrounds:
            try:
                image_path = stack.enter_context(storage.open_local(key))
            except NotFound:
                continue
            return render_overlay(labels_path, image_path, names), kind
        return render_overlay(labels_path, None, names), "none"


@router.get("/dashboard/scans", response_model=ScanList)
def recent_scans(
    p: ReadKey,
    active: bool = Query(False, description="only scans still queued or processing"),
    limit: int = Query(20, ge=1, le=200),
) -> ScanList:
    """The farm's newest scans over all plants (latest capture first); ``active=true``: only unfinished ones."""
    rows = scans_repo.recent_scans(p.session, p.farm.id, active=active, limit=limit)
    return ScanList(items=[scan_out(s, code) for s, code in rows])
