"""Completing the generated OpenAPI schema: every operation's error responses, documented.

FastAPI documents what a route declares; :func:`complete_openapi` fills in, for every
operation (also routes added later), what the app does anyway:

* a bare declared code (``responses={404: {}}``) gets the standard reason below;
* an operation with a path id answers **404** for an unknown id;
* an operation with parameters or a body answers **422** (FastAPI's validation error);
* an operation with a JSON or multipart body answers **400** for one that cannot be parsed;
* ``POST /api/sources``, ``PUT /api/sources/{id}/track`` and ``…/truth`` document their raw and multipart
  bodies (read from the request stream, so FastAPI cannot see them).

``tests/test_api_schema.py`` runs schemathesis against the result: every status, content type
and body the server sends must be in it.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

REASONS = {
    "400": "the body cannot be parsed (malformed JSON or multipart data)",
    "404": "unknown id, or an index outside the resource",
    "409": "the resource is not in a state for this (e.g. still computing)",
    "413": "the body is over the upload limit (VIZLOC_MAX_UPLOAD_MB)",
    "422": "an invalid parameter or body; the detail names the field or the file and line",
    "507": "the data folder's disk is full; nothing was kept",
}
_FASTAPI_DEFAULT = "Additional Response"
_ERROR = {
    "application/json": {
        "schema": {
            "type": "object",
            "properties": {"detail": {"type": "string"}},
            "required": ["detail"],
        }
    }
}

_INVALID = {  # FastAPI's field errors (a list) or the app's own reason (a string)
    "application/json": {
        "schema": {
            "type": "object",
            "properties": {
                "detail": {
                    "anyOf": [{"type": "string"}, {"type": "array", "items": {"type": "object"}}]
                }
            },
            "required": ["detail"],
        }
    }
}

UPLOAD_BODY: dict[str, Any] = {
    "required": True,
    "content": {
        "application/octet-stream": {
            "schema": {"type": "string", "format": "binary"},
            "example": "(the video file; give ?filename=drive.mp4)",
        },
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "properties": {
                    "file": {"type": "string", "format": "binary"},
                    "track": {"type": "string", "format": "binary"},
                },
                "required": ["file"],
            }
        },
    },
}
TRACK_BODY: dict[str, Any] = {
    "required": True,
    "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
}


def _complete(path: str, method: str, op: dict[str, Any]) -> None:
    responses = op.setdefault("responses", {})
    params = op.get("parameters") or []
    json_body = "application/json" in (op.get("requestBody") or {}).get("content", {})
    if path == "/api/sources" and method == "post":
        op["requestBody"] = UPLOAD_BODY
    if path in ("/api/sources/{source_id}/track", "/api/sources/{source_id}/truth") and (
        method == "put"
    ):
        op["requestBody"] = TRACK_BODY
    wanted = set()
    if any(p.get("in") == "path" for p in params):
        wanted.add("404")
    if params or op.get("requestBody"):
        wanted.add("422")
    if json_body or "multipart/form-data" in (op.get("requestBody") or {}).get("content", {}):
        wanted.add("400")
    for code in wanted:
        responses.setdefault(code, {})
    for code, resp in responses.items():
        if code in REASONS and resp.get("description") in (None, "", _FASTAPI_DEFAULT):
            resp["description"] = REASONS[code]
        if code == "422":
            resp["content"] = _INVALID
        elif code in REASONS and "content" not in resp:
            resp["content"] = _ERROR


def complete_openapi(app: FastAPI) -> None:
    """Make ``app.openapi()`` return the completed schema (built once, then cached)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            spec = generate()
            for path, ops in spec.get("paths", {}).items():
                for method, op in ops.items():
                    _complete(path, method, op)
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
