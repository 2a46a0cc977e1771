"""API-key authentication: a key maps to a tenant (settings ``api_keys``).

Clients send ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``. Without a valid key the
answer is 401 (unless ``auth_required`` is false, when the tenant is ``default``). Tenants never
see each other's stations, vehicles or sessions: another tenant's id answers 404.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from app.errors import ProblemError

_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <API key>")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="The API key")


class Unauthorized(ProblemError):
    def __init__(self, detail: str) -> None:
        super().__init__(401, detail)


async def tenant(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    api_key: Annotated[str | None, Depends(_api_key)],
) -> str:
    """The tenant of the request's API key."""
    settings = request.app.state.settings
    key = bearer.credentials if bearer is not None else api_key
    if key is None:
        if not settings.auth_required:
            return "default"
        raise Unauthorized("missing API key (Authorization: Bearer <key> or X-API-Key)")
    found = settings.api_keys.get(key)
    if found is None:
        raise Unauthorized("unknown API key")
    return str(found)
