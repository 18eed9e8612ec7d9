"""Run an app on uvicorn in a background thread, on a free loopback port.

Used by ``prismad closed-loop --checkpoint`` (a local planner server) and by the tests that
need a real HTTP server; it binds 127.0.0.1 only.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager


@contextmanager
def loopback_server(app, start_timeout_s: float = 60.0, name: str = "prismad-loopback"):
    """Yield ``http://127.0.0.1:PORT`` while ``app`` is served; stop it on exit."""
    import uvicorn

    service = getattr(app.state, "service", None)
    if service is not None:  # the service's own timeouts and caps (serving/server.py)
        from serving.server import uvicorn_config

        config = uvicorn_config(app, service.config, host="127.0.0.1", port=0,
                                log_level="warning")
    else:
        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning",
                                lifespan="on", access_log=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name=name, daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not server.started:
        if time.monotonic() - t0 > start_timeout_s or not thread.is_alive():
            raise RuntimeError("the loopback server did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)


@contextmanager
def planner_server(planner, threads: int = 0):
    """The serving app for ``planner`` on uvicorn, 127.0.0.1, a free port (in a thread): the
    local server of ``prismad closed-loop --checkpoint``."""
    from serving.app import create_app
    from serving.config import ServingConfig

    cfg = ServingConfig(model="<in-process>", threads=threads, max_batch_size=1,
                        max_queue_delay_ms=0.0, warmup=True, log_level="warning",
                        request_timeout_s=300.0, max_frame_body_mb=256.0)
    app = create_app(cfg, planners=[planner])
    with loopback_server(app, name="prismad-closed-loop-server") as url:
        yield url
