"""Device plumbing of the core functions, tested on the CPU: each public function of pitorch (and the models'
tensor helpers) makes no tensor on torch's default device or in its default dtype. Run with the default device
set to ``meta`` and the default dtype switched, a tensor made without naming its device or dtype shows."""

import pytest
import torch
from conftest import foreign_defaults

# -- the core functions, one call each ---------------------------------------------------------------------------

def _core_calls():
    """(name, thunk) for the public functions of pitorch on small CPU inputs: float32 and float64, batched and
    not, n = 1, 2 (closed forms) and 3 (the general paths), every Lyapunov method."""
    import pitorch
    from pitorch import metrics, oscillator, rules
    from pitorch.online import OnlineGaussianPI

    calls = []
    for dtype in (torch.float32, torch.float64):
        for n in (1, 2, 3):
            g = torch.Generator().manual_seed(n)
            X = torch.randn(n, n, generator=g, dtype=torch.float64)
            R = (0.6 * X / torch.linalg.eigvals(X).abs().max()).to(dtype)
            Rb = torch.stack([R, 0.5 * R, -R])
            D = (torch.eye(n, dtype=torch.float64) + 0.1 * (X @ X.mT)).to(dtype)
            V = (torch.eye(n, dtype=torch.float64) + 0.2 * X).to(dtype)
            tag = f"{dtype}-n{n}"
            for method in ("doubling", "kronecker", "auto") + (("closed",) if n <= 2 else ()):
                calls.append((f"lyapunov-{method}-{tag}", lambda R=R, D=D, m=method: pitorch.lyapunov(R, D, method=m)))
                calls.append((f"lyapunov-batched-{method}-{tag}",
                              lambda R=Rb, D=D, m=method: pitorch.lyapunov(R, D, method=m)))
            for tau in (1, 3):
                calls.append((f"pi-tau{tau}-{tag}", lambda R=R, D=D, t=tau: pitorch.predictive_information(R, D, t)))
                calls.append((f"pi-batched-tau{tau}-{tag}",
                              lambda R=Rb, D=D, t=tau: pitorch.predictive_information(R, D, t)))
                calls.append((f"time-local-tau{tau}-{tag}", lambda R=R, D=D, t=tau: pitorch.time_local_pi(R, D, t)))
                calls.append((f"whitened-tau{tau}-{tag}",
                              lambda R=R, D=D, t=tau: pitorch.whitened_operator(R, D, tau=t)))
            calls.append((f"objective-{tag}", lambda R=R, D=D: pitorch.pi_objective(R, D, damping=0.1, tau=2)))
            calls.append((f"objective-grad-{tag}", lambda R=R, D=D: pitorch.pi_objective_grad(R, D, damping=0.1)))
            calls.append((f"objective-grad-batched-{tag}",
                          lambda R=Rb, D=D: pitorch.pi_objective_grad(R, D, damping=0.1)))
            lam = torch.tensor([0.0, 0.1, 0.2], dtype=dtype)
            calls.append((f"objective-grad-members-{tag}", lambda R=Rb, D=D, lam=lam: pitorch.pi_objective_grad(
                R, D.expand_as(R), damping=lam)))
            calls.append((f"isotropic-{tag}", lambda R=R: pitorch.isotropic_pi(0.5 * R)))
            calls.append((f"spectral-radius-{tag}", lambda R=Rb: pitorch.spectral_radius(R)))
            calls.append((f"consistent-rule-{tag}", lambda R=R, V=V: rules.consistent_rule(R, V, gamma=0.5)))
            calls.append((f"anisotropic-rule-{tag}", lambda R=R, D=D, V=V: rules.anisotropic_rule_corrected(R, D, V)))
            calls.append((f"pullback-{tag}", lambda V=V: metrics.Pullback(V).gradient(V, V)))
            calls.append((f"pullback-members-{tag}", lambda V=V: metrics.Pullback(torch.stack([V, 2 * V])).gradient(
                torch.stack([V, V]), torch.stack([V, V]))))
            calls.append((f"right-invariant-{tag}", lambda V=V: metrics.RightInvariant().gradient(V, V)))
            s = torch.randn(40, 4, n, generator=g, dtype=torch.float64).cumsum(0).to(dtype)
            calls.append((f"gaussian-pi-{tag}", lambda s=s: pitorch.gaussian_pi(s, tau=2)))
            calls.append((f"ksg-pi-{tag}", lambda s=s: pitorch.ksg_pi(s, k=3)))

            def online(s=s, n=n, dtype=dtype):
                est = OnlineGaussianPI(n, tau=2, decay=0.9, dtype=dtype, device="cpu")
                for x in s:
                    est.update(x)
                return est.value()

            calls.append((f"online-pi-{tag}", online))
        c = torch.tensor([0.5, 0.9], dtype=dtype)
        phi = torch.tensor([0.3, 1.2], dtype=dtype)
        m, w = torch.tensor(0.5, dtype=dtype), torch.tensor(0.05, dtype=dtype)
        calls.append((f"rotation-{dtype}", lambda phi=phi: oscillator.rotation(phi)))
        calls.append((f"noise-{dtype}", lambda m=m: oscillator.anisotropic_noise(m, m)))
        calls.append((f"random-world-pi-{dtype}", lambda c=c, m=m, phi=phi: oscillator.random_world_pi(c, m, phi)))
        calls.append((f"random-world-det-{dtype}",
                      lambda c=c, m=m, phi=phi: oscillator.random_world_sigma_det(c, m, phi, m)))
        calls.append((f"random-world-cov-{dtype}",
                      lambda c=c, m=m, phi=phi: oscillator.random_world_covariance(c, m, phi)))
        calls.append((f"resonance-pi-{dtype}",
                      lambda c=c, w=w, phi=phi: oscillator.resonance_pi(c, w, phi, phi + 0.5)))
        # a Python number next to a tensor is made with the tensor's dtype and device (pitorch.oscillator._t)
        calls.append((f"random-world-pi-float-m-{dtype}",
                      lambda c=c, phi=phi: oscillator.random_world_pi(c, 0.5, phi)))
    return calls


CORE = _core_calls()


@pytest.mark.parametrize("name,call", CORE, ids=[c.id if hasattr(c, "id") else c[0] for c in CORE])
def test_core_functions_make_no_tensor_on_the_default_device_or_dtype(name, call):
    """Each core function, given CPU inputs, returns the same values, dtype and device when torch's default device
    is ``meta`` and its default dtype the other float: every temporary (an identity, a mask, a zero start) follows
    the inputs, not torch's defaults. The reference is the same call under the usual defaults (CPU, float32)."""
    want = call()
    other = torch.float64 if torch.get_default_dtype() == torch.float32 else torch.float32
    with foreign_defaults(other):
        got = call()
    for w, x in zip(*(out if isinstance(out, tuple) else (out,) for out in (want, got)), strict=True):
        assert x.device == w.device and x.dtype == w.dtype, (x.device, x.dtype, w.dtype)
        torch.testing.assert_close(x, w, rtol=0, atol=0)
