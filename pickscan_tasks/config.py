"""The typed configuration of a PickScan run: one section per stage, every threshold with its default.

Load it from YAML with :func:`load_config`, override single values with ``section.key=value`` strings,
and save the resolved result beside every run's outputs with :func:`dump_config`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError


class Section(BaseModel):
    """Base of every configuration section: unknown keys are errors, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class IngestParams(Section):
    """How a capture is read into the scan store."""

    chunk_frames: int = Field(32, ge=1, le=4096)
    """Frames per zarr chunk and per decoding batch; memory use grows with it (about 0.4 MB per frame at 192x256)."""

    fps: float | None = Field(None, gt=0)
    """Frame rate for layouts that do not record one (folders); Record3D captures carry their own."""

    intrinsics: tuple[float, float, float, float] | None = None
    """``(fx, fy, cx, cy)`` in pixels at the depth resolution, for posed folders without ``intrinsics.yaml``."""

    depth_scale: float | None = Field(None, gt=0)
    """Depth units per metre of 16-bit depth images in posed folders (default 1000: millimetres)."""

    imu: Path | None = None
    """IMU sidecar CSV; by default found beside a ``.r3d`` as ``<stem>.imu.csv`` or ``imu.csv``."""


class PickScanConfig(Section):
    """Every parameter of a run, by stage."""

    ingest: IngestParams = IngestParams()
    """Reading the capture."""


class ConfigError(ValueError):
    """A configuration file or override that is not valid; the message is one line for the CLI."""


def _one_line(exc: ValidationError, where: str) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    return f"{where}: {loc}: {first['msg']}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"ingest.chunk_frames=64"`` -> (``["ingest", "chunk_frames"]``, 64); values are parsed as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, value = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    return parts, yaml.safe_load(value) if value.strip() else None


def load_config(path: Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PickScanConfig:
    """Defaults, then the YAML file (if any), then ``section.key=value`` overrides, validated together."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            loaded = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read configuration ({exc.__class__.__name__})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the configuration must be a mapping of sections")
        data = loaded or {}
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text!r}: {k} is not a section")
        node[keys[-1]] = value
        where = "--set" if path is None else f"{path} with --set"
    try:
        return PickScanConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc, where)) from None


def dump_config(config: PickScanConfig, path: Path) -> None:
    """Write the resolved configuration as YAML (every value, defaults included)."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
