"""The OpenAPI document declares errors as they are sent: problem+json with the Problem
schema, for every error response of every operation (400, 401, 415 and 422 included)."""

from __future__ import annotations


def test_every_error_response_is_a_problem(client) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "Problem" in schemas
    assert schemas["Problem"]["properties"]["errors"]["anyOf"][0]["items"] == {
        "$ref": "#/components/schemas/FieldError"
    }
    seen = 0
    for path, item in spec["paths"].items():
        for method, op in item.items():
            codes = set(op["responses"])
            assert {"400", "401", "422", "500", "503"} <= codes, (method, path)
            if "requestBody" in op:
                assert {"413", "415"} <= codes, (method, path)
            for code, response in op["responses"].items():
                if int(code) >= 400:
                    assert response["content"] == {
                        "application/problem+json": {
                            "schema": {"$ref": "#/components/schemas/Problem"}
                        }
                    }, (method, path, code)
                    seen += 1
    assert seen > 100


def test_a_real_422_matches_the_declared_schema(client) -> None:
    r = client.put("/v1/stations/A", json={"x": "far", "y": 0})
    body = r.json()
    assert r.status_code == 422 and set(body) <= {"type", "title", "status", "detail"} | {
        "instance",
        "errors",
    }
    assert all(set(e) == {"loc", "msg", "type"} for e in body["errors"])
