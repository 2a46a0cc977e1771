"""``/ui``: the live operator map, static files shipped in the package (``app/ui/``).

The page loads nothing from outside the service (its Content-Security-Policy allows only the
service's own origin) and reads the API with the key typed into it, so the files themselves
need no key.
"""

from __future__ import annotations

import re
from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from singlelink.app.errors import not_found

router = APIRouter(include_in_schema=False)

UI_DIR = Path(str(files("singlelink.app").joinpath("ui")))
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
_ASSET = re.compile(r"^[a-z0-9][a-z0-9_.-]*$")
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
    "img-src 'self' data:; connect-src 'self'; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",  # revalidate (ETag) so a new release's files are picked up
}


def _file(name: str) -> FileResponse:
    path = UI_DIR / name
    suffix = path.suffix.lower()
    if not _ASSET.match(name) or suffix not in MEDIA_TYPES or not path.is_file():
        raise not_found(f"UI asset {name!r}")
    return FileResponse(path, media_type=MEDIA_TYPES[suffix], headers=HEADERS)


@router.get("/ui")
def ui_page() -> FileResponse:
    return _file("index.html")


@router.get("/ui/{asset}")
def ui_asset(asset: str) -> FileResponse:
    return _file(asset)
