"""Helpers shared by the tests of the models."""

import torch

F64 = torch.float64


V_SKEW = torch.tensor([[1.0, 0.3], [-0.2, 0.8]], dtype=F64)  # a non-trivial V: R = T + V C is not normal


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)
