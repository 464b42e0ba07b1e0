"""Metric families made at scrape time from a service's own counters (the numbers its status already keeps),
and the names each service declares it exports (the dashboard's test holds the dashboard to them)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Literal, TypeVar

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.metrics_core import Metric

Kind = Literal["counter", "gauge", "histogram"]
_F = TypeVar("_F", CounterMetricFamily, GaugeMetricFamily)


def _family(make: type[_F], name: str, doc: str, values: Mapping[str, float] | float, label: str) -> _F:
    if not isinstance(values, Mapping):
        return make(name, doc, value=values)
    family = make(name, doc, labels=[label])
    for key, value in sorted(values.items()):
        family.add_metric([key], value)
    return family


def counter(name: str, doc: str, values: Mapping[str, float] | float, label: str = "") -> CounterMetricFamily:
    """A counter family: one value, or one per value of ``label`` (``name`` without ``_total``)."""
    return _family(CounterMetricFamily, name, doc, values, label)


def gauge(name: str, doc: str, values: Mapping[str, float] | float, label: str = "") -> GaugeMetricFamily:
    """A gauge family: one value, or one per value of ``label``."""
    return _family(GaugeMetricFamily, name, doc, values, label)


def sample_names(exported: Mapping[str, Kind]) -> set[str]:
    """The sample names a scrape shows for families of these kinds (what a PromQL query names)."""
    out: set[str] = set()
    for name, kind in exported.items():
        if kind == "counter":
            out |= {f"{name}_total", f"{name}_created"}
        elif kind == "histogram":
            out |= {f"{name}_bucket", f"{name}_sum", f"{name}_count", f"{name}_created"}
        else:
            out.add(name)
    return out


class Snapshot:
    """A collector from a function that makes the families at each scrape (the registry's custom collector)."""

    def __init__(self, make: Callable[[], Iterable[Metric]]) -> None:
        self._make = make

    def collect(self) -> Iterable[Metric]:
        return list(self._make())
