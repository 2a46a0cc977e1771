"""Opaque keyset cursors for the list endpoints, and their ``Link: <...>; rel="next"`` header.

A cursor is the URL-safe base64 (no padding) of the JSON array ``[list name, *last key]``: the
key of the last item of the page the client read. The next page is the items whose key is
greater, in the list's order, so items created or deleted meanwhile never shift a page (no item
is returned twice or skipped, as OFFSET would). The list name makes a cursor of one list
unusable with another. Pure functions, no I/O.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Callable, Sequence
from typing import Any, TypeVar
from urllib.parse import urlencode

from singlelink.app.errors import invalid

T = TypeVar("T")

PAGE_DEFAULT = 100
PAGE_MAX = 1000
CURSOR_MAX_CHARS = 1024


def encode_cursor(kind: str, key: Sequence[str | int | float]) -> str:
    """The cursor after the item with ``key`` in the list ``kind``."""
    text = json.dumps([kind, *key], separators=(",", ":"), allow_nan=False)
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def split_page(
    rows: Sequence[T], limit: int, kind: str, key: Callable[[T], Sequence[str | int | float]]
) -> tuple[Sequence[T], str | None]:
    """``(page, next cursor)`` of ``limit + 1`` rows fetched after the cursor: the first
    ``limit`` rows, and the cursor after the last of them when a further row exists."""
    page = rows[:limit]
    return page, encode_cursor(kind, key(page[-1])) if len(rows) > limit else None


def decode_cursor(kind: str, cursor: str | None, types: Sequence[type]) -> list[Any] | None:
    """The key in ``cursor`` (None when there is none), or a 422 naming the query parameter
    when it is not a cursor of list ``kind`` whose key parts are of ``types`` (str or float)."""
    if cursor is None:
        return None
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        value = json.loads(base64.urlsafe_b64decode(padded.encode("ascii")).decode())
    except (ValueError, UnicodeError, binascii.Error):
        value = None
    if (
        isinstance(value, list)
        and len(value) == len(types) + 1
        and value[0] == kind
        and all(_is(v, t) for v, t in zip(value[1:], types, strict=True))
    ):
        return [float(v) if t is float else v for v, t in zip(value[1:], types, strict=True)]
    raise invalid(f"cursor {cursor[:64]!r} is not one this list returned", ["query", "cursor"])


def _is(value: Any, wanted: type) -> bool:
    if wanted is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, wanted)


def next_link(path: str, query: Sequence[tuple[str, str]], cursor: str) -> str:
    """The ``Link`` header value of the next page: the same path and query with ``cursor``."""
    params = [(k, v) for k, v in query if k != "cursor"] + [("cursor", cursor)]
    return f'<{path}?{urlencode(params)}>; rel="next"'
