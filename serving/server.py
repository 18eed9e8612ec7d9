"""uvicorn for ``prismad serve``: connection timeouts and caps, one place for the CLI and tests.

uvicorn closes an idle keep-alive connection after ``timeout_keep_alive`` but has no timeout
for a request's headers: a connection that sends nothing, or its headers one byte at a time
(slowloris), stays open for ever. :func:`make_protocol` adds it to uvicorn's h11 protocol: a
connection must complete a request's headers within ``header_timeout_s`` of its opening or of
its previous response, else it gets ``408`` (if it sent part of a request) and is closed.
The body has its own deadline in the app (:func:`serving.deps.read_body`, ``body_timeout_s``).
``max_connections`` is uvicorn's ``limit_concurrency`` (503 beyond); a request's headers are
limited to h11's 64 KiB.
"""

from __future__ import annotations

import logging

log = logging.getLogger("prismad.serving")

MAX_HEADER_BYTES = 64 * 1024
_408 = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
        b"content-length: 38\r\nconnection: close\r\n\r\nrequest headers not complete in time\r\n")


def make_protocol(header_timeout_s: float, on_timeout=None):
    """uvicorn's h11 protocol with a header timeout; ``on_timeout(phase)`` counts closes."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11Protocol(H11Protocol):
        _header_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def data_received(self, data: bytes) -> None:
            before = self.cycle
            super().data_received(data)
            if self.cycle is not before:  # a request's headers are complete
                self._disarm()

        def on_response_complete(self) -> None:
            before = self.cycle
            super().on_response_complete()
            idle = self.cycle is before or self.cycle is None or self.cycle.response_complete
            if idle and not self.transport.is_closing():
                self._arm()  # the next request's headers must come in time too

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.transport.is_closing():
                return
            if self.cycle is not None and not self.cycle.response_complete:
                return  # a request is being answered: its body has the app's own deadline
            partial = bool(self.conn.trailing_data[0]) or self.conn.their_state is not h11.IDLE
            if partial:
                self.transport.write(_408)
            self.transport.close()
            if on_timeout is not None:
                on_timeout("header" if partial else "idle")

    return TimedH11Protocol


def uvicorn_config(app, config, host: str | None = None, port: int | None = None, **kw):
    """The ``uvicorn.Config`` of ``app`` under a :class:`~serving.config.ServingConfig`."""
    import uvicorn

    metrics = getattr(getattr(app.state, "service", None), "metrics", None)

    def count(phase: str) -> None:
        if metrics is not None:
            metrics.connections_timed_out.labels(phase=phase).inc()

    options = dict(
        host=config.host if host is None else host, port=config.port if port is None else port,
        log_level=config.log_level, access_log=False, lifespan="on",
        http=make_protocol(config.header_timeout_s, count),
        timeout_keep_alive=config.keep_alive_timeout_s,
        limit_concurrency=config.max_connections,
        timeout_graceful_shutdown=config.graceful_shutdown_s,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES)
    options.update(kw)
    return uvicorn.Config(app, **options)
