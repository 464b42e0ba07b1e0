"""A service's metrics endpoint over real HTTP on loopback: the registry's text, liveness and readiness that
say why not, and a port already taken refused with what to change."""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest
from prometheus_client import CollectorRegistry, Counter

from services.metrics.config import MetricsConfig
from services.metrics.endpoint import MetricsEndpoint
from shared.errors import ConfigError
from tests.services.metrics.http_get import http_get


def test_metrics_health_and_readiness() -> None:
    registry = CollectorRegistry()
    Counter("linecal_test_things", "things", registry=registry).inc(3)
    state = {"dead": "", "missing": ["its bus session reaches no router (is the router running?)"]}
    ep = MetricsEndpoint(MetricsConfig(enabled=True), registry, lambda: state["dead"], lambda: state["missing"],
                         "test service")
    try:
        assert ep.url.startswith("http://127.0.0.1:") and ep.port > 0  # loopback by default, any free port
        status, text = http_get(ep.url + "metrics")
        assert status == 200 and "linecal_test_things_total 3.0" in text
        assert http_get(ep.url + "healthz") == (200, "ok\n")
        status, text = http_get(ep.url + "readyz")
        assert status == 503 and "reaches no router" in text
        state["missing"] = []
        assert http_get(ep.url + "readyz") == (200, "ready\n")
        state["dead"] = "its batch thread died"
        assert http_get(ep.url + "healthz") == (503, "not alive: its batch thread died\n")
        assert http_get(ep.url + "other")[0] == 404
        with urllib.request.urlopen(urllib.request.Request(ep.url + "readyz", method="HEAD"), timeout=30) as r:
            assert r.status == 200 and r.read() == b""  # a probe that looks at the status only
        with pytest.raises(ConfigError, match=r"cannot serve its metrics on 127\.0\.0\.1:\d+: .*choose another `port`"):
            MetricsEndpoint(MetricsConfig(enabled=True, port=ep.port), registry, lambda: "", list, "second service")
    finally:
        ep.close()


def test_an_ipv6_loopback_address() -> None:
    ep = MetricsEndpoint(MetricsConfig(enabled=True, host="::1"), CollectorRegistry(), lambda: "", list, "test")
    try:
        assert ep.url.startswith("http://[::1]:")
        assert http_get(ep.url + "healthz") == (200, "ok\n")
    finally:
        ep.close()
