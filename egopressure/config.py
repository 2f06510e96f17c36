"""The pipeline config: one typed section per stage, plus runtime settings.

```python
cfg = load_config("my.yaml", overrides=["pose.lr=0.003"])
cfg.pose.lr            # typed
cfg.section("pose")    # the stage config that goes into the pose stage key
```

Sources, later ones win: the defaults (identical to `configs/default.yaml`),
a named preset (`configs/presets/<name>.yaml`), a YAML file, `--set
key.path=value` overrides (values parsed as YAML). Unknown keys and wrong types
are errors that name the dotted key. `runtime` holds how to run (workers,
tracking URI, device): it is never part of a stage key.

`assets` (the hand model, the rig's obstacle boxes, the model files) is set
once, at the top level: every stage that reads it gets it as its section's
`assets` field (`SHARED_SECTIONS`), so it is part of each of their stage
keys; and β-calibration fits with the `pose` section. Those fields are
derived: they are not written in the YAML, and setting them under a stage is
an error that names the top-level key.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from egopressure.assets import AssetsConfig
from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.fit.config import CalibrationConfig, PoseConfig, ShapeConfig
from egopressure.init.config import InitConfig
from egopressure.io.ingest import IngestConfig
from egopressure.io.release import ExportConfig
from egopressure.qa.config import QaConfig
from egopressure.sync.config import SyncConfig
from egopressure.tracking.config import TrackingConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""The shipped configs (package data; `configs/` at the repository root links here)."""


class ConfigError(ValueError):
    """A config source is invalid; the message names the key."""


STAGE_TIMEOUT_S: dict[str, float | None] = {"default": 3600.0, "init": 5 * 3600.0, "calibration": 5 * 3600.0,
                                             "pose": 5 * 3600.0, "shape": 5 * 3600.0}
"""Default `runtime.stage_timeout_s`: an hour for the light stages, five for the fitting ones."""


class RuntimeConfig(ConfigBase):
    """How to run: never part of any stage key."""

    dask_address: str | None = None
    """Address of an existing Dask scheduler (tcp://host:8786, or tls://host:8786 with
    `dask_tls`); None starts a LocalCluster."""
    dask_tls: str | None = None
    """Folder with the Dask client's TLS credentials for a tls:// `dask_address`: ca.pem,
    cert.pem, key.pem (`python -m deployments.slurm --tls-dir` writes them); None: no TLS."""
    n_workers: int = 2
    """LocalCluster workers."""
    threads_per_worker: int = 1
    """Threads per LocalCluster worker."""
    processes: bool | None = None
    """LocalCluster worker processes (True) or threads (False); None: processes
    only when a Prefect API server is configured (ephemeral Prefect and process
    workers do not mix)."""
    mlflow_tracking_uri: str | None = None
    """MLflow tracking URI; None: sqlite:///<workspace>/mlflow.db."""
    mlflow_experiment: str = "egopressure"
    """MLflow experiment name."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Torch device for the fitting and learning stages. cuda: the fitting stages also ask
    Dask for resource GPU=1 (they run only on workers started with `--resources GPU=N`);
    auto and cpu ask for nothing (auto: a task uses the GPU its worker sees, if any)."""
    torch_threads: int | None = None
    """torch.set_num_threads per task; None: each task takes its Dask worker's share of the
    cores it may use (CPU affinity / the task slots of the workers on that host, at least 1)."""
    task_retries: int = 1
    """Prefect retries per stage task (a lost worker is retried)."""
    stage_timeout_s: dict[str, float | None] = Field(default_factory=lambda: dict(STAGE_TIMEOUT_S))
    """Wall seconds one attempt of a stage task may run before Prefect fails it (then retried,
    `task_retries`), by stage name; `default` for the stages not named; null: no limit. The
    defaults allow a 30 s sequence (900 frames) at 5 s per frame on a CPU."""

    @field_validator("stage_timeout_s", mode="after")
    @classmethod
    def _over_the_defaults(cls, given: dict[str, float | None]) -> dict[str, float | None]:
        """Setting one stage's timeout keeps the others' defaults (null removes one)."""
        return {**STAGE_TIMEOUT_S, **given}

    @model_validator(mode="after")
    def _known_stage_timeouts(self) -> "RuntimeConfig":
        from egopressure.stages.registry import STAGES

        for name, seconds in self.stage_timeout_s.items():
            if name != "default" and name not in STAGES:
                raise ValueError(f"runtime.stage_timeout_s.{name}: no such stage (stages: {', '.join(STAGES)}; "
                                 "or `default`)")
            if seconds is not None and not seconds > 0:
                raise ValueError(f"runtime.stage_timeout_s.{name}: {seconds} s; a timeout must be > 0 s, or null")
        return self

    def stage_timeout(self, stage: str) -> float | None:
        """The timeout of stage `stage`, seconds (None: none)."""
        return self.stage_timeout_s.get(stage, self.stage_timeout_s.get("default"))


SHARED_SECTIONS: dict[str, tuple[str, ...]] = {
    "init": ("assets",), "pose": ("assets",), "calibration": ("pose",), "shape": ("assets",),
    "qa": ("assets",), "export": ("assets",),
}
"""Stage section -> its fields that are pipeline sections (derived, never set under the stage)."""


class PipelineConfig(ConfigBase):
    """Every stage's config."""

    ingest: IngestConfig = Field(default_factory=IngestConfig)
    sync: SyncConfig = Field(default_factory=SyncConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    init: InitConfig = Field(default_factory=InitConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    pose: PoseConfig = Field(default_factory=PoseConfig)
    shape: ShapeConfig = Field(default_factory=ShapeConfig)
    qa: QaConfig = Field(default_factory=QaConfig)
    export: ExportConfig = Field(default_factory=ExportConfig)
    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The hand model, the rig's obstacle boxes and the model files, shared by the stages that read them."""
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)

    @model_validator(mode="after")
    def _share_sections(self) -> "PipelineConfig":
        """Hand each stage section the pipeline's sections it reads (`SHARED_SECTIONS`, in that order:
        pose gets its assets before calibration gets pose)."""
        for name, fields in SHARED_SECTIONS.items():
            section = getattr(self, name)
            shared = {f: getattr(self, f) for f in fields}
            if any(getattr(section, f) != v for f, v in shared.items()):
                object.__setattr__(self, name, section.model_copy(update=shared))  # frozen: set once, here
        return self

    @model_validator(mode="after")
    def _calibration_frames_initialized(self) -> "PipelineConfig":
        k, m = self.init.calibration_frame_stride, self.calibration.frame_stride
        if m % k:
            raise ValueError(f"calibration.frame_stride={m} fits frames that init.calibration_frame_stride={k} "
                             f"leaves uninitialized: it must be a multiple of it")
        return self

    def section(self, name: str) -> ConfigBase:
        """One stage's config (what its stage key hashes)."""
        if name not in type(self).model_fields:
            raise ConfigError(f"unknown config section {name!r}; sections: {', '.join(type(self).model_fields)}")
        return getattr(self, name)

    def stage_hashes(self) -> dict[str, str]:
        """Content hash of every stage section (runtime excluded)."""
        return {n: getattr(self, n).content_hash() for n in type(self).model_fields if n != "runtime"}


def parse_override(item: str) -> tuple[list[str], Any]:
    """`"pose.lr=0.003"` -> (["pose", "lr"], 0.003); the value is parsed as YAML."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like key.path=value")
    key, value = item.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {item!r} has an empty key")
    try:
        parsed = yaml.safe_load(value) if value.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {key!r}: value {value!r} is not valid YAML ({exc})") from None
    return path, parsed


def _set_path(data: dict, model: type[ConfigBase], path: list[str], value: Any, full: str) -> None:
    node, cls = data, model
    for i, part in enumerate(path):
        fields = cls.model_fields if cls is not None else None
        if fields is not None and part not in fields:
            where = ".".join(path[:i]) or "the config"
            raise ConfigError(f"unknown config key {full!r}: {where} has no field {part!r} "
                              f"(fields: {', '.join(fields)})")
        if i == len(path) - 1:
            node[part] = value
            return
        ann = fields[part].annotation if fields is not None else None
        cls = ann if isinstance(ann, type) and issubclass(ann, ConfigBase) else None
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child


def _merge(base: dict, update: Mapping) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def _check_shared(path: list[str], source: str) -> None:
    """A user may not set a derived field (`SHARED_SECTIONS`): it would be overwritten."""
    if len(path) >= 2 and path[1] in SHARED_SECTIONS.get(path[0], ()):
        rest = ".".join(path[2:])
        raise ConfigError(f"{source}: config key {'.'.join(path)!r} is the pipeline's {path[1]!r} section, shared by "
                          f"every stage that reads it: set {path[1] + ('.' + rest if rest else '')!r} instead")


def _check_keys(data: Mapping, model: type[ConfigBase], prefix: str, source: str) -> None:
    for k, v in data.items():
        _check_shared(f"{prefix}{k}".split("."), source)
        if k not in model.model_fields:
            full = f"{prefix}{k}"
            raise ConfigError(f"{source}: unknown config key {full!r} "
                              f"(fields of {prefix.rstrip('.') or 'the config'}: {', '.join(model.model_fields)})")
        ann = model.model_fields[k].annotation
        if isinstance(v, Mapping) and isinstance(ann, type) and issubclass(ann, ConfigBase):
            _check_keys(v, ann, f"{prefix}{k}.", source)


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path}: invalid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be a mapping")
    return data


def load_config(path: str | Path | None = None, overrides: Iterable[str] = (), preset: str | None = None,
                base: Mapping | None = None) -> PipelineConfig:
    """Build the pipeline config from defaults, a preset, a YAML file and overrides."""
    data: dict = dict(base or {})
    if preset:
        p = CONFIG_DIR / "presets" / f"{preset}.yaml"
        if not p.is_file():
            known = sorted(q.stem for q in (CONFIG_DIR / "presets").glob("*.yaml"))
            raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(known) or 'none'})")
        layer = _read_yaml(p)
        _check_keys(layer, PipelineConfig, "", str(p))
        data = _merge(data, layer)
    if path is not None:
        layer = _read_yaml(Path(path))
        _check_keys(layer, PipelineConfig, "", str(path))
        data = _merge(data, layer)
    for item in overrides:
        keys, value = parse_override(item)
        _check_shared(keys, "--set")
        _set_path(data, PipelineConfig, keys, value, ".".join(keys))
    return validate_config(data)


def validate_config(data: Mapping) -> PipelineConfig:
    """Validate a (nested) mapping; errors name the dotted key."""
    try:
        return PipelineConfig.model_validate(dict(data))
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"])
            if err["type"] == "extra_forbidden":
                lines.append(f"unknown config key {key!r}")
            else:
                lines.append(f"config key {key!r}: {err['msg']} (got {err.get('input')!r})")
        raise ConfigError("; ".join(lines)) from None


def config_to_yaml(cfg: PipelineConfig) -> str:
    """The resolved config as YAML (saved next to every run), without the derived fields."""
    return yaml.safe_dump(cfg.model_dump(mode="json", exclude={k: set(v) for k, v in SHARED_SECTIONS.items()}),
                          sort_keys=False)


def default_config_yaml() -> str:
    header = ("# Default pipeline config. Generated from egopressure/config.py "
              "(`egopressure config --defaults > configs/default.yaml`); a test keeps them equal.\n")
    return header + config_to_yaml(PipelineConfig())


__all__ = ["ConfigError", "PipelineConfig", "RuntimeConfig", "SHARED_SECTIONS", "canonical_json", "config_to_yaml", "content_hash",
           "default_config_yaml", "load_config", "parse_override", "validate_config"]
