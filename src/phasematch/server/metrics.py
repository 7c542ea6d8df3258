"""Prometheus metrics, one registry per app (several apps can live in one test process).

    phasematch_requests_total{route,method,status}
    phasematch_request_seconds{route,method,status}       histogram
    phasematch_engine_seconds{database,stage}             histogram, stage = embed | search
    phasematch_match_cost{database}                        histogram of the winner's total cost
    phasematch_match_batch_size                            histogram: requests embedded together
    phasematch_bundle_info{hash,format,phasematch_version} info, plus phasematch_bundle_loaded_timestamp
    phasematch_reloads_total{outcome}

With several workers each process keeps its own numbers (scrape each, or aggregate).
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

LATENCY_BUCKETS = (0.0002, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25,
                   0.5, 1.0, 2.5)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
COST_BUCKETS = (0.01, 0.03, 0.1, 0.3, 1.0, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("phasematch_requests", "HTTP requests answered",
                                ["route", "method", "status"], registry=r)
        self.latency = Histogram("phasematch_request_seconds", "HTTP request latency",
                                 ["route", "method", "status"], buckets=LATENCY_BUCKETS, registry=r)
        self.engine = Histogram("phasematch_engine_seconds", "time in the engine per request",
                                ["database", "stage"], buckets=LATENCY_BUCKETS, registry=r)
        self.cost = Histogram("phasematch_match_cost", "total cost of the best match",
                              ["database"], buckets=COST_BUCKETS, registry=r)
        self.batch = Histogram("phasematch_match_batch_size", "match requests embedded in one "
                               "encoder call", buckets=BATCH_BUCKETS, registry=r)
        self.bundle_info = Info("phasematch_bundle", "the bundle being served", registry=r)
        self.bundle_loaded = Gauge("phasematch_bundle_loaded_timestamp_seconds",
                                   "when the served bundle was loaded", registry=r)
        self.reloads = Counter("phasematch_reloads", "bundle reloads", ["outcome"], registry=r)
        self._children: dict[tuple, tuple] = {}
        self._labelled: dict[tuple, object] = {}

    def bundle(self, manifest: dict, version: str) -> None:
        self.bundle_info.info({"hash": str(version), "format": str(manifest.get("format", "")),
                               "phasematch_version": str(manifest.get("versions", {}).get("phasematch", ""))})
        self.bundle_loaded.set(time.time())

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        key = (route, method, status)
        pair = self._children.get(key)
        if pair is None:  # labels() is a dict lookup plus a lock; cache the children
            s = str(status)
            pair = (self.requests.labels(route, method, s), self.latency.labels(route, method, s))
            self._children[key] = pair
        pair[0].inc()
        pair[1].observe(seconds)

    def labelled(self, metric, *values: str):
        """metric.labels(*values), cached (the match thread observes three per request)."""
        key = (id(metric), values)  # the metrics live as long as self
        child = self._labelled.get(key)
        if child is None:
            child = self._labelled[key] = metric.labels(*values)
        return child

    def render(self) -> bytes:
        return generate_latest(self.registry)
