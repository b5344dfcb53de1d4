"""The base of pitorch's optimizers: ``torch.optim.Optimizer``, without the 1.3 s that its first construction
spends importing TorchDynamo in a process that never compiles.

``torch.optim.Optimizer`` wraps ``add_param_group``, ``state_dict``, ``load_state_dict`` and ``zero_grad`` in
``torch._disable_dynamo``, which imports ``torch._dynamo`` at its first call so that a compiled function does
not trace into them. That import takes about 1.3 s on a 2-core CPU (more than importing torch itself), and a
``python -m train`` run pays it when it builds its rule. Until something has imported ``torch._dynamo`` no
function can be being compiled, so the wrapper would only disable tracing that is not taking place: these
methods call torch's own undecorated function then, and the decorated one as soon as TorchDynamo is loaded.
Nothing else differs; the subclasses are ``torch.optim.Optimizer`` instances in every other respect.
"""

from __future__ import annotations

import functools
import sys

import torch

__all__ = ["Optimizer"]

_DECORATED = ("add_param_group", "state_dict", "load_state_dict", "zero_grad")


def _without_a_needless_import(name: str):
    decorated = getattr(torch.optim.Optimizer, name)
    plain = getattr(decorated, "__wrapped__", decorated)   # functools.wraps keeps torch's own function there

    @functools.wraps(decorated)
    def method(self, *args, **kwargs):
        return (decorated if "torch._dynamo" in sys.modules else plain)(self, *args, **kwargs)

    return method


class Optimizer(torch.optim.Optimizer):
    """``torch.optim.Optimizer`` whose bookkeeping methods import TorchDynamo only once something else has (see
    the module's docstring)."""


for _name in _DECORATED:
    setattr(Optimizer, _name, _without_a_needless_import(_name))
del _name
