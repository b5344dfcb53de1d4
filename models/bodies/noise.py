"""Coloured sensor noise (LpzRobots' ``ColorUniformNoise``)."""

from __future__ import annotations

import math

import torch

from ..tensors import colored_noise_update

__all__ = ["colored_noise_step", "colored_noise_update"]


def colored_noise_step(n: torch.Tensor, rate: float, generator: torch.Generator | None = None) -> torch.Tensor:
    r"""One step of coloured uniform noise (LpzRobots' ``ColorUniformNoise``): n ← n + √r · U(−1, 1) − r · n.

    An AR(1) process with lag-k autocorrelation (1 − r)^k and stationary variance 1 / (3 (2 − r)) (r = 1:
    white uniform noise of variance 1/3). The uniforms are drawn on the generator's device in n's dtype, in
    n's (B, n) order.
    """
    u = torch.rand(n.shape, dtype=n.dtype, device=generator.device if generator is not None else n.device,
                   generator=generator).to(n.device)
    return colored_noise_update(n, u, math.sqrt(rate), rate)

