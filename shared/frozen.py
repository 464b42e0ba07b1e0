"""The base of every message, record and configuration model that is never changed once made."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Frozen(BaseModel):
    """Immutable, and strict about its fields: a name nobody declared is an error, not silently dropped."""

    model_config = ConfigDict(frozen=True, extra="forbid")
