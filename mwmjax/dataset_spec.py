"""Per-dataset settings (`DatasetSpec`): action scale and bounds, frame rate, context spacing
and CEM's initial distribution, shipped for NWM's datasets and the built-in world in
`mwmjax/datasets.yaml` or read from a YAML file. A foundation: models, data and planning all
read a spec, and it imports nothing of theirs."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import yaml

from mwmjax.errors import MWMError

SHIPPED = Path(__file__).with_name("datasets.yaml")
SHIPPED_LABEL = "mwmjax/datasets.yaml"


@dataclass(frozen=True)
class DatasetSpec:
    """Settings of one dataset (see datasets.yaml). Hashable: usable as a jit static argument."""

    name: str
    metric_waypoint_spacing: float  # metres per action unit
    action_min: tuple[float, float] = (-2.5, -4.0)  # (dx, dy) bounds mapped to [-1, 1]
    action_max: tuple[float, float] = (5.0, 4.0)
    fps: float = 4.0  # frame rate of the stored frames
    context_spacing: int = 1  # frames between consecutive context frames
    cem_mu: tuple[float, float, float] | None = None  # CEM initial mean (dx, dy, final yaw)
    cem_var_scale: tuple[float, float, float] | None = None  # CEM initial scale
    aliases: tuple[str, ...] = ()

    def __post_init__(self):
        where = f"dataset spec {self.name!r}"
        if not self.metric_waypoint_spacing > 0:
            raise MWMError(f"{where}: metric_waypoint_spacing must be > 0, got {self.metric_waypoint_spacing}")
        if len(self.action_min) != 2 or len(self.action_max) != 2:
            raise MWMError(f"{where}: action_min and action_max must be (dx, dy) pairs")
        if not all(hi > lo for lo, hi in zip(self.action_min, self.action_max)):
            raise MWMError(f"{where}: action_max {self.action_max} must exceed action_min {self.action_min}")
        if not self.fps > 0:
            raise MWMError(f"{where}: fps must be > 0, got {self.fps}")
        if int(self.context_spacing) != self.context_spacing or self.context_spacing < 1:
            raise MWMError(f"{where}: context_spacing must be an integer >= 1, got {self.context_spacing}")
        for k in ("cem_mu", "cem_var_scale"):
            v = getattr(self, k)
            if v is not None and len(v) != 3:
                raise MWMError(f"{where}: {k} must have 3 entries (dx, dy, final yaw), got {v}")


_SPEC_FIELDS = {f.name for f in dataclasses.fields(DatasetSpec)}


def _spec_from_mapping(name: str, m: dict, source: str) -> DatasetSpec:
    if not isinstance(m, dict):
        raise MWMError(f"{source}: entry {name!r} must be a mapping of settings")
    unknown = set(m) - _SPEC_FIELDS
    if unknown:
        raise MWMError(f"{source}: entry {name!r} has unknown keys {sorted(unknown)}; allowed: {sorted(_SPEC_FIELDS - {'name'})}")
    if "metric_waypoint_spacing" not in m:
        raise MWMError(f"{source}: entry {name!r} needs metric_waypoint_spacing")
    kw = dict(m)
    kw["name"] = str(kw.get("name", name))
    for k in ("action_min", "action_max", "cem_mu", "cem_var_scale"):
        if kw.get(k) is not None:
            kw[k] = tuple(float(v) for v in kw[k])
    kw["aliases"] = tuple(str(a) for a in (kw.get("aliases") or ()))
    kw["metric_waypoint_spacing"] = float(kw["metric_waypoint_spacing"])
    if "fps" in kw:
        kw["fps"] = float(kw["fps"])
    return DatasetSpec(**kw)


def _read_yaml(path) -> dict:
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except OSError as e:
        raise MWMError(f"cannot read dataset spec file {path}: {e}") from e
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise MWMError(f"dataset spec file {path} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise MWMError(f"dataset spec file {path} must hold a mapping")
    return data


def _norm(name: str) -> str:
    return name.strip().lower().replace("-", "_")


def _pick(table: dict, name: str, source: str) -> DatasetSpec:
    specs = {k: _spec_from_mapping(k, v, source) for k, v in table.items()}
    want = _norm(name)
    for spec in specs.values():
        if want in {_norm(spec.name), *map(_norm, spec.aliases)}:
            return spec
    raise MWMError(f"unknown dataset {name!r} in {source}; known: {', '.join(sorted(specs))} (or pass a YAML file path)")


def _shipped_table() -> dict:
    return yaml.safe_load(SHIPPED.read_text())


def builtin_specs() -> dict[str, DatasetSpec]:
    """Every dataset spec shipped in mwmjax/datasets.yaml, by name."""
    return {k: _spec_from_mapping(k, v, SHIPPED_LABEL) for k, v in _shipped_table().items()}


def load_dataset_spec(name_or_path: str | os.PathLike | DatasetSpec, name: str | None = None) -> DatasetSpec:
    """A DatasetSpec by name ("scand", "recon", "tartan_drive", "sacson", "go_stanford", "sim",
    or an alias) from the shipped datasets.yaml, or from a YAML file: either one spec's settings
    (its name is `name`, the file's `name` key or the file stem) or a table of specs (`name`
    picks one; needed when it holds several)."""
    if isinstance(name_or_path, DatasetSpec):
        return name_or_path
    s = os.fspath(name_or_path)
    if s.endswith((".yaml", ".yml")) or os.path.isfile(s):
        data = _read_yaml(s)
        if "metric_waypoint_spacing" in data:
            return _spec_from_mapping(name or data.get("name") or Path(s).stem, data, s)
        if name is None:
            if len(data) != 1:
                raise MWMError(f"{s} holds several datasets ({', '.join(data)}); say which with name=")
            name = next(iter(data))
        return _pick(data, name, s)
    return _pick(_shipped_table(), s, SHIPPED_LABEL)
