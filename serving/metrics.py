"""Prometheus metrics of one server (its own registry, so several apps never collide)."""

from __future__ import annotations

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self):
        r = self.registry = CollectorRegistry()
        self.requests = Counter("prismad_requests", "HTTP requests by route and status",
                                ["route", "status"], registry=r)
        self.request_seconds = Histogram("prismad_request_duration_seconds",
                                         "HTTP request latency by route", ["route"],
                                         buckets=_LATENCY, registry=r)
        self.decode_seconds = Histogram("prismad_decode_seconds",
                                        "decode + preprocessing time per frame",
                                        buckets=_LATENCY, registry=r)
        self.queue_seconds = Histogram("prismad_queue_time_seconds",
                                       "time a frame waited for its batch", buckets=_LATENCY,
                                       registry=r)
        self.inference_seconds = Histogram("prismad_inference_seconds",
                                           "model call latency per batch", ["instance"],
                                           buckets=_LATENCY, registry=r)
        self.batch_size = Histogram("prismad_batch_size", "frames per model call",
                                    buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64),
                                    registry=r)
        self.frames = Counter("prismad_frames", "frames by outcome (ok, replayed, stale, "
                              "timeout, rejected_queue_full, error)", ["outcome"], registry=r)
        self.expert_activations = Counter("prismad_expert_activations",
                                          "frames that executed each expert", ["expert"],
                                          registry=r)
        self.queue_depth = Gauge("prismad_queue_depth", "frames waiting for a batch", registry=r)
        self.active_sequences = Gauge("prismad_active_sequences", "sequences holding state",
                                      registry=r)
        self.ready = Gauge("prismad_ready", "1 once the model is loaded and warmed up",
                           registry=r)

    # -- engine hooks --------------------------------------------------------------------
    def bind_engine(self, engine) -> None:
        self.queue_depth.set_function(lambda: engine.queue_depth)
        self.active_sequences.set_function(lambda: engine.active_sequences)

    def observe_batch(self, instance, size, seconds) -> None:
        self.batch_size.observe(size)
        self.inference_seconds.labels(instance=str(instance)).observe(seconds)

    def observe_queue(self, seconds) -> None:
        self.queue_seconds.observe(seconds)

    def count_frame(self, outcome) -> None:
        self.frames.labels(outcome=outcome).inc()

    def count_experts(self, names, active) -> None:
        counts = np.asarray(active).sum(0)
        for name, n in zip(names, counts):
            if n:
                self.expert_activations.labels(expert=name).inc(int(n))

    # -- HTTP hooks ----------------------------------------------------------------------
    def observe_request(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route=route, status=str(status)).inc()
        self.request_seconds.labels(route=route).observe(seconds)
