"""The floors of the body experiments and a rule judged against them: the best of the random baselines that ran in
each measure (:func:`floor_report`), the claims that a rule clears its targets against it (:func:`claim_lines`)
and whether it does so in one seed (:func:`seed_success`, what a study of ``python -m train.defaults`` counts)."""

from __future__ import annotations

from pitorch.train.experiments.common import Claim, as_number

__all__ = ["RULES", "FLOORS", "BODY_VARIANTS", "MEASURES", "floor_report", "claim_lines", "seed_success"]

RULES = ("tipi", "dep", "sox", "linearized")
"""The variants that learn."""
FLOORS = ("uniform", "colored", "pink", "random")
"""The random baselines whose best is the floor of each measure (those that ran; each experiment names the ones
it runs by default, ``BodyConfig.FLOORS``)."""
BODY_VARIANTS = RULES + ("initial",) + FLOORS
MEASURES = ("world/speed", "world/coverage", "world/upright", "world/joint_spread", "world/effector_coverage")
"""The measures of behaviour judged against the floor (upright: the larger, the better, as the others)."""
_NAMES = {"tipi": "TiPI", "dep": "DEP", "sox": "Sox", "linearized": "the linearized-PI rule"}


def floor_report(cfg, results) -> dict:
    """The floor of each measure (the best of the random baselines that ran, and which it was) and every
    variant's ratio to it, for summary.json: ``{"floor": {measure: {"value", "variant"}}, "to_floor": {variant:
    {measure: ratio}}}``; empty where no floor ran."""
    floors = [v for v in FLOORS if v in results]
    if not floors:
        return {}
    floor, ratios = {}, {}
    for tag in MEASURES:
        values = {v: as_number(results[v].get(tag)) for v in floors if tag in results[v]}
        if not values:
            continue
        best = max(values, key=values.get)
        floor[tag] = {"value": values[best], "variant": best}
        for v, r in results.items():
            if tag in r and values[best] > 0:
                ratios.setdefault(v, {})[tag] = as_number(r[tag]) / values[best]
    return {"floor": floor, "to_floor": ratios}


_TARGET_FIELDS = {"world/speed": "target_speed", "world/coverage": "target_coverage",
                  "world/joint_spread": "target_spread", "world/effector_coverage": "target_effector"}
"""Each measure judged by its ratio to the floor, and the config field of its target."""


def clears(cfg, results, rule: str, tag: str, report: dict) -> tuple[bool, float]:
    """Whether ``rule`` clears its target in the measure ``tag`` (one that it logged): its ratio to the floor of
    ``report`` (:func:`floor_report`; a floor of 0, where no random controller moved at all, is beaten by any motion
    of the rule's and by none without it) at least the target and above 1; or its upright fraction at least
    ``target_upright``. Returns (holds, the ratio or the upright fraction): what the claims and
    :func:`seed_success` both judge by."""
    value = as_number(results[rule][tag])
    if tag == "world/upright":
        return value >= cfg.target_upright, value
    ratio = report["to_floor"].get(rule, {}).get(tag, float("inf") if value > 0 else 0.0)
    return ratio >= getattr(cfg, _TARGET_FIELDS[tag]) and ratio > 1, ratio


def claim_lines(cfg, results, rule: str, report: dict) -> list[Claim]:
    name, r = _NAMES[rule], results[rule]
    floor = report.get("floor", {})
    missing = [v for v in cfg.FLOORS if v not in results]
    note = f"; floor over {', '.join(v for v in FLOORS if v in results)} (not run: {', '.join(missing)})" \
        if missing else ""
    out = []
    for tag, unit, what in (("world/speed", "m/s", "moves faster than"),
                            ("world/coverage", "cells", "covers more ground than"),
                            ("world/joint_spread", "of the range", "moves its joints further than"),
                            ("world/effector_coverage", "cells of 2 cm",
                             f"moves its {cfg.effector or 'effector'} through more space than")):
        if tag not in r:
            continue
        value, target = as_number(r[tag]), getattr(cfg, _TARGET_FIELDS[tag])
        if tag not in floor:
            out.append(Claim(f"{name} {what} random actions on {cfg.env_id}: {tag} >= {target:g} x the floor",
                             f"{rule} {value:.4g} {unit}; no floor run", None, None, f"{rule} {tag} / floor"))
            continue
        best = floor[tag]
        holds, ratio = clears(cfg, results, rule, tag, report)
        out.append(Claim(f"{name} {what} random actions on {cfg.env_id}: {tag} >= {target:g} x the floor (the "
                         f"best of the random baselines)",
                         f"{rule} {value:.4g} {unit}, floor {best['value']:.4g} ({best['variant']}): {ratio:.3g} x"
                         + note, holds, ratio, f"{rule} {tag} / floor"))
    if "world/upright" in r:
        holds, value = clears(cfg, results, rule, "world/upright", report)
        floors = ", ".join(f"{v} {as_number(results[v].get('world/upright')):.2f}" for v in FLOORS
                           if v in results and "world/upright" in results[v])
        out.append(Claim(f"{name} keeps {cfg.env_id} on its feet: world/upright >= {cfg.target_upright:g}",
                         f"{rule} {value:.3f}" + (f" (floors: {floors})" if floors else ""),
                         holds, value, f"{rule} world/upright"))
    return out


def seed_success(cfg, results, rule: str) -> dict:
    """Whether ``rule`` clears its targets in one seed's ``results`` (its variants' final scalars, the floors
    among them): in each of ``cfg.TARGETS`` that it logged, as its claims judge it (:func:`clears`). Returns
    ``{"success", "ratio"`` (the main measure's ratio to the floor), ``"value"`` (the main measure), ``"failed"``
    (the measures it missed)``}``."""
    report = floor_report(cfg, results)
    r = results[rule]
    failed, ratio, value = [], None, None
    if not any(tag in r for tag in cfg.TARGETS):
        raise ValueError(f"{rule} logged none of the targets {', '.join(cfg.TARGETS)} (a body without them?)")
    for tag in cfg.TARGETS:
        if tag not in r:
            continue
        if tag != "world/upright" and tag not in report.get("floor", {}):
            raise ValueError(f"no floor ran for {tag}: a success needs the floors {', '.join(FLOORS)}")
        ok, q = clears(cfg, results, rule, tag, report)
        if tag != "world/upright" and ratio is None:
            ratio, value = q, as_number(r[tag])
        if not ok:
            failed.append(tag)
    return {"success": not failed, "ratio": ratio, "value": value, "failed": failed}
