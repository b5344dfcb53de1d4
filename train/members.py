"""The members of a population: ``--population``, ``--seeds`` and ``--grid`` parsed into :class:`Member` records
(name, grid values and seed, full config), and :func:`groups`, which sorts them into the batches that can run as
one program (:mod:`train.stacking`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from pitorch.train.config import ConfigError, apply_overrides, to_dict

__all__ = ["Member", "parse_seeds", "parse_grid", "make_members", "members_from_records", "member_fields", "groups",
           "BASE_MEMBER_FIELDS"]

BASE_MEMBER_FIELDS = ("seed",)
"""Config fields that may differ between the members of one batched population in every experiment."""


@dataclass
class Member:
    """One learner of a population: its name (its directory), the config values that set it apart (grid
    values and seed) and its full config."""

    name: str
    overrides: dict
    cfg: object


def parse_seeds(text: str) -> list[int]:
    """``"1:16"`` (1 to 16, both included), ``"1,4,9"``, or a mix such as ``"1:3,10"``."""
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            if ":" in part:
                lo, hi = (int(x) for x in part.split(":"))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ConfigError(f"--seeds must look like 1:16 (both ends included) or 1,4,9, got {text!r}") from None
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must name distinct seeds >= 0, got {text!r}")
    return seeds


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``["lr=0.5,1,2", "damping=0.05,0.1"]`` → ``{"lr": ["0.5", "1", "2"], "damping": ["0.05", "0.1"]}``."""
    grid: dict[str, list[str]] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid expects key=v1,v2,..., got {item!r}")
        key, values = item.split("=", 1)
        key = key.strip()
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise ConfigError(f"--grid {key} names no values: {item!r}")
        if key in grid:
            raise ConfigError(f"--grid {key} is given twice")
        if key == "seed":
            raise ConfigError("seeds are not a grid axis: use --seeds 1:16")
        grid[key] = vals
    return grid


def _label(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def make_members(cfg, *, population: int | None = None, seeds: list[int] | None = None,
                 grid: dict[str, list[str]] | None = None) -> list[Member]:
    """The members of ``--population P`` (seeds cfg.seed … cfg.seed + P − 1), ``--seeds`` and ``--grid``:
    one member per grid point and seed, each with its config validated (a bad grid value is a ConfigError
    naming the key and the value)."""
    if population is not None and (isinstance(population, bool) or not isinstance(population, int)
                                   or population < 1):
        raise ConfigError(f"--population must be an integer >= 1, got {population!r}")
    if seeds is None:
        seeds = list(range(cfg.seed, cfg.seed + (population or 1)))
    elif population is not None and population != len(seeds):
        raise ConfigError(f"--population {population} does not match the {len(seeds)} seeds of --seeds; give one "
                          f"of them")
    grid = grid or {}
    keys = list(grid)
    members = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point = apply_overrides(cfg, dict(zip(keys, values, strict=True)))
        for seed in seeds:
            mcfg = apply_overrides(point, {"seed": seed})
            overrides = {k: getattr(mcfg, k) for k in keys} | {"seed": seed}
            name = ",".join(f"{k}={_label(v)}" for k, v in overrides.items())
            members.append(Member(name, overrides, mcfg))
    return members


def members_from_records(cfg, records: list[dict]) -> list[Member]:
    """The members recorded as ``{"name", "overrides"}`` (``population.json``, a study's trial config), each with
    ``cfg`` and its overrides as its config."""
    return [Member(r["name"], r["overrides"], apply_overrides(cfg, r["overrides"])) for r in records]


def member_fields(cfg) -> set[str]:
    return set(BASE_MEMBER_FIELDS) | set(getattr(type(cfg), "MEMBER_FIELDS", ()))


def groups(members: list[Member]) -> list[list[int]]:
    """Indices of the members that can be stacked into one batched program: those whose configs agree in
    every field that is not a per-member value (``MEMBER_FIELDS``), in the order of their first member."""
    out: dict[tuple, list[int]] = {}
    for k, m in enumerate(members):
        free = member_fields(m.cfg)
        key = tuple(sorted((f, repr(v)) for f, v in to_dict(m.cfg).items() if f not in free))
        out.setdefault(key, []).append(k)
    return list(out.values())
