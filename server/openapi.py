"""The OpenAPI document as the API really answers, and the ``Allow`` header of 405s.

FastAPI documents a 422 as a list of validation errors; endpoints that check more than pydantic
can (an unknown task, a study definition) answer 422 with a message string instead, so the
documented ``detail`` is either. Every operation may answer 400 (a body that is not JSON, or a
``Host`` header the server does not serve). A 405 lists every method of the path in ``Allow``
(Starlette lists only those of the first route that matched the path), as documented.
"""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.openapi.utils import get_openapi
from pydantic import BeforeValidator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from coachlab.server.security import app_path


def _json_number(value: Any) -> Any:
    """Refuse what JSON Schema's integer/number does not allow but pydantic would coerce."""
    if isinstance(value, bool | str):
        raise ValueError("must be a JSON number, not a boolean or a string")
    return value


JsonInt = Annotated[int, BeforeValidator(_json_number)]
"""An integer as JSON Schema means it: 3 and 3.0 pass; true, "3" and 3.5 do not."""
JsonFloat = Annotated[float, BeforeValidator(_json_number)]
"""A number as JSON Schema means it: true and "0.5" do not pass."""

#: Documented on every operation (malformed body, unknown Host).
BAD_REQUEST = {
    "description": "Malformed request (the body is not JSON, or the Host is not served).",
    "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}},
}


def _patch(schema: dict[str, Any]) -> dict[str, Any]:
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components.setdefault(
        "ErrorOut",
        {
            "title": "ErrorOut",
            "type": "object",
            "properties": {"detail": {"title": "Detail", "type": "string"}},
            "required": ["detail"],
        },
    )
    validation = components.get("HTTPValidationError")
    if validation is not None:
        validation["properties"]["detail"] = {
            "title": "Detail",
            "anyOf": [
                {"type": "array", "items": {"$ref": "#/components/schemas/ValidationError"}},
                {"type": "string"},
            ],
        }
    for path in schema.get("paths", {}).values():
        for operation in path.values():
            operation.setdefault("responses", {}).setdefault("400", BAD_REQUEST)
    return schema


def install_openapi(app: FastAPI) -> None:
    """Replace ``app.openapi`` with the patched document and fix the ``Allow`` of 405s."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _patch(
                get_openapi(
                    title=app.title,
                    version=app.version,
                    description=app.description,
                    routes=app.routes,
                )
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    allowed: list[tuple[re.Pattern[str], set[str]]] = []

    def methods_of(path: str) -> set[str]:
        if not allowed:
            for template, item in openapi().get("paths", {}).items():
                pattern = re.escape(template)
                pattern = re.sub(r"\\\{[^/]+?\\\}", "[^/]+", pattern)
                allowed.append((re.compile(f"^{pattern}$"), {m.upper() for m in item}))
        out: set[str] = set()
        for pattern, methods in allowed:
            if pattern.match(path):
                out |= methods
        return out

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 405:
            methods = methods_of(app_path(request.scope))
            if methods:
                exc.headers = {**(exc.headers or {}), "Allow": ", ".join(sorted(methods))}
        return await http_exception_handler(request, exc)
