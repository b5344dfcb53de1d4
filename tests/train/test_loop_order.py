"""The loop's order within a step (``train.loop.ORDERS``), seen through real runs of the training loop.

* A probe records, in a real ``tanh-chain`` run, every action the controller emits, every step of the rule and
  every update of the model, with the indices of the states they take.
* The loop's TiPI and Sox, their forward model learning, are LpzRobots' controllers (:mod:`lpz_port`) on the
  sensor stream the loop's world produced: the same actions at every step and the same C, h, A, S, b at the end.
  The other orders part from them, so the comparison sees the order.
"""

import numpy as np
import pytest
import torch
from lpz_port import pimax_run, sox_run

from pitorch.train.config import apply_overrides, from_dict
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import Loop
from pitorch.train.tensorboard import RunLogger

WARMUP = 2


def _build(variant: str, tmp_path, **overrides) -> tuple[Loop, object]:
    exp = EXPERIMENTS["tanh-chain"]
    cfg = apply_overrides(exp.config(), {"steps": 6, "warmup": WARMUP, "variants": variant, "log_every": 100,
                                         "checkpoint_every": 100, **overrides})
    ((_, options),) = exp.variants(cfg)
    return Loop(exp.build(cfg, options, torch.Generator().manual_seed(1)), tmp_path, cfg, progress=False), cfg


def _probe(loop: Loop, cfg, tmp_path):
    """Run ``loop`` with spies on the world, the controller, the model and the rule's optimizer: the states
    s_0 … s_T, the actions sent to the world a_0 … a_{T−1}, and the events in their order, each as (what, indices
    of the states it took)."""
    su = loop.setup
    world, controller, model = su.world, su.controller, su.model
    # the rule's own optimizer step as the loop calls it (train.updates.step_function), else the update's step
    inner = type(su.rule).__name__ in ("TiPIUpdate", "SoxUpdate")   # these step their optimizer through _step
    rule, name = (su.rule, "_step") if inner else (su.rule, "step")
    states, actions, raw = [], [], []
    step, forward, learn, rule_step = world.step, controller.forward, model.learn, getattr(rule, name)

    def spy_step(a):
        if not states:
            states.append(world.state.clone())
        out = step(a)
        actions.append(a.clone())
        states.append(out.clone())
        return out

    def spy_forward(s):
        raw.append(("act", s.clone()))
        return forward(s)

    def spy_learn(s, a, s_next):
        raw.append(("model", s.clone(), s_next.clone()))
        return learn(s, a, s_next)

    def spy_rule(*args):
        sensors = args[0::2] if len(args) == 3 else args[:1]   # Sox: (s, a, s_next); TiPI: (s,)
        raw.append(("rule", *(x.clone() for x in sensors)))
        return rule_step(*args)

    world.step, controller.forward, model.learn = spy_step, spy_forward, spy_learn
    setattr(rule, name, spy_rule)
    logger = RunLogger(tmp_path)
    try:
        assert loop.run(cfg.steps, logger) == "done"
    finally:
        logger.close()

    def index(x):
        (j,) = [j for j, s in enumerate(states) if torch.equal(s, x)]
        return j

    events = [(what, *(index(x) for x in xs)) for what, *xs in raw]
    return states, actions, events


def _expected(order: str, transition: bool, T: int = 6) -> list[tuple]:
    """The events of a T-step run in ``order``: the rule takes s_{t+1} (TiPI in pimax.cpp's order) or s_t (TiPI
    otherwise), or the transition (s_t, s_{t+1}) (Sox)."""
    out = [("act", 0)]
    for k in range(T):
        rule = [] if k < WARMUP else \
            [("rule", k, k + 1) if transition else ("rule", k + 1 if order == "lpzrobots" else k)]
        model = [("model", k, k + 1)]
        if order == "lpzrobots":
            out += [("act", k + 1)] + rule + model
        elif order == "rule_first":
            out += rule + model + ([("act", k + 1)] if k + 1 < T else [])
        else:
            out += model + rule + ([("act", k + 1)] if k + 1 < T else [])
    return out


@pytest.mark.parametrize("variant,order", [
    ("tipi", "lpzrobots"), ("tipi", "rule_first"), ("tipi", "model_first"),
    ("sox", "lpzrobots"), ("sox", "rule_first"),
])
def test_the_order_of_actions_rule_steps_and_model_updates_in_a_real_run(variant, order, tmp_path):
    loop, cfg = _build(variant, tmp_path, **{f"{variant}_order": order})
    assert loop.order == order
    _, _, events = _probe(loop, cfg, tmp_path)
    assert events == _expected(order, transition=variant == "sox")


def test_the_defaults_are_lpzrobots_and_the_other_rules_learn_after_the_model(tmp_path):
    loop, cfg = _build("tipi", tmp_path / "tipi")
    assert loop.order == "lpzrobots"
    loop, cfg = _build("sox", tmp_path / "sox")
    assert loop.order == "lpzrobots"
    loop, cfg = _build("linearized", tmp_path / "lin")
    assert loop.order == "model_first"
    _, _, events = _probe(loop, cfg, tmp_path / "lin")
    assert [e[0] for e in events] == ["act", "model", "act", "model"] + ["act", "model", "rule"] * 4


def _lpz_run(variant: str, tmp_path, order: str, **overrides):
    """A 60-step tanh-chain run of one robot in ``order`` and the port on its sensor stream."""
    settings = {"steps": 60, "batch": 1, "n": 3, "warmup": 5, "estimator": "lpz", "model_sgd": False,
                "learn_world": True, f"{variant}_order": order, **overrides}
    loop, cfg = _build(variant, tmp_path, **settings)
    su = loop.setup
    C0, h0 = su.controller.C.detach()[0].clone(), su.controller.h.detach()[0].clone()
    A0, S0, b0 = (x.detach()[0].clone() for x in (su.model.A, su.model.S, su.model.b))
    A_native = su.model.A_native[0].clone()
    states, actions, _ = _probe(loop, cfg, tmp_path)
    sensors = [s[0, 0] for s in states]
    opt = su.rule.optimizer.param_groups[0]
    if variant == "tipi":
        port = pimax_run(C0, h0, (A0, S0, b0), sensors, tau=cfg.tau, lr=cfg.lr, sense=opt["sense"],
                         damping=opt["damping"], native=opt["native"], current_L=cfg.tau > 2, start_C=cfg.tau > 2,
                         model_lr=cfg.model_lr, model_action="emitted", A_native=A_native, start=cfg.warmup + 1)
    else:
        port = sox_run(C0, h0, (A0, S0, b0), sensors, lr=cfg.sox_lr, sense=opt["sense"], damping=opt["damping"],
                       native=opt["native"], log_error=cfg.sox_log_error, clip=opt["clip"], model_lr=cfg.sox_model_lr,
                       model_damping=su.model.damping, cause_aware=su.model.cause_aware, model_action="emitted",
                       A_native=A_native, start=cfg.warmup)
    got = {"C": su.controller.C[0], "h": su.controller.h[0], "A": su.model.A[0], "S": su.model.S[0],
           "b": su.model.b[0], "actions": torch.stack([a[0, 0] for a in actions] + [loop._next_action[0, 0]])
           if loop._next_action is not None else torch.stack([a[0, 0] for a in actions])}
    got = {k: v.detach().numpy() for k, v in got.items()}
    if loop._next_action is None:
        port["actions"] = port["actions"][:-1]
    return got, port, C0.numpy()


@pytest.mark.parametrize("tau", [2, 3])
def test_the_loops_tipi_is_pimax_cpp_with_its_model_learning(tau, tmp_path):
    """The default order, the model learning with LpzRobots' step: the loop's actions and its C, h, A, S, b are the
    port's to rounding (the port with pitorch's two documented τ ≥ 3 conventions, and the model learning from the
    emitted action; :mod:`lpz_port`)."""
    got, port, C0 = _lpz_run("tipi", tmp_path, "lpzrobots", tau=tau, lr=3.0)
    for key in ("actions", "C", "h", "A", "S", "b"):
        np.testing.assert_allclose(got[key], port[key], rtol=1e-10, atol=1e-12, err_msg=key)
    assert np.abs(got["C"] - C0).max() > 1e-2             # the controller learned: not the agreement of a still C


@pytest.mark.parametrize("order", ["rule_first", "model_first"])
def test_the_other_tipi_orders_part_from_pimax_cpp(order, tmp_path):
    got, port, _ = _lpz_run("tipi", tmp_path, order, lr=3.0)
    assert np.abs(got["C"] - port["C"]).max() > 1e-6


def test_the_loops_sox_is_sox_cpp_with_its_model_learning(tmp_path):
    got, port, C0 = _lpz_run("sox", tmp_path, "lpzrobots", sox_lr=0.3)
    for key in ("actions", "C", "h", "A", "S", "b"):
        np.testing.assert_allclose(got[key], port[key], rtol=1e-10, atol=1e-12, err_msg=key)
    assert np.abs(got["C"] - C0).max() > 1e-2
    old, _, _ = _lpz_run("sox", tmp_path / "old", "rule_first", sox_lr=0.3)
    assert np.abs(old["C"] - port["C"]).max() > 1e-6


def test_a_resumed_lpzrobots_run_is_the_uninterrupted_one(tmp_path):
    """The action emitted ahead goes through the checkpoint: a run stopped after step 3 and resumed ends where the
    uninterrupted one does."""
    whole, cfg = _build("tipi", tmp_path / "whole", steps=12)
    logger = RunLogger(tmp_path / "whole")
    whole.run(12, logger)
    logger.close()
    first, _ = _build("tipi", tmp_path / "part", steps=12)
    logger = RunLogger(tmp_path / "part")
    first.run(3, logger)
    logger.close()
    assert first._next_action is not None
    second, _ = _build("tipi", tmp_path / "part", steps=12)
    second.resume()
    torch.testing.assert_close(second._next_action, first._next_action, rtol=0, atol=0)
    logger = RunLogger(tmp_path / "part")
    second.run(12, logger)
    logger.close()
    torch.testing.assert_close(second.setup.controller.C, whole.setup.controller.C, rtol=0, atol=0)


@pytest.mark.parametrize("saved,order", [({"tipi_before_model": True}, "rule_first"),
                                         ({"tipi_before_model": False}, "model_first"),
                                         ({}, "model_first")])
def test_a_saved_config_resumes_in_the_order_it_ran(saved, order):
    """A config.json of an earlier version: ``tipi_before_model`` names the order it ran in; without it, the model
    learned first; Sox stepped before the model and acted after it."""
    cfg = from_dict(type(EXPERIMENTS["tanh-chain"].config()), saved)
    assert cfg.tipi_order == order
    assert cfg.sox_order == "rule_first"
