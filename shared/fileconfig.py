"""Configuration files: TOML into frozen models, paths inside a file relative to the file."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from shared.errors import ConfigError

M = TypeVar("M", bound=BaseModel)
#: The error type of a value that may hold a secret (a database URL's password): said without the value given.
SECRET_ERROR = "secret_value"


def _where(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _shown(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def describe_validation_error(exc: ValidationError) -> str:
    """Every problem of a pydantic validation on one line: field path, what is wrong, what to do."""
    parts = []
    for err in exc.errors(include_url=False):
        where = _where(tuple(err["loc"]))
        kind = err["type"]
        if kind == "missing":
            parts.append(f"{where} is required (add it)")
        elif kind == "extra_forbidden":
            parts.append(f"{where} is not a known key (remove it or check its spelling)")
        else:
            msg = str(err["msg"]).removeprefix("Value error, ")
            hidden = isinstance(err["input"], dict | list) or kind == SECRET_ERROR
            given = "" if hidden else f" (got {_shown(err['input'])})"
            parts.append(f"{where}: {msg}{given}")
    return "; ".join(parts)


def resolve_relative(doc: dict[str, Any], base: Path, keys: tuple[str, ...]) -> None:
    """Make ``doc[key]`` (and ``doc["bus"]["config_file"]``) absolute against ``base``, in place."""
    for key in keys:
        if isinstance(doc.get(key), str):
            doc[key] = str((base / doc[key]).resolve())
    bus = doc.get("bus")
    if isinstance(bus, dict) and isinstance(bus.get("config_file"), str):
        bus["config_file"] = str((base / bus["config_file"]).resolve())


def load_toml(path: Path, model: type[M], relative_paths: tuple[str, ...] = (),
              nested: dict[str, tuple[str, ...]] | None = None) -> M:
    """Read and validate a TOML file; ``nested`` names tables whose own keys hold relative paths."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    resolve_relative(doc, path.parent, relative_paths)
    for table, keys in (nested or {}).items():
        if isinstance(doc.get(table), dict):
            resolve_relative(doc[table], path.parent, keys)
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"{path} is invalid: {describe_validation_error(exc)}") from exc
