"""The growers' dashboard: a plain-JS single-page app served at ``/``.

Routes added by :func:`mount_dashboard`:

``GET /``                      the app (templates/index.html); pages are ``#/``, ``#/plants/<id>``,
                               ``#/scans/<id>``, ``#/alerts``, ``#/signin``. No secret is served: the page asks
                               for an API key and keeps it in the browser's localStorage.
``GET /static/plotly.min.js``  plotly.js, read from the installed ``plotly`` Python package (not copied here)
``GET /static/<file>``         the app's own CSS/JS (static/)

The page's own API routes (the overlay image, the farm-wide recent scans) are API routes like the others:
:mod:`service.api.routers.overlay`, drawing with :mod:`service.web.overlay`. This package imports nothing
from the API.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

HERE = Path(__file__).resolve().parent
STATIC = HERE / "static"
TEMPLATES = HERE / "templates"

# No inline scripts and nothing from other origins: the page only talks to this server.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' blob: data:; connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


@lru_cache(maxsize=1)
def plotly_js_path() -> Path:
    """Path of ``plotly.min.js`` inside the installed plotly package."""
    import plotly

    path = Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise FileNotFoundError(f"plotly.min.js not found in the plotly package at {path}")
    return path


def _index_html() -> str:
    return (TEMPLATES / "index.html").read_text(encoding="utf-8")


def mount_dashboard(app: FastAPI) -> None:
    """Add the dashboard page and its static files to ``app``."""

    @app.get("/", include_in_schema=False, response_class=HTMLResponse)
    def dashboard() -> HTMLResponse:
        return HTMLResponse(
            _index_html(),
            headers={
                "Content-Security-Policy": CSP,
                "Cache-Control": "no-cache",
                "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer",
            },
        )

    @app.get("/static/plotly.min.js", include_in_schema=False)
    def plotly_js() -> Response:
        return FileResponse(
            plotly_js_path(), media_type="text/javascript", headers={"Cache-Control": "public, max-age=86400"}
        )

    app.mount("/static", StaticFiles(directory=STATIC), name="dashboard-static")
