"""Ray Serve (serving/ray_app.py): 2 replicas sharing a real Redis, sequences over HTTP, and a
replica killed (``ray.kill`` of its actor) mid-run without any sequence losing its state.

Needs the ``ray`` extra (``make test-ray`` installs it and runs this file); skipped, saying why,
where Ray or redis-server is missing.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

pytest.importorskip("ray.serve", reason="Ray Serve is not installed (pip install 'prismad[ray]'; "
                                        "make test-ray)")

import httpx  # noqa: E402
import ray  # noqa: E402
from ray import serve  # noqa: E402

from prismad.checkpoint import save_checkpoint  # noqa: E402
from prismad.planner import TorchPlanner  # noqa: E402
from serving.config import ServingConfig  # noqa: E402
from serving.ray_app import APP_NAME, build, config_from_args, deployment_options  # noqa: E402
from tests.redis_helpers import free_port, redis_server  # noqa: E402, F401 - the fixture
from tests.serving_helpers import (encoded_frame, multipart_files, plan_direct,  # noqa: E402
                                   reference_inputs)

STEP = 500_000
ATOL = 1e-4
pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def ckpt(xs_model, tmp_path_factory):
    return save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt_ray"))


@pytest.fixture(scope="module")
def ray_url(ckpt, redis_server):  # noqa: F811 - the fixture above
    port = free_port()
    # Ray Serve gives its HTTP proxy 3 readiness checks of 5 s; on a loaded 2-core machine its
    # imports alone can take longer, and the proxy is killed before it listens. The raylet that
    # ray.init starts inherits this environment.
    os.environ.setdefault("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "30")
    ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False,
             namespace="prismad-tests", configure_logging=False)
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        cfg = ServingConfig(model=str(ckpt), backend="torch", threads=1, warmup=False,
                            state_store=redis_server.url, ray_num_replicas=2,
                            ray_replica_cpus=1, max_queue_delay_ms=5, request_timeout_s=4,
                            log_level="warning")
        serve.run(build(cfg), name=APP_NAME, route_prefix="/")
        url = f"http://127.0.0.1:{port}"
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            try:
                if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        yield url
    finally:
        try:
            serve.shutdown()
        finally:
            ray.shutdown()


def replica_actors() -> list[str]:
    return sorted(a["name"] for a in ray.util.list_named_actors(all_namespaces=True)
                  if a["name"].startswith("SERVE_REPLICA::"))


def post(client, url, images, meta, tries=40):
    """The client's retry: a failed or refused frame is sent again, same timestamp."""
    last = None
    for _ in range(tries):
        try:
            r = client.post(url + "/v1/plan", files=multipart_files(images, meta))
            if r.status_code == 200:
                return r
            last = f"{r.status_code} {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.25)
    raise AssertionError(f"frame {meta} never answered: {last}")


def test_options_and_args():
    cfg = config_from_args({"model": "m", "ray_max_replicas": "4", "ray-min-replicas": "2",
                            "ray_target_ongoing_requests": "3"}, environ={})
    opts = deployment_options(cfg)
    assert opts["autoscaling_config"] == {"min_replicas": 2, "max_replicas": 4,
                                          "initial_replicas": 2, "target_ongoing_requests": 3.0}
    assert deployment_options(ServingConfig(ray_num_replicas=3))["num_replicas"] == 3
    with pytest.raises(ValueError, match="not a prismad serve option"):
        config_from_args({"modle": "x"}, environ={})


def test_two_replicas_sequences_survive_a_killed_replica(ray_url, ckpt, xs_cfg):
    assert len(replica_actors()) == 2
    n_seq, n_frames = 8, 4
    images = {s: [encoded_frame(300 + 10 * s + i) for i in range(n_frames)] for s in range(n_seq)}
    answers = {s: [None] * n_frames for s in range(n_seq)}
    served_by = set()
    done = [0]
    lock = threading.Lock()
    killed = []

    def killer():  # mid-run: once about a third of the frames are answered
        while True:
            with lock:
                if done[0] >= n_seq * n_frames // 3:
                    break
            time.sleep(0.02)
        victim = replica_actors()[0]
        ray.kill(ray.get_actor(victim, namespace="serve"), no_restart=True)
        killed.append(victim)

    def client(s):
        with httpx.Client(timeout=30) as c:
            for i in range(n_frames):
                meta = {"sequence_id": f"ray-{s}", "timestamp_us": i * STEP,
                        "sequence_start": i == 0, "command": "straight"}
                r = post(c, ray_url, images[s][i], meta)
                answers[s][i] = r.json()
                with lock:
                    served_by.add(r.headers.get("x-prismad-replica"))
                    done[0] += 1

    threads = [threading.Thread(target=killer)] + [
        threading.Thread(target=client, args=(s,)) for s in range(n_seq)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(240)
    assert killed and len(served_by - {None}) >= 2
    planner = TorchPlanner.from_checkpoint(ckpt)
    for s in range(n_seq):
        ref = plan_direct(planner, [reference_inputs(xs_cfg, im, command=2) for im in images[s]],
                          [i * STEP for i in range(n_frames)])
        for i, (body, r) in enumerate(zip(answers[s], ref)):
            seq = body["sequence"]
            assert seq["state_valid"] == (i > 0) and not seq["state_reset"], (s, i, seq)
            np.testing.assert_allclose(body["trajectory"], r["plan"][0], atol=ATOL)
    # Serve replaces the killed replica; the app keeps answering meanwhile
    assert httpx.get(ray_url + "/readyz", timeout=10).status_code == 200
