"""RFC 9457 problem+json errors, and the handlers that turn every failure into one."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi import routing as fastapi_routing
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match


def _flat_routes(routes: list[Any]) -> Iterator[Any]:
    """Every route of the app, those of included routers too: recent FastAPI releases keep an
    included router as one route of its own (``iter_route_contexts`` lists its routes);
    earlier ones copy its routes into the app's router."""
    flatten = getattr(fastapi_routing, "iter_route_contexts", None)
    return iter(flatten(routes) if flatten is not None else routes)


PROBLEM_JSON = "application/problem+json"
RETRY_AFTER_S = 2  # what a 503 asks the client to wait, seconds
log = logging.getLogger("singlelink.app")

_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    500: "Internal server error",
    503: "Service unavailable",
}
_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    404: "not-found",
    405: "method-not-allowed",
    409: "conflict",
    413: "too-large",
    415: "unsupported-media-type",
    422: "validation",
    500: "internal",
    503: "unavailable",
}


class ProblemError(Exception):
    """An error the API reports as problem+json with this status."""

    def __init__(
        self, status: int, detail: str, *, errors: list[dict[str, Any]] | None = None
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = errors


def not_found(what: str) -> ProblemError:
    return ProblemError(404, f"{what} not found")


def invalid(detail: str, loc: list[str | int] | None = None) -> ProblemError:
    errors = [{"loc": loc, "msg": detail, "type": "value_error"}] if loc else None
    return ProblemError(422, detail, errors=errors)


def problem_response(
    request: Request | None,
    status: int,
    detail: str | None,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = problem_body(request, status, detail, errors)
    return JSONResponse(
        jsonable_encoder(body), status_code=status, media_type=PROBLEM_JSON, headers=headers
    )


def problem_body(
    request: Request | None,
    status: int,
    detail: str | None,
    errors: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The RFC 9457 problem of ``status`` (also one item's, in a fleet upload's results)."""
    body: dict[str, Any] = {
        "type": f"urn:singlelink:problem:{_SLUGS.get(status, 'error')}",
        "title": _TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = request.url.path
    if errors:
        body["errors"] = errors
    return body


def _clean_validation_errors(raw: list[Any]) -> list[dict[str, Any]]:
    cleaned = []
    for err in raw:
        item = {"loc": list(err.get("loc", ())), "msg": err.get("msg"), "type": err.get("type")}
        cleaned.append(item)
    return cleaned


def allowed_methods(request: Request) -> list[str]:
    """The methods of every route whose path matches the request's."""
    methods: set[str] = set()
    for route in _flat_routes(request.app.router.routes):
        match, _ = route.matches(request.scope)
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def install_handlers(app: FastAPI) -> None:
    """Route every error through problem+json, never a bare 500 for bad input."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.detail, exc.errors)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _clean_validation_errors(list(exc.errors()))
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(p) for p in first["loc"])
        return problem_response(request, 422, f"{where}: {first['msg']}", errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:  # every method the path has, not only one route's
            headers["Allow"] = ", ".join(allowed_methods(request))
        return problem_response(request, exc.status_code, str(exc.detail), headers=headers)

    @app.exception_handler(sa_exc.IntegrityError)
    async def _conflict(request: Request, exc: sa_exc.IntegrityError) -> JSONResponse:
        log.warning("conflicting write on %s: %s", request.url.path, exc.orig)
        return problem_response(
            request, 409, "a concurrent request changed the same object; nothing was stored, retry"
        )

    @app.exception_handler(sa_exc.DataError)
    async def _out_of_range(request: Request, exc: sa_exc.DataError) -> JSONResponse:
        log.warning("value refused by the database on %s: %s", request.url.path, exc.orig)
        return problem_response(request, 422, "a value is out of the range the database holds")

    @app.exception_handler(sa_exc.OperationalError)
    @app.exception_handler(sa_exc.InterfaceError)
    @app.exception_handler(sa_exc.TimeoutError)
    async def _unavailable(request: Request, exc: Exception) -> JSONResponse:
        log.warning("database unavailable on %s: %s", request.url.path, exc)
        return problem_response(
            request,
            503,
            "the database is unavailable; nothing was stored, retry",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(request, 500, "internal error; nothing was stored")
