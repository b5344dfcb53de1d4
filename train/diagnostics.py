"""The contract scalars of a loop step (docs/tensorboard.md), computed at log steps only, and the ring
buffers of recent sensor states behind the spectrum and the phase portrait."""

from __future__ import annotations

import numpy as np
import torch

import pitorch
from pitorch.small import Views

__all__ = ["SPECTRUM_STEPS", "PHASE_STEPS", "Ring", "effective_gain", "diagnostics", "dominant_frequencies"]

SPECTRUM_STEPS = 256
"""Steps of sensor history behind ``sensors/dominant_frequency``."""
SPECTRUM_DTYPE = torch.float32
"""The power spectrum behind ``sensors/dominant_frequency`` is computed in float32 (float64 sensors are cast): only
its argmax is used, a peak that float32's 1e-7 cannot move unless two bins tie to 1e-7, and it halves the cost of
a population's spectra (64 members × 8 worlds × n sensors × 256 steps at every log step)."""
PHASE_STEPS = 500
"""Steps of world 0's sensors kept for the phase portrait."""


class Ring:
    """The last ``capacity`` rows pushed, oldest first (``value()``), at one in-place copy per push."""

    def __init__(self, capacity: int, shape: tuple[int, ...], dtype, device):
        self.buf = torch.zeros(capacity, *shape, dtype=dtype, device=device)
        self.count = 0
        self._views = Views()     # NumPy view of buf (CPU only) for a pushed NumPy row

    def push(self, row) -> None:
        """Copy ``row`` in: a tensor, or a NumPy array into a CPU buffer's view (a small loop's backend, no torch
        dispatch)."""
        buf = self._views.get(self.buf)[0] if isinstance(row, np.ndarray) else self.buf
        buf[self.count % buf.shape[0]] = row
        self.count += 1

    def value(self) -> torch.Tensor:
        cap = self.buf.shape[0]
        if self.count <= cap:
            return self.buf[:self.count].clone()
        return torch.roll(self.buf, -(self.count % cap), 0)

    def load(self, rows: torch.Tensor) -> None:
        rows = rows[-self.buf.shape[0]:].to(self.buf)
        self.buf.zero_()
        self.buf[:rows.shape[0]] = rows
        self.count = rows.shape[0]



def dominant_frequencies(buf: torch.Tensor, count: int) -> torch.Tensor | None:
    """Frequency (cycles per step, in (0, ½]) of the largest peak of each member's sensor power spectrum (Hann
    window, mean removed, summed over sensors and worlds), from a :class:`Ring`'s buffer (T, P, B, n) after
    ``count`` pushes, → (P,); None for fewer than SPECTRUM_STEPS / 2 steps.

    The buffer is read in place, without putting it in time order first: a circular shift of the samples
    multiplies each Fourier coefficient by a phase, so the power spectrum of the shifted window w_c · buf, with
    the Hann window shifted to match, is that of the ordered series (and the mean is order-free)."""
    T = min(count, buf.shape[0])
    if T < SPECTRUM_STEPS // 2:
        return None
    x = buf[:T]
    x = x.to(SPECTRUM_DTYPE) if x.dtype == torch.float64 else x
    w = torch.hann_window(T, periodic=False, dtype=x.dtype, device=x.device)
    if count > buf.shape[0]:   # the oldest sample sits at count % T: that is where the window starts
        w = torch.roll(w, count % T)
    x = (x - x.mean(0)) * w[:, None, None, None]
    F = torch.view_as_real(torch.fft.rfft(x, dim=0).contiguous())   # rfft leaves the frequencies innermost
    power = (F * F).sum((2, 3, 4))   # (F, P): a reduction over contiguous memory, several times faster
    k = power[1:].argmax(0) + 1
    return k.to(buf.dtype) / x.shape[0]


def _pi_or_nan(R, D) -> float:
    # D is a learned D̂ or a world's D1 + V D2 Vᵀ, symmetric positive definite by construction: the input
    # validation is skipped (a third of a log step); the stability check and the Cholesky factors still run
    try:
        return pitorch.predictive_information(R, D, check=False).item()
    except (pitorch.UnstableDynamicsError, ValueError):
        return float("nan")


def effective_gain(controller, s: torch.Tensor | None) -> torch.Tensor:
    """C for a linear controller; diag(⟨g′(C s + h)⟩) C, the batch-mean linearization, for a tanh controller;
    the controller's own ``gain(s)`` where it has one (the DEP controller's normalized response)."""
    C = controller.C.detach()
    if s is not None and hasattr(controller, "gain"):
        return controller.gain(s.to(C.dtype)).detach()
    if s is not None and hasattr(controller, "derivative"):
        C = controller.derivative(s).mean(-2).unsqueeze(-1) * C   # the mean over the batch (of each member)
    return C


def _pi_members(R: torch.Tensor, D: torch.Tensor, radius: torch.Tensor | None = None) -> torch.Tensor:
    """The PI (Eq. 18) of each member's loop, (P,); NaN where it does not exist (spectral radius ≥ 1).
    ``radius``: the members' spectral radii, if already known."""
    out = torch.full(R.shape[:1], float("nan"), dtype=R.dtype, device=R.device)
    ok = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(D).flatten(1).all(1)
    ok &= (pitorch.spectral_radius(torch.nan_to_num(R)) if radius is None else radius) < 1
    every = bool(ok.all())   # the common case: every member's loop is stable (no gather and scatter of members)
    idx = None if every else ok.nonzero().flatten()
    if every or idx.numel():
        try:
            if every:
                out.copy_(pitorch.predictive_information(R, D, check=False).expand(R.shape[:1]))
            else:
                out[idx] = pitorch.predictive_information(R[idx], D[idx], check=False)
        except (pitorch.UnstableDynamicsError, ValueError):   # near the boundary: member by member
            for k in range(R.shape[0]) if every else idx.tolist():
                out[k] = _pi_or_nan(R[k], D[k])
    return out


def _together(R_model, D_model, R, D) -> bool:
    """Whether the model's and the world's loops can be taken as one batch to the same numbers: n ≤ 2 (the PI's
    closed forms are elementwise over the batch, and eigenvalues are taken matrix by matrix), one dtype and
    device, and loops stacked (P, n, n) alike."""
    return R.shape[-1] <= 2 and R.ndim == 3 and R_model.shape == R.shape and \
        len({x.dtype for x in (R_model, D_model, R, D)}) == 1 and len({x.device for x in (R_model, D_model, R, D)}) == 1


def _spectrum(R: torch.Tensor):
    """(finite, spectral radius, eigenvalue of largest modulus) of each member's R, from one eigvals call."""
    finite = torch.isfinite(R).flatten(1).all(1)
    R = torch.nan_to_num(R)
    if R.shape[-1] == 1:
        top = R[..., 0, 0].to(torch.complex128 if R.dtype == torch.float64 else torch.complex64)
        return finite, top.abs().to(R.dtype), top
    lam = torch.linalg.eigvals(R)
    top = lam.gather(-1, lam.abs().argmax(-1, keepdim=True)).squeeze(-1)
    return finite, top.abs().to(R.dtype), top


@torch.no_grad()
def diagnostics(world, controller, model, s: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The contract scalars of the members' stacked world, controller and model, each a tensor (P,) of the
    members' values, NaN where a member's value does not exist (a PI of a loop with spectral radius ≥ 1). For a
    tanh controller the loop is linearized at the current states (batch-mean gain g′)."""
    C = effective_gain(controller, s)
    out: dict[str, torch.Tensor] = {}
    R_model = model.closed_loop(C)
    if all(hasattr(world, k) for k in ("T", "V", "D1")):
        R = world.closed_loop(C)
        D = world.noise_covariance(getattr(controller, "D2", None))
        if _together(R_model, model.D, R, D):   # the model's and the world's loops as one batch of 2P
            P = R.shape[0]
            both = torch.cat([R_model, R])
            spec_both = _spectrum(both)
            pi = _pi_members(both, torch.cat([model.D.expand_as(R_model), D.expand_as(R)]), spec_both[1])
            out["info/pi_model"], out["info/pi_true"] = pi[:P], pi[P:]
            spec = tuple(x[P:] for x in spec_both)
        else:
            out["info/pi_model"] = _pi_members(R_model, model.D, _spectrum(R_model)[1])
            spec = _spectrum(R)
            out["info/pi_true"] = _pi_members(R, D, spec[1])
        out["model/response_error"] = torch.linalg.matrix_norm(model.V - world.V)
        out["model/world_error"] = torch.linalg.matrix_norm(model.T - world.T)
    else:
        R = R_model
        spec = _spectrum(R)
        out["info/pi_model"] = _pi_members(R, model.D, spec[1])
    finite, radius, top = spec
    R = torch.nan_to_num(R)
    nan = torch.tensor(float("nan"), dtype=R.dtype, device=R.device)
    out["controller/spectral_radius"] = torch.where(finite, radius, nan)
    out["controller/normality"] = torch.where(finite, torch.linalg.matrix_norm(R @ R.mT - R.mT @ R), nan)
    if R.shape[-1] >= 2:
        out["controller/phi"] = torch.where(finite, torch.atan2(top.imag, top.real).abs().to(R.dtype), nan)
    if hasattr(controller, "phi") and hasattr(controller, "c"):
        out["controller/angle"] = controller.phi.detach()
        out["controller/c"] = controller.c.detach()
    return out
