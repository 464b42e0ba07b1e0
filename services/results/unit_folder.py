"""One stored unit: the folder ``<out>/<serial>/<run id>/`` that the results store files a unit's run in, with
its record (``calibration.json``), the datasets it was fitted from (CSV), its plots and its page
(``report.html``). The results service, ``linecal results`` and the console all find and read a unit here.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from services.results.page import PAGE_FILE, PLOTS, unit_page
from services.results.plots import png_plots
from shared.atomic import fsync_dir, write_bytes_atomic
from shared.errors import DataError
from shared.records import CalibrationRecord, load_record
from shared.serials import check_run_id, check_serial

RECORD_FILE = "calibration.json"
#: Marks a folder whose plots are still to be drawn (a stop in between redraws them).
PLOTS_PENDING = ".plots-pending"
#: A unit's folder and the files in it are readable by every user (the console, a backup) but written by the
#: service alone.
UNIT_DIR_MODE = 0o755
PLOT_FILE_MODE = 0o644
#: The names of a unit's files that are shown and served: plain names, never a path or a hidden file.
FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


class UnitFolder:
    """The folder of one unit's run (it may not exist yet)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def of(cls, out: Path, serial: str, run_id: str) -> UnitFolder:
        """The unit's folder in the results directory ``out``; ``DataError`` for a serial or run id that is no
        plain name, or that would lead out of ``out``."""
        check_serial(serial)
        check_run_id(run_id)
        root = out.resolve()
        path = (root / serial / run_id).resolve()
        if root not in path.parents:
            raise DataError(f"unit serial {serial!r} / run {run_id!r} would leave the results directory")
        return cls(path)

    @property
    def record_path(self) -> Path:
        return self.path / RECORD_FILE

    def exists(self) -> bool:
        return self.record_path.is_file()

    def record(self) -> CalibrationRecord:
        return load_record(self.record_path.read_text(encoding="utf-8"))

    def file(self, name: str) -> Path | None:
        """One of the unit's files by its plain name, None if there is none (or the name is no plain name)."""
        if not FILE_NAME.fullmatch(name):
            return None
        path = (self.path / name).resolve()
        return path if path.parent == self.path.resolve() and path.is_file() else None

    def files(self) -> list[str]:
        """The names of the unit's files that are shown and served, sorted."""
        return sorted(p.name for p in self.path.iterdir() if p.is_file() and FILE_NAME.fullmatch(p.name))

    def datasets(self) -> dict[str, str]:
        """The datasets the unit was fitted from (file name -> CSV text)."""
        return {p.name: p.read_text(encoding="utf-8") for p in self.path.glob("*.csv")}

    def plots(self, accel_field: float, mag_field: float) -> dict[str, bytes]:
        """The unit's plots drawn from its datasets (name -> PNG), and its page linking them."""
        record = self.record()
        out = png_plots(record, self.datasets(), accel_field, mag_field)
        out[PAGE_FILE] = unit_page(record, out).encode("utf-8")
        return out

    def page(self, embed: bool = True, accel_field: float = 9.81, mag_field: float = 1.0) -> str:
        """The unit's page from its own files; plots not on disk (drawn with plots off) are drawn from its
        datasets with the given fields. Nothing is written to the folder."""
        record = self.record()
        images = {name: (self.path / name).read_bytes() for name, _ in PLOTS if (self.path / name).is_file()}
        if not images:
            images = png_plots(record, self.datasets(), accel_field, mag_field)
        return unit_page(record, images, embed)

    def draw(self, accel_field: float, mag_field: float) -> dict[str, bytes]:
        """Draw the plots and the page into the folder, each written atomically, then remove the pending mark;
        the files written (name -> bytes)."""
        drawn = self.plots(accel_field, mag_field)
        for name, data in drawn.items():
            write_bytes_atomic(self.path / name, data)
            os.chmod(self.path / name, PLOT_FILE_MODE)  # the atomic write's temporary file was made 0600
        return drawn

    def drawn(self) -> None:
        """The plots are filed: the pending mark goes."""
        self.give_up_plots()
        fsync_dir(self.path)

    def give_up_plots(self) -> None:
        """No plots will be drawn (they failed): the folder stops waiting for them."""
        (self.path / PLOTS_PENDING).unlink(missing_ok=True)
