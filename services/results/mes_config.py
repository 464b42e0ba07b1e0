"""The hand-off of every filed record to the plant's MES (the ``[mes]`` table of the results service's file)."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator

from shared.frozen import Frozen


class MesConfig(Frozen):
    #: Where each filed record is POSTed as JSON (http or https).
    url: str
    #: Seconds one push may take (connect and answer) before it counts as failed and is tried again.
    timeout_s: float = Field(default=10.0, gt=0)
    #: The first wait after a failed push (s); it doubles with every failure in a row, up to ``retry_max_s``.
    retry_first_s: float = Field(default=1.0, gt=0)
    retry_max_s: float = Field(default=300.0, gt=0)
    #: Records waiting to be pushed, one file each (survives a restart: pushes resume from it). Default: the
    #: folder ``mes-outbox`` beside the results directory.
    outbox_dir: Path | None = None
    #: Records the MES refused for good (a 4xx answer other than 408, 409, 425 and 429), each with the reason.
    #: Default: ``mes-dead-letter`` beside the results directory. Move a file back into the outbox to push it again.
    dead_letter_dir: Path | None = None

    @field_validator("url")
    @classmethod
    def _check_url(cls, url: str) -> str:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"expected an http:// or https:// URL with a host, e.g. "
                             f"\"https://mes.plant.example/api/calibrations\" (got {url!r})")
        return url

    @model_validator(mode="after")
    def _check(self) -> MesConfig:
        if self.retry_max_s < self.retry_first_s:
            raise ValueError(f"retry_max_s ({self.retry_max_s:g}) must be at least retry_first_s "
                             f"({self.retry_first_s:g})")
        return self

    def outbox(self, results_dir: Path) -> Path:
        return self.outbox_dir if self.outbox_dir is not None else results_dir.parent / "mes-outbox"

    def dead_letter(self, results_dir: Path) -> Path:
        return self.dead_letter_dir if self.dead_letter_dir is not None else results_dir.parent / "mes-dead-letter"
