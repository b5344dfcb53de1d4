"""Leading dimensions are members: helpers for per-member hyperparameters of P learners stacked along a leading
dimension (a controller C of shape (P, m, n) is P independent learners; a learning rate may be one value per
member, a (P,) tensor)."""

from __future__ import annotations

import torch

__all__ = ["check_member_values", "per_member"]


def check_member_values(x, name: str, low: float = 0.0) -> torch.Tensor:
    """A 1-D floating tensor of one finite value ≥ ``low`` per population member (e.g. each member's learning
    rate), in torch.optim's wording ("Invalid learning rate: …")."""
    if not isinstance(x, torch.Tensor) or x.ndim != 1 or x.numel() == 0 or not x.is_floating_point():
        raise ValueError(f"Invalid {name}: expected a number, or a 1-D floating tensor with one value per member, "
                         f"got {x!r}")
    if not bool(torch.isfinite(x).all()) or bool((x < low).any()):
        raise ValueError(f"Invalid {name}: every member's value must be finite and >= {low}, got {x.tolist()}")
    return x


def per_member(x, like: torch.Tensor):
    """``x`` unchanged if it is a number; a per-member vector (P,) viewed as (P, 1, …, 1) to broadcast over a
    stacked tensor ``like`` of shape (P, …), in ``like``'s dtype and device."""
    if not isinstance(x, torch.Tensor):
        return x
    return x.to(dtype=like.dtype, device=like.device).reshape(-1, *([1] * (like.ndim - 1)))
