"""Loading the services' TOML configuration files into their frozen models."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from shared.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def load_toml(path: Path, model: type[M], relative_paths: tuple[str, ...] = ()) -> M:
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    for key in relative_paths:  # paths in a file are relative to the file
        if isinstance(doc.get(key), str):
            doc[key] = str((path.parent / doc[key]).resolve())
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"{path} is invalid:\n{exc}") from exc
