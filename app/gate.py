"""Checks made before a request's body is read: 401 without a valid API key, 415 for a body
of a media type the operation does not take.

Without this, FastAPI reads and validates the body first, so a caller without a key would learn
the validation rules (400/422 with details) before being told 401.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qs

from singlelink.app.auth import Unauthorized, is_stream_path, key_of_headers, tenant_of_key
from singlelink.app.errors import problem_response
from singlelink.app.settings import Settings

JSON_TYPES = ("application/json",)
MULTIPART = ("multipart/form-data",)
_BODY_METHODS = {"POST", "PUT", "PATCH"}


def accepted_types(path: str) -> tuple[str, ...]:
    """The media types an operation's body may have (image uploads are multipart)."""
    return MULTIPART if path.endswith("/keyframes/images") else JSON_TYPES


def media_type(content_type: str) -> str:
    return content_type.split(";", 1)[0].strip().lower()


class RequestGate:
    """ASGI middleware for ``/v1/`` requests: authentication, then the body's media type."""

    def __init__(self, app: Any, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/v1/"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        key = key_of_headers(headers.get("authorization"), headers.get("x-api-key"))
        if key is None and scope["method"] == "GET" and is_stream_path(scope["path"]):
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            key = (query.get("api_key") or [None])[0] or None
        client = scope.get("client")
        try:
            tenant_of_key(self.settings, key, client[0] if client else None)
        except Unauthorized as exc:
            await problem_response(None, 401, exc.detail)(scope, receive, send)
            return
        content_type = headers.get("content-type")
        if scope["method"] in _BODY_METHODS and content_type is not None:
            wanted = accepted_types(scope["path"])
            if media_type(content_type) not in wanted:
                detail = f"body of type {media_type(content_type)!r}; this operation takes " + (
                    " or ".join(wanted)
                )
                await problem_response(None, 415, detail)(scope, receive, send)
                return
        await self.app(scope, receive, send)
