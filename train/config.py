"""Experiment configuration: one dataclass per experiment, a help string per field, TOML files and --set.

Every field carries its documentation in ``metadata["help"]`` (shown by ``python -m train --list`` and in
error messages) and, where it has one, its valid range in ``metadata["check"]``.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ConfigError", "BaseConfig", "doc", "describe", "apply_overrides", "load_toml", "parse_set",
           "to_dict", "from_dict"]


class ConfigError(ValueError):
    """A configuration that cannot run: an unknown key, a wrong type or a value out of range."""


def doc(default, help: str, check=None, choices=None):
    """A dataclass field with its documentation and an optional range check ``check(value) -> bool``."""
    return field(default=default, metadata={"help": help, "check": check, "choices": choices})


def _positive(x):
    return x > 0


def _nonneg(x):
    return x >= 0


@dataclass
class BaseConfig:
    """Fields shared by every experiment."""

    steps: int = doc(1500, "total loop steps (each step moves all `batch` worlds once)", _positive)
    seed: int = doc(1, "seed of the run's torch.Generator (worlds, actuator noise): same seed, same run", _nonneg)
    batch: int = doc(64, "B, the number of parallel worlds sharing one controller and one forward model",
                     _positive)
    device: str = doc("cpu", "torch device, e.g. cpu or cuda")
    dtype: str = doc("float64", "float64 or float32", choices=("float64", "float32"))
    warmup: int = doc(100, "steps of model learning before the controller starts to learn", _nonneg)
    update_every: int = doc(1, "take the controller's learning step every k loop steps (1: every step)",
                            _positive)
    max_abs_sensor: float = doc(1e8, "stop with an error when a sensor value exceeds this in magnitude (the "
                                     "world diverged)", _positive)
    log_every: int = doc(10, "log scalars every k steps (the only host synchronisation of the loop)", _positive)
    histogram_every: int = doc(100, "log histograms of C every k steps", _positive)
    checkpoint_every: int = doc(250, "write a checkpoint every k steps (and at the end)", _positive)
    estimator: str = doc("rls", "forward-model estimator: rls (recursive least squares), sgd, or lpz (LpzRobots' "
                                "clipped and damped SGD step)", choices=("rls", "sgd", "lpz"))
    forgetting: float = doc(0.999, "RLS forgetting factor in (0, 1]: a memory of about 1/(1-f) steps",
                            lambda x: 0 < x <= 1)
    noise_rate: float = doc(0.005, "rate of the forward model's running noise covariance D-hat "
                                   "(memory about 1/rate steps)", lambda x: 0 < x <= 1)
    lr_schedule: str = doc("cosine", "controller learning-rate schedule over the run: constant or cosine "
                                     "(to lr_final * lr)", choices=("constant", "cosine"))
    schedule_steps: int = doc(0, "loop steps the cosine schedule spans (0: steps). `--resume RUN --steps N` "
                                 "with N beyond the run's budget sets it to the original steps: the schedule "
                                 "is kept and the extra steps run at lr_final * lr", _nonneg)
    lr_final: float = doc(0.05, "final fraction of the learning rate under the cosine schedule",
                          lambda x: 0 <= x <= 1)
    max_delta: float = doc(0.05, "guard: largest accepted change ||dR||_F of the model loop per step",
                           lambda x: x > 0)
    model_lr: float = doc(0.05, "learning rate of the sgd and lpz forward-model estimators", _positive)
    actuator_noise: float = doc(0.1, "variance of the actuator noise D2 = v 1 (it also makes V and T "
                                     "identifiable: with a = C s alone they are not)", _nonneg)
    pi_decay: float = doc(0.99, "decay of the online Gaussian PI estimate of the sensor stream (info/pi_estimate)",
                          lambda x: 0 <= x < 1)


def _fields(cfg_cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cfg_cls)}


def _type_of(cfg_cls, name: str):
    hints = typing.get_type_hints(cfg_cls)
    return hints[name]


def _type_name(t) -> str:
    if typing.get_origin(t) is tuple:
        return f"tuple of {typing.get_args(t)[0].__name__}, comma-separated"
    return getattr(t, "__name__", str(t))


def describe(cfg_cls) -> list[str]:
    """One line per field: name, type, default, help."""
    lines = []
    for name, f in _fields(cfg_cls).items():
        t = _type_of(cfg_cls, name)
        tname = _type_name(t)
        many = typing.get_origin(t) is tuple
        extra = f" ({'a subset' if many else 'one'} of {', '.join(f.metadata['choices'])})" \
            if f.metadata.get("choices") else ""
        default = ",".join(map(str, f.default)) if many else repr(f.default)
        lines.append(f"  {name} ({tname}, default {default}): {f.metadata.get('help', '')}{extra}")
    return lines


def _convert_one(t, name: str, value):
    if t is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return value.lower() in ("true", "1", "yes", "on")
        raise ConfigError(f"{name} must be a boolean (true/false), got {value!r}")
    if t is int:
        if isinstance(value, bool):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            return int(str(value))
        except ValueError:
            raise ConfigError(f"{name} must be an integer, got {value!r}") from None
    if t is float:
        if isinstance(value, bool):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name} must be a number, got {value!r}") from None
        if x != x or x in (float("inf"), float("-inf")):
            raise ConfigError(f"{name} must be a finite number, got {value!r}")
        return x
    if t is str:
        return str(value)
    raise ConfigError(f"{name} has an unsupported type {t}")


def _convert(cfg_cls, name: str, value):
    """``value`` (a string from --set, a TOML or JSON value) as the field's type. A ``tuple[X, ...]`` field takes
    a comma-separated string ("tipi,dep") or a list, each item converted to X."""
    t = _type_of(cfg_cls, name)
    if typing.get_origin(t) is tuple:
        item = typing.get_args(t)[0]
        if isinstance(value, str):
            items = [v.strip() for v in value.split(",") if v.strip()]
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise ConfigError(f"{name} must be a comma-separated list of {item.__name__} values, got {value!r}")
        if not items:
            raise ConfigError(f"{name} must name at least one value, got {value!r}")
        return tuple(_convert_one(item, name, v) for v in items)
    return _convert_one(t, name, value)


def validate(cfg) -> None:
    """Check every field's range and choices; raise ConfigError naming the field, the value and what is valid."""
    for name, f in _fields(type(cfg)).items():
        value = getattr(cfg, name)
        choices = f.metadata.get("choices")
        if choices and isinstance(value, tuple):
            bad = [v for v in value if v not in choices]
            if bad or len(set(value)) != len(value):
                raise ConfigError(f"{name} must be a comma-separated subset of {', '.join(choices)} (each once), "
                                  f"got {','.join(map(str, value))!r}")
        elif choices and value not in choices:
            raise ConfigError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
        check = f.metadata.get("check")
        if check is not None and not check(value):
            raise ConfigError(f"{name} = {value!r} is out of range: {f.metadata['help']}")
    extra = getattr(cfg, "validate", None)
    if callable(extra):
        extra()


def apply_overrides(cfg, overrides: dict):
    """A copy of ``cfg`` with ``overrides`` (name → value or string) applied, converted and validated."""
    valid = _fields(type(cfg))
    changes = {}
    for key, value in overrides.items():
        if key not in valid:
            raise ConfigError(f"unknown config key {key!r} for {type(cfg).__name__}; valid keys: "
                              f"{', '.join(valid)}")
        changes[key] = _convert(type(cfg), key, value)
    new = dataclasses.replace(cfg, **changes)
    validate(new)
    return new


def parse_set(items: list[str]) -> dict[str, str]:
    """``["a=1", "b=x"]`` → ``{"a": "1", "b": "x"}``."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def load_toml(path: str | Path) -> dict:
    """A flat TOML table of config keys (an ``[experiment]`` table is flattened too)."""
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"--config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config file {str(path)!r} is not valid TOML: {exc}") from None
    flat = {}
    for k, v in data.items():
        if isinstance(v, dict):
            flat.update(v)
        else:
            flat[k] = v
    return flat


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


# Fields added after runs were saved, with the value such a run ran with: a saved config.json that lacks one
# (a run of an earlier version) resumes as it was run, not with the new default.
FORMER_VALUES = {
    "tipi_recompute_g": False,      # TiPI's g' of the emitted actions, before pimax.cpp's
    "tipi_order": "model_first",    # the model learned first until tipi_before_model (then tipi_order) existed
    "sox_order": "rule_first",      # Sox stepped before the model, the next action after it, before sox.cpp's order
    "actuation": "torque",          # every body ran on its own torque motors before servos (the swimmer's default now)
}
# Fields renamed since runs were saved: the old name and, per old value, the new field's value.
RENAMED = {"tipi_before_model": ("tipi_order", {True: "rule_first", False: "model_first"})}


def from_dict(cfg_cls, data: dict):
    """A saved config (a run's config.json) as ``cfg_cls``; see ``FORMER_VALUES`` for fields it predates and
    ``RENAMED`` for fields saved under another name."""
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    data = dict(data)
    for old, (new, values) in RENAMED.items():
        if old in data and new in fields and new not in data:
            data[new] = values[data.pop(old)]
    former = {k: v for k, v in FORMER_VALUES.items() if k in fields and k not in data}
    return apply_overrides(cfg_cls(), {**former, **data})


def dumps(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)
