"""The tensor helpers the modules share: validated matrices and scalars, seeded Gaussian draws, and the
batch-last affine product ``affine`` that every world, controller and the forward model use on the hot path."""

from __future__ import annotations

import math

import torch

from pitorch.checks import as_matrix, check_finite
from pitorch.xp import affine, matmul

__all__ = ["matrix", "scalar", "draw_normal", "draw_uniform", "gaussian", "affine", "MemberNoise",
           "colored_noise_update"]


class MemberNoise(list):
    """The generators of a population's members, with each member's standard normals drawn ahead in blocks.

    Torch's CPU sampler fills a float64 tensor in chunks of 16 values, so for sizes that are multiples of 16
    one draw of N₁ + N₂ + … values from a generator gives exactly the values of the separate draws of N₁, N₂, …
    (``tests/train/test_population.py`` checks this). A member's noise can therefore be drawn for many steps at
    once, one call per member per block instead of one per member per draw, and still be the noise its single
    run draws, value for value and in the same order. :func:`draw_normal` takes the next values of each
    member's block; every draw must be a multiple of 16 values (ValueError otherwise: the population then
    uses a plain list of generators). ``state_dict`` holds the drawn-ahead values, which a checkpoint keeps
    beside the generators' states.
    """

    BLOCK = 4096
    """Values drawn ahead per member and block (a multiple of 16)."""

    def __init__(self, generators, dtype: torch.dtype = torch.float64):
        super().__init__(generators)
        self.dtype = dtype
        self.buf = torch.empty(len(self), 0, dtype=dtype, device=self[0].device)
        self.pos = 0

    def take(self, n: int) -> torch.Tensor:
        """The next ``n`` standard normals of every member, (P, n)."""
        if n % 16:
            raise ValueError(f"a member's draw of {n} values is not a multiple of 16: drawing ahead would change its "
                             f"noise")
        have = self.buf.shape[1] - self.pos
        if have < n:
            size = max(self.BLOCK, n)
            new = torch.empty(len(self), size, dtype=self.dtype, device=self[0].device)
            for row, g in zip(new.unbind(0), self, strict=True):
                row.normal_(generator=g)
            if not have and size == n:   # a whole block or more (B = 4 096 worlds), nothing left: handed out as drawn
                return new
            self.buf, self.pos = (torch.cat([self.buf[:, self.pos:], new], 1) if have else new), 0
        out = self.buf[:, self.pos:self.pos + n]
        self.pos += n
        return out

    def state_dict(self) -> dict:
        return {"ahead": self.buf[:, self.pos:].clone()}

    def load_state_dict(self, state: dict) -> None:
        self.buf, self.pos = state["ahead"].to(dtype=self.dtype, device=self[0].device).clone(), 0


def matrix(x, name: str, shape: tuple[int, int] | None = None, square: bool = False) -> torch.Tensor:
    """``x`` as a finite floating 2-D tensor (float64 from python numbers), optionally of a given shape."""
    x = as_matrix(x, name, square=square)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a matrix (2 dimensions), got shape {tuple(x.shape)}")
    if shape is not None and tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    check_finite(x, name)
    return x


def scalar(x, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().clone()
        if not t.is_floating_point():
            t = t.to(torch.float64 if like is None else like.dtype)
    else:
        try:
            t = torch.as_tensor(x, dtype=torch.float64 if like is None else like.dtype)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{name} must be a number or a scalar tensor, got {x!r}") from exc
    if t.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(t.shape)}")
    check_finite(t, name)
    return t


def draw_normal(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device,
          generator) -> torch.Tensor:
    """Standard normals of ``shape`` on the generator's device, moved to ``device``.

    ``generator`` may also be a list of P generators, one per member of a population (:mod:`train.stacking`):
    then ``shape[0]`` must be P and member k's normals of shape ``shape[1:]`` come from generator k, drawn
    exactly as a single run with that generator draws them (so member k of a population sees its single
    run's noise)."""
    if isinstance(generator, MemberNoise) and dtype == generator.dtype:
        if shape[0] != len(generator):
            raise ValueError(f"a draw for {len(generator)} members needs shape (P = {len(generator)}, ...), got "
                             f"{tuple(shape)}")
        return generator.take(math.prod(shape[1:])).reshape(shape).to(device)
    if isinstance(generator, (list, tuple)):   # normal_ is what randn does, in place
        return _member_draw(shape, dtype, generator, torch.Tensor.normal_).to(device)
    if generator is None:
        return torch.randn(*shape, dtype=dtype, device=device)
    return torch.randn(*shape, dtype=dtype, device=generator.device, generator=generator).to(device)


def draw_uniform(shape: tuple[int, ...], dtype: torch.dtype, generator) -> torch.Tensor:
    """U(0, 1) values of ``shape`` on the generator's device; with a list of P member generators member k's
    values come from generator k, drawn as its single run draws them (as :func:`draw_normal`)."""
    if isinstance(generator, (list, tuple)):   # uniform_ is what rand does, in place
        return _member_draw(shape, dtype, generator, torch.Tensor.uniform_)
    if generator is None:
        return torch.rand(*shape, dtype=dtype)
    return torch.rand(*shape, dtype=dtype, device=generator.device, generator=generator)


def _member_draw(shape: tuple[int, ...], dtype: torch.dtype, generators, fill) -> torch.Tensor:
    """``shape`` = (P, …) filled member by member: ``fill(view, generator=g)`` with member k's generator."""
    if shape[0] != len(generators):
        raise ValueError(f"a draw for {len(generators)} members needs shape (P = {len(generators)}, ...), got "
                         f"{tuple(shape)}")
    out = torch.empty(shape, dtype=dtype, device=generators[0].device)
    for view, g in zip(out.unbind(0), generators, strict=True):
        fill(view, generator=g)
    return out


def gaussian(shape: tuple[int, ...], factor: torch.Tensor, generator) -> torch.Tensor:
    """Draws of N(0, L Lᵀ) of shape (*shape, n) for a Cholesky factor L = ``factor`` (n, n).

    The standard normals are drawn on the generator's device in ``factor``'s dtype, then moved to
    ``factor``'s device, so a CPU generator drives a module on any device and the draws are the same there.
    For a batch (``shape == (B,)``, or (P, B) for members) the result is stored *batch-last* (a (…, B, n) view of
    an (…, n, B) tensor; see :func:`affine`); the normals are drawn in the same (…, B, n) order as for any other
    shape, so a seed gives the same noise whatever the layout. With a list of member generators
    (:func:`draw_normal`) ``factor`` may be one factor per member, (P, n, n).
    """
    z = draw_normal((*shape, factor.shape[-1]), factor.dtype, factor.device, generator)
    if len(shape) == 2 or (len(shape) == 1 and factor.ndim == 2):   # (P, B) members: one batched wide product
        return matmul(factor, z.mT).mT
    return z @ factor.mT


def colored_noise_update(n, u, sqrt_rate, rate):
    r"""n + √r (2u − 1) − r n for uniforms u ∈ [0, 1): the step of coloured noise (LpzRobots'
    ``ColorUniformNoise``), written once for torch tensors and NumPy arrays: the sensor noise of
    :func:`models.bodies.noise.colored_noise_step` and of a body stack's members (√r and r one per member,
    (P, 1, 1)). (:class:`models.RandomActions`' coloured process adds its increment as one term, n + (√r (2u − 1)
    − r n), which rounds differently in the last bit; its floors were measured so and are kept.)"""
    return n + sqrt_rate * (2 * u - 1) - rate * n
