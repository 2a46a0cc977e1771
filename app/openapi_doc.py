"""The OpenAPI document as the service behaves: every error of every operation is
``application/problem+json`` with the :class:`app.schemas.Problem` schema.

FastAPI documents its own ``HTTPValidationError`` under ``application/json`` for 422, which is
not what the service sends; a client generated from that spec fails to parse real errors.
"""

from __future__ import annotations

from typing import Any

from singlelink.app.errors import PROBLEM_JSON
from singlelink.app.schemas import FieldError, FleetUpload, Problem

_COMMON = {
    400: "The body is not valid JSON.",
    401: "Missing or unknown API key.",
    422: "Malformed input (errors lists each field).",
    500: "Internal error; nothing was stored.",
    503: "The database is unavailable; nothing was stored. Retry after Retry-After seconds.",
}
_WITH_BODY = {
    413: "Body or batch larger than the configured limits.",
    415: "The body's media type is not one this operation takes.",
}
_REF = {"$ref": "#/components/schemas/Problem"}


def problem_only(document: dict[str, Any]) -> dict[str, Any]:
    """Rewrite ``document`` (FastAPI's) in place so errors are declared as they are sent."""
    schemas = document.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    # FleetUpload: the fleet upload's body, which the route reads itself (item by item)
    for model in (FieldError, Problem, FleetUpload):
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))
        schemas[model.__name__] = schema
    for path_item in document.get("paths", {}).values():
        for operation in path_item.values():
            _declare_errors(operation, has_body="requestBody" in operation)
    return document


def _declare_errors(operation: dict[str, Any], has_body: bool) -> None:
    responses = operation.setdefault("responses", {})
    wanted = {**_COMMON, **(_WITH_BODY if has_body else {})}
    for status, text in wanted.items():
        responses.setdefault(str(status), {"description": text})
    for status, response in responses.items():
        if status.isdigit() and int(status) >= 400:
            response["content"] = {PROBLEM_JSON: {"schema": _REF}}
