"""API-key authentication: a key maps to a tenant (settings ``api_keys``).

Clients send ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``. Without a valid key the
answer is 401 (unless ``auth_required`` is false, when the tenant is ``default``). Tenants never
see each other's stations, vehicles or sessions: another tenant's id answers 404.

The documented development key works only from loopback clients unless ``api_keys`` is set
explicitly: a service reachable from the network does not answer to a key printed in the docs.
:class:`app.gate.RequestGate` applies the same check before a request's body is read.
"""

from __future__ import annotations

import ipaddress
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import (
    APIKeyHeader,
    APIKeyQuery,
    HTTPAuthorizationCredentials,
    HTTPBearer,
)

from singlelink.app.errors import ProblemError
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings

_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <API key>")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="The API key")
_api_key_query = APIKeyQuery(
    name="api_key",
    auto_error=False,
    description="The API key in the query string, accepted on the event streams only (a "
    "browser's EventSource cannot send headers). It ends up in access logs: prefer a header.",
)


class Unauthorized(ProblemError):
    def __init__(self, detail: str) -> None:
        super().__init__(401, detail)


def is_loopback(host: str | None) -> bool:
    """True for 127.0.0.0/8, ::1 and in-process test clients (no address)."""
    if host is None or host in ("testclient", "localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def dev_key_open_to_network(settings: Settings) -> bool:
    """True when ``api_keys`` was not configured: the development key is then loopback-only."""
    return "api_keys" not in settings.model_fields_set


def tenant_of_key(settings: Settings, key: str | None, client_host: str | None) -> str:
    """The tenant of an API key, or :class:`Unauthorized` with the reason."""
    if key is None:
        if not settings.auth_required:
            return "default"
        raise Unauthorized("missing API key (Authorization: Bearer <key> or X-API-Key)")
    found = settings.api_keys.get(key)
    if found is None:
        raise Unauthorized("unknown API key")
    if key == DEFAULT_DEV_KEY and dev_key_open_to_network(settings):
        if not is_loopback(client_host):
            raise Unauthorized(
                "the development key is accepted from loopback clients only; configure "
                "SINGLELINK_API_KEYS for clients on the network"
            )
    return str(found)


def key_of_headers(authorization: str | None, x_api_key: str | None) -> str | None:
    """The API key a request carries (Bearer first), or None."""
    if authorization:
        scheme, _, credentials = authorization.partition(" ")
        if scheme.lower() == "bearer" and credentials.strip():
            return credentials.strip()
    return x_api_key or None


async def tenant(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    api_key: Annotated[str | None, Depends(_api_key)],
) -> str:
    """The tenant of the request's API key."""
    key = bearer.credentials if bearer is not None else api_key
    client = request.client.host if request.client is not None else None
    return tenant_of_key(request.app.state.settings, key, client)


def is_stream_path(path: str) -> bool:
    """The event streams, the only operations that take the key as ``?api_key=``."""
    if path == "/v1/events/poses":
        return True
    parts = path.split("/")
    return len(parts) == 5 and parts[1:3] == ["v1", "vehicles"] and parts[4] == "events"


async def stream_tenant(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    api_key: Annotated[str | None, Depends(_api_key)],
    api_key_query: Annotated[str | None, Depends(_api_key_query)],
) -> str:
    """The tenant of an event stream's key: a header, else ``?api_key=``."""
    key = bearer.credentials if bearer is not None else api_key or api_key_query
    client = request.client.host if request.client is not None else None
    return tenant_of_key(request.app.state.settings, key, client)
