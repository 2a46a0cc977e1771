"""Entity tags of estimate representations, and ``If-None-Match`` evaluation (RFC 9110 13.1.2).

A representation served from a stored estimate changes only when the estimate does (a new
estimate of the session, or another session becoming the vehicle's newest) or the session's
log grows (``latest_log_seq``); ``age_s`` moves with the clock. So the tag is weak
(``W/"..."``: the same estimate, not the same bytes) and is a digest of the estimate's
identity: session, estimated log entry, ``computed_at``, and the newest log entry. Pure
functions, no I/O.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from typing import Any

Identity = tuple[Any, ...]


def estimate_identity(
    session_id: str, log_seq: int | None, computed_at: float | None, latest_log_seq: int
) -> Identity:
    """What an estimate representation's tag is made of."""
    return (
        session_id,
        log_seq or 0,
        None if computed_at is None else repr(computed_at),
        latest_log_seq,
    )


def weak_etag(parts: Iterable[Identity], *extra: object) -> str:
    """``W/"<digest>"`` of one or more identities (a list page: every item's, in order) and
    ``extra`` (what else selects the representation, e.g. the next page's cursor)."""
    digest = hashlib.sha256(repr((tuple(parts), extra)).encode()).hexdigest()[:32]
    return f'W/"{digest}"'


def _opaque(tag: str) -> str:
    tag = tag.strip()
    return tag[2:] if tag.startswith("W/") else tag


def none_match(if_none_match: str | None, etag: str) -> bool:
    """True when ``If-None-Match`` lists ``etag`` (weak comparison) or is ``*``: the client
    has this representation (answer 304)."""
    if not if_none_match:
        return False
    candidates: Sequence[str] = [c for c in if_none_match.split(",") if c.strip()]
    if any(c.strip() == "*" for c in candidates):
        return True
    wanted = _opaque(etag)
    return any(_opaque(c) == wanted for c in candidates)
