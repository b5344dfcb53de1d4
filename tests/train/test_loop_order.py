"""The loop's order within a step: a rule that reads the model before it learns the transition (Sox; TiPI unless
``tipi_before_model=false``: LpzRobots' order) steps before ``model.learn``, every other rule after it; the
rule's order is read once, when the loop is built."""

import pytest
import torch

from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import Loop
from pitorch.train.tensorboard import RunLogger


def _order(variant: str, tmp_path, **overrides) -> list[str]:
    exp = EXPERIMENTS["tanh-chain"]
    cfg = apply_overrides(exp.config(), {"steps": 6, "warmup": 2, "variants": variant, "log_every": 100,
                                         "checkpoint_every": 100, **overrides})
    ((_, options),) = exp.variants(cfg)
    loop = Loop(exp.build(cfg, options, torch.Generator().manual_seed(1)), tmp_path, cfg, progress=False)
    calls = []
    model, rule = loop.setup.model, loop.setup.rule
    learn, step = model.learn, rule.step

    def spy_learn(*args):
        calls.append("model")
        return learn(*args)

    def spy_step(*args):
        calls.append("rule")
        return step(*args)

    model.learn, rule.step = spy_learn, spy_step
    logger = RunLogger(tmp_path)
    try:
        assert loop.run(cfg.steps, logger) == "done"
    finally:
        logger.close()
    return calls


@pytest.mark.parametrize("variant,overrides,first", [
    ("sox", {}, "rule"),
    ("tipi", {}, "rule"),                            # pimax.cpp's order, the default
    ("tipi", {"tipi_before_model": False}, "model"),
    ("linearized", {}, "model"),
])
def test_rule_and_model_order(variant, overrides, first, tmp_path):
    calls = _order(variant, tmp_path, **overrides)
    # two warm-up steps of the model alone, then four steps of both in the rule's order
    pair = [first, "model" if first == "rule" else "rule"]
    assert calls == ["model", "model"] + pair * 4
