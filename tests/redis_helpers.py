"""A real redis-server for the tests: started on a free loopback port in a temporary directory,
stopped after. Debian's package ``redis-server`` (``make test`` installs it where it can); the
tests that need it are skipped, saying why, only when the binary is missing."""

from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
import time

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisServer:
    def __init__(self, binary: str):
        self.dir = tempfile.mkdtemp(prefix="prismad-redis-")
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = subprocess.Popen(
            [binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", self.dir,
             "--save", "", "--appendonly", "no", "--daemonize", "no", "--protected-mode", "yes",
             "--loglevel", "warning", "--logfile", ""],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        import redis

        self.client = redis.Redis.from_url(self.url)
        t_end = time.monotonic() + 15
        while True:
            try:
                self.client.ping()
                break
            except redis.exceptions.ConnectionError:
                if self.proc.poll() is not None or time.monotonic() > t_end:
                    err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                    self.stop()
                    raise RuntimeError(f"redis-server did not start: {err.strip()[:500]}")
                time.sleep(0.05)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stderr:
            self.proc.stderr.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def start_redis() -> RedisServer:
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.skip("redis-server is not installed (Debian: apt-get install redis-server; "
                    "`make test` installs it where it can)")
    pytest.importorskip("redis", reason="the redis client is not installed (prismad[redis])")
    return RedisServer(binary)


@pytest.fixture(scope="module")
def redis_server():
    server = start_redis()
    try:
        yield server
    finally:
        server.stop()
