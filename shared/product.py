"""Products: what a unit of a given type must measure to PASS, in one TOML file per product.

A batch runs against a product (named by the station, or by the solver as the line's default); its record
names the product and the digest of its limits, so a verdict can always be traced to the limits that gave
it. A record without a product is UNRATED, never PASS. File layout (every key optional but ``name``):

    name = "mpu9250-hmc5883l"
    description = "..."
    [accel]            # SensorLimits: gain_nominal, gain_tolerance_rel (or gain = {low, high}), bias,
    [mag]              #   cross_axis_max_rel, rms_max, max_abs_residual_max, gain_sd_max_rel, bias_sd_max
    [gyro]
    [checks]           # CheckLimits: the independent checks' limits
    [writer]           # Writer: how the parameters get into the unit (for the routine's verification)
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from importlib import resources
from pathlib import Path

from pydantic import Field, ValidationError, model_validator

from shared.errors import ConfigError
from shared.fileconfig import describe_validation_error
from shared.frozen import Frozen
from shared.limits import CheckLimits, Limits, SensorLimits


class OutputLsb(Frozen):
    """How a written unit reports calibrated values: output units per count of each sensor."""

    accel: float = Field(gt=0)  # m/s^2 per count
    mag: float = Field(gt=0)  # field units per count
    gyro: float = Field(gt=0)  # deg/s per count


class Writer(Frozen):
    """What stores a calibration in a unit over its port: a Python entry point ``module:function`` (called
    with the slot's port, see ``stations/writer.py``) or a command (its arguments, with ``{port}``,
    ``{serial}`` and ``{parameters}``, a JSON file of ``UnitParameters``, replaced; the station closes the
    port while it runs). Once written, the unit reports calibrated values in ``output_lsb`` counts."""

    entry_point: str | None = Field(default=None, pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
    command: list[str] | None = Field(default=None, min_length=1)
    #: ``module:function`` that puts a unit back to raw output before its fit (a written unit tested again),
    #: called as ``function(port, serial, timeout_s)``; None: the units stream raw until written.
    raw_entry_point: str | None = Field(default=None, pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
    output_lsb: OutputLsb
    #: Longest a write may take, s.
    timeout_s: float = Field(default=10.0, gt=0)

    @model_validator(mode="after")
    def _one(self) -> Writer:
        if (self.entry_point is None) == (self.command is None):
            raise ValueError("a writer names either an entry_point (module:function) or a command, one of them")
        return self

    def describe(self) -> str:
        return self.entry_point if self.entry_point is not None else " ".join(self.command or [])


#: Check limits added after products were first hashed: left out of the digest at their default, so a
#: product that does not set them keeps its digest.
_NEW_CHECK_DEFAULTS = ("verify_field_magnitude_max_rel", "verify_gravity_angle_max_deg", "verify_dip_spread_max_deg",
                       "verify_gyro_rest_max_dps")


class Product(Frozen):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    description: str = ""
    accel: SensorLimits = SensorLimits()
    mag: SensorLimits = SensorLimits()
    gyro: SensorLimits = SensorLimits()
    checks: CheckLimits = CheckLimits()
    #: How the line writes the parameters into a unit; None: the verification applies them on the line.
    writer: Writer | None = None

    def limits(self) -> Limits:
        return Limits(accel=self.accel, mag=self.mag, gyro=self.gyro, checks=self.checks)

    def digest(self) -> str:
        """``sha256:`` of the product's canonical JSON: the same limits give the same digest on every machine."""
        doc = self.model_dump(mode="json")
        if doc["writer"] is None:
            del doc["writer"]
        defaults = CheckLimits().model_dump(mode="json")
        for key in _NEW_CHECK_DEFAULTS:
            if doc["checks"][key] == defaults[key]:
                del doc["checks"][key]
        canonical = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def parse_product(text: str, source: str) -> Product:
    try:
        return Product.model_validate(tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"product file {source} is not valid TOML: {exc}") from exc
    except ValidationError as exc:
        raise ConfigError(f"product file {source}: {describe_validation_error(exc)}") from exc


def load_product(path: Path) -> Product:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read product file {path}: {exc.strerror}; give the path of a product "
                          "TOML file (see shared/products/ for examples)") from exc
    except UnicodeDecodeError:
        raise ConfigError(f"product file {path} is not UTF-8 text; expected a TOML file") from None
    return parse_product(text, str(path))


def builtin_product(name: str) -> Product:
    """A product shipped with linecal (``shared/products/<name>.toml``), e.g. ``sim-imu`` for the simulator."""
    try:
        text = resources.files("shared.products").joinpath(f"{name}.toml").read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"no shipped product {name!r}; shipped: {', '.join(builtin_names())}") from None
    return parse_product(text, f"shared/products/{name}.toml")


def builtin_path(name: str) -> Path:
    """The file of a shipped product, for configurations that name a product file."""
    path = Path(str(resources.files("shared.products").joinpath(f"{name}.toml")))
    if not path.is_file():
        raise ConfigError(f"no shipped product {name!r}; shipped: {', '.join(builtin_names())}")
    return path


def builtin_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in resources.files("shared.products").iterdir()
                  if p.name.endswith(".toml"))
