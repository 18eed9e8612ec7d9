"""Errors the engine and the adapters raise; each carries its HTTP status.

Every protocol adapter (native ``/v1``, KServe ``/v2``, NeuroNCAP) maps these to its own error
body, so the status codes mean the same thing on every route.
"""

from __future__ import annotations


class ServingError(Exception):
    status = 500

    def __init__(self, message: str, *, headers: dict | None = None):
        super().__init__(message)
        self.message = message
        self.headers = headers or {}


class BadRequest(ServingError):
    """Malformed input that is not a schema violation: undecodable image, wrong parts."""

    status = 400


class Unauthorized(ServingError):
    status = 401


class NotFound(ServingError):
    status = 404


class StaleFrame(ServingError):
    """A frame older than the last frame its sequence applied."""

    status = 409


class RequestTimeout(ServingError):
    """The client sent its headers or body too slowly (the connection is closed)."""

    status = 408


class PayloadTooLarge(ServingError):
    status = 413


class UnsupportedMediaType(ServingError):
    status = 415


class InvalidFrame(ServingError):
    """A frame that fails the schema or the tensor interface (names the field)."""

    status = 422


class UnprocessableResult(ServingError):
    """The model's answer for a frame is not finite: the frame is outside what it handles."""

    status = 422


class TooManySequences(ServingError):
    status = 429


class Overloaded(ServingError):
    """The queue is full (or the model is not ready): retry later."""

    status = 503

    def __init__(self, message: str, retry_after_s: int = 1):
        super().__init__(message, headers={"Retry-After": str(max(1, int(retry_after_s)))})


class DeadlineExceeded(ServingError):
    status = 504


class ClientGone(ServingError):
    """The client closed the connection before its answer (nginx's 499; never sent)."""

    status = 499
