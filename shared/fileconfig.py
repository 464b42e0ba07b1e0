"""Paths inside configuration files are relative to the file that names them."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def resolve_relative(doc: dict[str, Any], base: Path, keys: tuple[str, ...]) -> None:
    """Make ``doc[key]`` (and ``doc["bus"]["config_file"]``) absolute against ``base``, in place."""
    for key in keys:
        if isinstance(doc.get(key), str):
            doc[key] = str((base / doc[key]).resolve())
    bus = doc.get("bus")
    if isinstance(bus, dict) and isinstance(bus.get("config_file"), str):
        bus["config_file"] = str((base / bus["config_file"]).resolve())
