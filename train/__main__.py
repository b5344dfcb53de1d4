"""``python -m train``: until the training loop lands, the smallest honest demo of the PI core.

Prints the predictive information of the paper's stochastic oscillator (random world, R = c U(φ),
anisotropic noise, Eq. 29) over a few rotation angles φ, from the Lyapunov solve and from Eq. 29.
"""

import math
import sys

import torch

import pitorch
from pitorch import oscillator


def main(argv=None) -> int:
    c, m = 0.9, 0.8
    phis = torch.linspace(0, math.pi, 9, dtype=torch.float64)
    R = c * pitorch.rotation(phis)
    D = oscillator.anisotropic_noise(m)
    exact = pitorch.predictive_information(R, D)
    closed = oscillator.random_world_pi(c, m, phis)
    print(f"PI of the stochastic oscillator, random world, c = {c}, m = {m} (nats)")
    print(f"{'phi':>8} {'phi/pi':>7} {'Lyapunov':>10} {'Eq. 29':>10}")
    for p, a, b in zip(phis.tolist(), exact.tolist(), closed.tolist(), strict=True):
        print(f"{p:8.4f} {p / math.pi:7.3f} {a:10.6f} {b:10.6f}")
    best = phis[exact.argmax()].item()
    print(f"maximum at phi = {best:.4f} = {best / math.pi:.3f} pi (the paper: pi/2, period 4)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
