r"""Random actions: the field's floor for reward-free behaviour, as a controller of the loop.

A body driven by random actions is what self-organized behaviour has to beat: its speed, its coverage of the
ground and how long it stays on its feet are the floor of a rule's claims (docs/bodies.md, "Floors"). Two
processes, all in the tanh controllers' range [−1, 1] (a world maps them affinely onto its actuators' range):

* ``"uniform"``: i.i.d. a ~ U(−1, 1)^m at every step, independently for every body;
* ``"colored"``: the coloured uniform noise of LpzRobots' ``ColorUniformNoise``, n ← n + √r U(−1, 1) − r n
  (the process of the sensor noise, :func:`models.bodies.noise.colored_noise_step`), scaled by √(2 − r) so that
  its stationary variance is the uniform actions' 1/3, and clipped to [−1, 1] (the scaled process is nearly
  Gaussian: about 8 % of its steps lie beyond ±1 and are clipped, which leaves a variance of about 0.29):

  .. math::
      a_t = \operatorname{clip}_{[-1, 1]}\big(\sqrt{2 - r}\; n_t\big), \qquad
      \operatorname{Var} n = \frac{1}{3 (2 - r)}.

  With r = 0.1 the lag-k autocorrelation is 0.9^k: a correlation time of about ten steps, the slow, smooth
  random motions that move a body further than white noise does.
* ``"pink"``: pink noise (power spectral density ∝ 1/f), the exploration noise of Eberhard et al. (ICLR 2023)
  and of MyoSuite's DEP-RL baselines: unit-variance Gaussian series of :data:`PINK_STEPS` steps per motor and body
  from ``pink-noise-rl``'s ``powerlaw_psd_gaussian`` (exponent 1, a new series every :data:`PINK_STEPS` steps, as
  its ``ColoredNoiseProcess`` does), scaled by 1/√3 to the uniform actions' variance and clipped to [−1, 1]. Its
  random source is a NumPy generator seeded, for each new series, from the module's torch generator.

The actions ignore the sensors: the controller's C is a zero matrix (its linear response), so that the loop's
diagnostics (the spectral radius of the model's loop, the histograms of C) read what is true of it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from pitorch.checks import check_int, check_number

from .tensors import draw_uniform

__all__ = ["RandomActions", "PROCESSES", "PINK_STEPS"]

PROCESSES = ("uniform", "colored", "pink")
"""The random processes of :class:`RandomActions`."""
PINK_STEPS = 1000
"""The length of each pink series (its longest period; pink-noise-rl's default is the episode length, 1000 steps
for gymnasium's MuJoCo bodies)."""


def _pink_series(shape: tuple[int, ...], generator) -> np.ndarray:
    """Unit-variance pink series of ``shape`` (…, PINK_STEPS) from pink-noise-rl, with a NumPy generator seeded
    from ``generator`` (a torch generator or None)."""
    try:
        from pink.colorednoise import powerlaw_psd_gaussian
    except ImportError as exc:
        from .bodies.environment import MissingExtraError

        raise MissingExtraError("process='pink' needs pink-noise-rl: install the optional extra with "
                                "pip install 'pitorch[mujoco]'") from exc
    seed = int(torch.randint(0, 2**62, (1,), generator=generator,
                             device=generator.device if generator is not None else "cpu"))
    return powerlaw_psd_gaussian(1.0, shape, rng=np.random.default_rng(seed))


class RandomActions(nn.Module):
    r"""Random motor values a ∈ [−1, 1]^m for B bodies, whatever the sensors (module docstring).

    Args:
        n_sensors: n (the sensors it is given and ignores).
        n_motors: m.
        batch: B, the bodies it drives (the coloured process keeps one state per body).
        process: ``"uniform"``, ``"colored"`` or ``"pink"``.
        rate: r ∈ (0, 1] of the coloured process (1: white; LpzRobots' default colour is 0.1).
        generator: source of the draws (a seeded ``torch.Generator`` reproduces them).
        dtype: of the actions (default float64).

    Examples:
        >>> import torch
        >>> ctrl = RandomActions(3, 2, batch=4, process="colored", generator=torch.Generator().manual_seed(0))
        >>> a = ctrl(torch.zeros(4, 3, dtype=torch.float64))
        >>> a.shape, bool(a.abs().max() <= 1)
        (torch.Size([4, 2]), True)
    """

    def __init__(self, n_sensors: int, n_motors: int, batch: int = 1, *, process: str = "uniform",
                 rate: float = 0.1, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64):
        super().__init__()
        self.n_sensors, self.n_motors = check_int(n_sensors, "n_sensors"), check_int(n_motors, "n_motors")
        self.batch = check_int(batch, "batch")
        if process not in PROCESSES:
            raise ValueError(f"process must be one of {PROCESSES}, got {process!r}")
        self.process = process
        self.rate = check_number(rate, "rate", 0.0, 1.0)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator
        self.C = nn.Parameter(torch.zeros(self.n_motors, self.n_sensors, dtype=dtype), requires_grad=False)
        self.register_buffer("color", torch.zeros(self.batch, self.n_motors, dtype=dtype))
        if process == "pink":        # the current series of each body and motor, and the step within it
            self.register_buffer("pink", torch.zeros(self.batch, self.n_motors, PINK_STEPS, dtype=dtype))
            self.register_buffer("pink_step", torch.zeros((), dtype=torch.int64))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """The next random actions for sensors s of shape (B, n) (a population's (P, B, n)); returns (B, m)."""
        if not isinstance(s, torch.Tensor) or s.ndim < 2 or s.shape[-1] != self.n_sensors or \
                s.shape[-2] != self.batch:
            shape = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"s must have shape (B = {self.batch}, {self.n_sensors}), got {shape}")
        if self.process == "pink":
            return self._pink_step().to(s.dtype)
        color = self.color
        u = draw_uniform(tuple(color.shape), color.dtype, self.generator).to(color.device)
        if self.process == "uniform":
            return (2 * u - 1).to(s.dtype)
        r = self.rate
        color.add_(math.sqrt(r) * (2 * u - 1) - r * color)
        return (math.sqrt(2 - r) * color).clamp(-1.0, 1.0).to(s.dtype)

    def _pink_step(self) -> torch.Tensor:
        """The next pink actions: a new series for every member (from its own generator) every PINK_STEPS steps."""
        step = int(self.pink_step.reshape(-1)[0])
        if step == 0:
            members = self.pink.ndim == 4
            gens = self.generator if members else [self.generator]
            series = self.pink if members else self.pink.unsqueeze(0)
            for view, g in zip(series.unbind(0), gens, strict=True):
                view.copy_(torch.from_numpy(_pink_series(tuple(view.shape), g)))
        self.pink_step.fill_((step + 1) % PINK_STEPS)
        return (self.pink[..., step] / math.sqrt(3.0)).clamp(-1.0, 1.0)

    def extra_repr(self) -> str:
        return (f"n_sensors={self.n_sensors}, n_motors={self.n_motors}, batch={self.batch}, "
                f"process={self.process!r}, rate={self.rate}")
