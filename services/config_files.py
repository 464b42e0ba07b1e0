"""Loading the services' TOML configuration files into their frozen models."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from shared.errors import ConfigError
from shared.fileconfig import resolve_relative

M = TypeVar("M", bound=BaseModel)


def load_toml(path: Path, model: type[M], relative_paths: tuple[str, ...] = ()) -> M:
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    resolve_relative(doc, path.parent, relative_paths)
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"{path} is invalid:\n{exc}") from exc
