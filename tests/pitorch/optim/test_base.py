"""pitorch's optimizers are ``torch.optim.Optimizer`` instances that do not import TorchDynamo while nothing
compiles (``pitorch.optim.base``), and that still run under ``torch.compile`` once it is loaded; a program that
builds them, learns and estimates a PI imports no SymPy (``pitorch.checks.broadcast_shapes``) and no SciPy."""

import subprocess
import sys
import textwrap

import torch

from pitorch.optim import DEP, HebbianPI, MetricGradient, Sox, TiPI
from pitorch.optim.base import Optimizer

PROGRAM = textwrap.dedent("""
    import sys
    import torch
    import pitorch
    from pitorch.models import LinearForwardModel, TanhController
    from pitorch.optim import TiPI

    controller = TanhController(0.5 * torch.eye(2, dtype=torch.float64))
    model = LinearForwardModel(2, 2, dtype=torch.float64)
    opt = TiPI([controller.C, controller.h], lr=0.1, model=model)
    opt.load_state_dict(opt.state_dict())
    opt.zero_grad()
    pitorch.predictive_information(0.5 * torch.eye(2), torch.eye(2))
    print("before compiling:", [m for m in ("torch._dynamo", "sympy", "scipy") if m in sys.modules])

    def f(x):
        opt.zero_grad()          # a graph break: torch's own method, disabled for TorchDynamo
        return 2 * x + 1

    y = torch.compile(f, backend="eager")(torch.ones(3))
    print("compiled:", "torch._dynamo" in sys.modules, y.tolist(), len(opt.state_dict()["param_groups"]))
""")


def test_building_and_saving_an_optimizer_imports_no_dynamo_sympy_or_scipy_and_compiling_still_works():
    out = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.splitlines() == ["before compiling: []", "compiled: True [3.0, 3.0, 3.0] 1"], out.stderr


def test_every_optimizer_is_a_torch_optimizer_through_the_base():
    for cls in (DEP, HebbianPI, MetricGradient, Sox, TiPI):
        assert issubclass(cls, Optimizer) and issubclass(cls, torch.optim.Optimizer)
    for name in ("add_param_group", "state_dict", "load_state_dict", "zero_grad"):
        method = getattr(Optimizer, name)
        assert method.__wrapped__ is getattr(torch.optim.Optimizer, name), name   # torch's own, decorated
