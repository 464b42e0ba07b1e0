"""The shipped Grafana dashboard draws what the services export: every metric its queries name is one the
solver, the results service or the console exports (each service's ``EXPORTED``, which the line's scrape test
holds to what a real scrape shows), and every exported metric is drawn somewhere."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from linecal.console.metrics import EXPORTED as CONSOLE
from services.metrics.families import sample_names
from services.results.metrics import EXPORTED as RESULTS
from services.solver.metrics import EXPORTED as SOLVER

DASHBOARD = Path(__file__).parents[2] / "deploy" / "grafana-linecal.json"
#: PromQL words that are not metric names (aggregation modifiers, set operators).
KEYWORDS = frozenset({"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless",
                      "offset"})
#: Prometheus's own series for every scrape target.
PROMETHEUS_OWN = frozenset({"up"})


def _exprs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "expr" and isinstance(value, str):
                yield value
            else:
                yield from _exprs(value)
    elif isinstance(node, list):
        for item in node:
            yield from _exprs(item)


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression selects: identifiers that are not functions (followed by ``(``),
    label matchers, grouping labels, range or keywords."""
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', expr)  # label values
    text = re.sub(r"\{[^}]*\}", "", text)  # label matchers
    text = re.sub(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", text)
    text = re.sub(r"\[[^\]]*\]", "", text)  # ranges
    text = re.sub(r"(?<![A-Za-z0-9_:])\d+(?:\.\d+)?(?:[eE][-+]?\d+)?", "0", text)  # numbers (1e-9 is no name)
    names = set()
    for m in re.finditer(r"[A-Za-z_:][A-Za-z0-9_:]*", text):
        rest = text[m.end():].lstrip()
        if rest.startswith("(") or m.group() in KEYWORDS:
            continue
        names.add(m.group())
    return names


def _dashboard_names() -> set[str]:
    return set().union(*(metric_names(e) for e in _exprs(json.loads(DASHBOARD.read_text()))))


def test_the_parser_finds_metric_names() -> None:
    assert metric_names('histogram_quantile(0.5, sum by (le) (rate(linecal_x_bucket{job=~"a|b"}[5m])))') == \
        {"linecal_x_bucket"}
    assert metric_names("a_total / clamp_min(b_count, 1e-9) * 60 and on (station) up") == {"a_total", "b_count", "up"}


def test_every_metric_the_dashboard_queries_is_exported() -> None:
    exported = sample_names(SOLVER) | sample_names(RESULTS) | sample_names(CONSOLE) | PROMETHEUS_OWN
    names = _dashboard_names()
    assert names, "no query found in the dashboard"
    assert names <= exported, f"the dashboard queries metrics nobody exports: {sorted(names - exported)}"


def test_every_exported_metric_is_drawn() -> None:
    names = _dashboard_names()
    undrawn = [family for family, kind in {**SOLVER, **RESULTS, **CONSOLE}.items()
               if not sample_names({family: kind}) & names]
    assert not undrawn, f"exported but on no panel of the dashboard: {undrawn}"


def test_the_dashboard_is_grafana_json() -> None:
    doc = json.loads(DASHBOARD.read_text())
    assert doc["uid"] == "linecal-line" and doc["panels"]
    ids = [p["id"] for p in doc["panels"]]
    assert len(ids) == len(set(ids))
    for p in doc["panels"]:
        if p["type"] != "row":
            assert p["targets"] and all(t["expr"] for t in p["targets"]), p["title"]
