"""FastAPI dependencies and helpers every protocol router shares."""

from __future__ import annotations

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from serving.errors import PayloadTooLarge
from serving.service import PlanService

_bearer = HTTPBearer(auto_error=False, description="API key (only with --api-key-file)")


def get_service(request: Request) -> PlanService:
    return request.app.state.service


async def authenticate(request: Request,
                       _: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """The API key's name ('' when the server runs without keys): the sequence namespace."""
    owner = get_service(request).owner_of(request.headers.get("authorization"))
    request.scope.setdefault("prismad.log", {})["key"] = owner or "-"
    return owner


def request_id(request: Request) -> str:
    return request.scope.get("prismad.request_id", "")


def log_field(request: Request, name: str, value) -> None:
    """Add a field to the request's log line."""
    request.scope.setdefault("prismad.log", {})[name] = value


async def read_body(request: Request, limit_bytes: int) -> bytes:
    """The body, refused with 413 as soon as it exceeds ``limit_bytes`` (declared or streamed)."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit_bytes:
        raise PayloadTooLarge(f"body of {int(declared)} bytes is over this route's limit of "
                              f"{limit_bytes} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise PayloadTooLarge(f"body is over this route's limit of {limit_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)
