"""A real redis-server for the tests (benchmarks/local_redis.py): started on a free loopback
port in a temporary directory, stopped after. Debian's package ``redis-server`` (``make test``
installs it where it can); the tests that need it are skipped, saying why, only when the binary
is missing."""

from __future__ import annotations

import pytest

from benchmarks.local_redis import LocalRedis, free_port, redis_binary

__all__ = ["free_port", "redis_server", "start_redis"]


def start_redis() -> LocalRedis:
    binary = redis_binary()
    if binary is None:
        pytest.skip("redis-server is not installed (Debian: apt-get install redis-server; "
                    "`make test` installs it where it can)")
    pytest.importorskip("redis", reason="the redis client is not installed (prismad[redis])")
    return LocalRedis(binary)


@pytest.fixture(scope="module")
def redis_server():
    server = start_redis()
    try:
        yield server
    finally:
        server.stop()
