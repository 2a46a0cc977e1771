"""``/``: a small page linking the API's documents and the operator map (not in the schema)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from singlelink.app import __version__

router = APIRouter(include_in_schema=False)

PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>singlelink</title>
</head>
<body>
<h1>singlelink {version}</h1>
<p>World poses of ground vehicles from stereo VO and one ranging link at a time.</p>
<ul>
<li><a href="/ui">/ui</a>: the live operator map</li>
<li><a href="/docs">/docs</a>: the API, interactive (Swagger UI)</li>
<li><a href="/redoc">/redoc</a>: the API reference (ReDoc)</li>
<li><a href="/openapi.json">/openapi.json</a>: the OpenAPI document</li>
</ul>
</body>
</html>
"""


@router.get("/", response_class=HTMLResponse)
def index() -> HTMLResponse:
    return HTMLResponse(
        PAGE.format(version=__version__),
        headers={"Content-Security-Policy": "default-src 'none'", "Cache-Control": "no-cache"},
    )
