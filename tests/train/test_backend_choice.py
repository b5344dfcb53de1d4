"""One place chooses the backend (pitorch.xp) of a run: the training loop, at construction, by one rule
(pitorch.small.choose), for the controller, the model, the rule's optimizer and the PI estimate together."""

import pytest
import torch

from pitorch.small import choose
from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import Loop
from pitorch.train.tensorboard import RunLogger


def _loop(tmp_path, variant: str, batch: int, **overrides) -> Loop:
    exp = EXPERIMENTS["tanh-chain"]
    cfg = apply_overrides(exp.config(), {"steps": 4, "variants": variant, "batch": batch, "log_every": 100,
                                         "checkpoint_every": 100, **overrides})
    ((_, options),) = exp.variants(cfg)
    return Loop(exp.build(cfg, options, torch.Generator().manual_seed(1)), tmp_path, cfg, progress=False)


def _impls(loop: Loop) -> dict:
    su = loop.setup
    return {"controller": su.controller.impl, "model": su.model.impl, "rule": su.rule.optimizer.impl,
            "pi": loop.pi_estimate.impl, "loop": loop._xp.name}


@pytest.mark.parametrize("batch, want", [(1, "numpy"), (16, "numpy"), (1024, "numpy"), (1025, "torch")])
def test_the_loop_sets_one_backend_for_all_its_pieces(batch, want, tmp_path):
    """One learner with at most SMALL_ROWS = 1024 robots (tanh-chain's default 16 among them): every piece in
    NumPy; 1025: every piece in torch, TiPI too (alone it chooses with one row, so NumPy for any batch). The model
    learns by SGD here (RLS has no NumPy form and stays torch, the next test). The run then steps."""
    loop = _loop(tmp_path, "tipi", batch, model_sgd=True)
    impls = _impls(loop)
    assert impls == dict.fromkeys(impls, want)
    assert choose(loop.setup.controller.C, batch, 2) == want
    logger = RunLogger(tmp_path)
    try:
        assert loop.run(4, logger) == "done"
    finally:
        logger.close()
    assert loop.global_step == 4


def test_a_piece_without_a_numpy_form_stays_torch(tmp_path):
    """tanh-chain's default RLS model has no NumPy form: in a one-robot run it stays torch while the rest take
    NumPy."""
    impls = _impls(_loop(tmp_path, "tipi", 1))
    assert impls == {"controller": "numpy", "model": "torch", "rule": "numpy", "pi": "numpy", "loop": "numpy"}


def test_a_rule_alone_chooses_by_the_same_rule_with_one_row():
    """TiPI built outside the loop applies pitorch.small.choose to itself (one row): NumPy for a small learner,
    torch for a stack of members or a C beyond SMALL_DIM."""
    from pitorch.optim import TiPI

    model = (torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64),
             torch.zeros(2, dtype=torch.float64))
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    assert TiPI([C, h], model=model).impl == choose(C, 1, 2) == "numpy"
    C3 = torch.nn.Parameter(torch.eye(2, dtype=torch.float64).repeat(3, 1, 1))
    h3 = torch.nn.Parameter(torch.zeros(3, 2, dtype=torch.float64))
    stacked = tuple(x.expand(3, *x.shape).clone() for x in model)
    assert TiPI([C3, h3], model=stacked).impl == choose(C3, 1, 2) == "torch"


def _pieces(P: int) -> dict:
    """A controller, an SGD and an RLS model, TiPI and the PI estimate of P members (C of shape (P, 2, 2))."""
    from models import LinearForwardModel, TanhController
    from pitorch.online import OnlineGaussianPI
    from pitorch.optim import TiPI
    from pitorch.train.stacking import stack_modules

    ctrl = stack_modules([TanhController(0.5 * torch.eye(2, dtype=torch.float64)) for _ in range(P)])
    sgd, rls = (stack_modules([LinearForwardModel(2, 2, estimator=e).double() for _ in range(P)])
                for e in ("sgd", "rls"))
    rule = TiPI([ctrl.C, ctrl.h], model=sgd)
    return {"controller": ctrl, "sgd model": sgd, "rls model": rls, "TiPI": rule, "PI": OnlineGaussianPI(2)}


@pytest.mark.parametrize("piece", ["controller", "sgd model", "rls model", "TiPI", "PI"])
def test_every_piece_takes_the_same_set_impl(piece):
    """One method, one rule (pitorch.small.resolve) on every piece that the loop gives its choice: the same three
    names, the same refusal of a fourth; "numpy" refused for three members where the piece has a NumPy form;
    a piece without one (the RLS model) runs torch whatever is asked; "auto" is the rule for one row."""
    one, three = _pieces(1)[piece], _pieces(3)[piece]
    with pytest.raises(ValueError, match=r"^Invalid impl: 'fast' \(expected one of 'auto', 'torch', 'numpy'\)$"):
        one.set_impl("fast")
    for impl in ("torch", "numpy", "auto"):
        one.set_impl(impl)
        if piece == "PI" and impl == "auto":   # the estimate chooses by the batch of its first update
            assert one.impl is None
        else:
            assert one.impl == ("torch" if piece == "rls model" else "numpy" if impl == "auto" else impl)
    if piece in ("controller", "sgd model", "TiPI"):
        with pytest.raises(ValueError, match=r"^Invalid impl: 'numpy' runs one learner \(. of shape .*3, 2, 2"):
            three.set_impl("numpy")
    three.set_impl("auto")
    assert three.impl in (None, "torch")
