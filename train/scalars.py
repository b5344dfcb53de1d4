"""The scalars of ``summary.json``: every variant's final values, per variant (``{variant: {tag: value}}``) or flat
under ``"{variant}/{tag}"`` keys, and the one from the other."""

from __future__ import annotations

__all__ = ["flat_scalars", "variant_scalars"]


def flat_scalars(named: dict) -> dict:
    """summary.json's ``scalars``: every variant's final values as ``"{variant}/{tag}"``, for one variant or many."""
    return {f"{v}/{k}": x for v, r in named.items() for k, x in r.items()}


def variant_scalars(flat: dict) -> dict:
    """The inverse of :func:`flat_scalars`: ``{variant: {tag: value}}`` from ``"{variant}/{tag}"`` keys (the tags
    keep their own slashes)."""
    out: dict = {}
    for key, value in flat.items():
        variant, _, tag = key.partition("/")
        out.setdefault(variant, {})[tag] = value
    return out
