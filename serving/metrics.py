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
                                        "a frame's images from their wire encoding to "
                                        "model-size pixels and projections",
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
                              "timeout, rejected_queue_full, rejected, cancelled, error)",
                              ["outcome"], registry=r)
        self.expert_activations = Counter("prismad_expert_activations",
                                          "frames that executed each expert", ["expert"],
                                          registry=r)
        self.queue_depth = Gauge("prismad_queue_depth", "frames waiting for a batch", registry=r)
        self.active_sequences = Gauge("prismad_active_sequences", "sequences holding state",
                                      registry=r)
        self.ready = Gauge("prismad_ready", "1 once the model is loaded and warmed up",
                           registry=r)
        self.worker_restarts = Counter("prismad_worker_restarts", "batcher worker threads "
                                       "restarted after dying, per instance", ["instance"],
                                       registry=r)
        self.engine_healthy = Gauge("prismad_engine_healthy", "1 while every batcher is alive "
                                    "and none is stuck in one model call", registry=r)
        self.requests_in_flight = Gauge("prismad_requests_in_flight", "inference requests "
                                        "admitted (body read, decode, queue, inference)",
                                        registry=r)
        self.admission_rejected = Counter("prismad_admission_rejected", "inference requests "
                                          "refused with 503 at admission (too many in flight)",
                                          registry=r)
        self.decoded_bytes_in_flight = Gauge("prismad_decoded_bytes_in_flight", "decoded image "
                                             "bytes reserved by frames being decoded",
                                             registry=r)
        self.decode_budget_rejected = Gauge("prismad_decode_budget_rejected", "frames refused "
                                            "with 503 because the decoded-bytes budget was "
                                            "full", registry=r)
        self.connections_timed_out = Counter("prismad_connections_timed_out", "connections "
                                             "closed for sending too slowly, by phase (header, "
                                             "body)", ["phase"], registry=r)
        self.client_disconnects = Counter("prismad_client_disconnects", "requests whose client "
                                          "went away before the answer (logged as 499)",
                                          ["route"], registry=r)

    # -- engine hooks --------------------------------------------------------------------
    def bind_engine(self, engine) -> None:
        self.queue_depth.set_function(lambda: engine.queue_depth)
        self.active_sequences.set_function(lambda: engine.active_sequences)
        self.engine_healthy.set_function(lambda: float(engine.health()[0]))

    def bind_service(self, service) -> None:
        self.requests_in_flight.set_function(lambda: service.in_flight)
        budget = service.decode_budget
        self.decoded_bytes_in_flight.set_function(lambda: budget.used)
        self.decode_budget_rejected.set_function(lambda: budget.refused)

    def count_restart(self, instance) -> None:
        self.worker_restarts.labels(instance=str(instance)).inc()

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
        if status == 499:
            self.client_disconnects.labels(route=route).inc()
