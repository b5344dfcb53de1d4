"""Populations: P independent learners (seeds, grid points) run as one batched program.

A population is built from the P single runs it stands for: each member's :class:`train.loop.Setup` is built
exactly as ``python -m train`` builds that run (its own config, its own seeded generator), and the P set-ups
are then *stacked*: every parameter and buffer of the world, the controller and the forward model gets a
leading member dimension P, the member generators become a list (member k draws its noise from its own
generator, in the order and the shapes of its single run), and the rule becomes its batched counterpart
(:class:`MemberGradientRule`, :class:`MemberHebbianRule`, :class:`MemberTiPIRule`,
:class:`MemberLinearizedPIRule`), whose optimizers take one learning rate (and damping) per member and whose
guard accepts, shrinks or rejects each member's step on its own (:class:`MemberStepGuard`). The loop then
runs all members with one set of tensor operations per step: that is the whole speed-up. Member k's numbers
equal those of the single run with its seed and config to rounding (``tests/test_population.py``).

Members can be stacked only where they share their structure (sizes, the estimator, the schedule, the
logging cadence...). :func:`groups` splits a member list into such batches by the config fields that are
not per-member values (a config class lists those in ``MEMBER_FIELDS``); each batch runs as one program.

Three modules: :mod:`train.members` (the member list and its batches), :mod:`train.member_rules` (the batched
rules and the per-member guard) and this one (stacking, and the loop that keeps every per-run quantity per
member); everything public is importable from here.
"""

from __future__ import annotations

import copy
import math

import torch

from .config import ConfigError
from .diagnostics import dominant_frequencies, member_diagnostics
from .loop import Loop, Setup
from .member_rules import (
    MemberDEPRule,
    MemberGradientRule,
    MemberHebbianRule,
    MemberLinearizedPIRule,
    MemberStepGuard,
    MemberTiPIRule,
    _same,
)
from .members import Member, groups, make_members, member_fields, parse_grid, parse_seeds
from .rules import DEPRule, FixedRule, GradientRule, HebbianRule, LinearizedPIRule, TiPIRule
from .tensorboard import histogram_protos

__all__ = ["Member", "parse_seeds", "parse_grid", "make_members", "member_fields", "groups", "stack_modules",
           "stack_worlds", "stack_setups", "BodyStack", "PopulationLoop", "MemberStepGuard", "MemberLoggers",
           "MemberView", "member_slice"]


# ---- stacking modules ------------------------------------------------------------------------------------------

_PLAIN = (int, float, str, bool, type(None), tuple, torch.dtype)


def _plain_attributes(module) -> dict:
    return {k: v for k, v in vars(module).items() if isinstance(v, _PLAIN) and not k.startswith("_")
            and k != "training"}


def stack_modules(modules: list[torch.nn.Module]) -> torch.nn.Module:
    """One module of the members' class whose parameters and buffers are the members' stacked along a new
    leading dimension P; ``generator`` becomes the list of the members' generators and ``members`` = P.

    Raises ValueError where the members differ in a non-tensor attribute (a structural difference that
    :func:`groups` should have kept apart)."""
    first = modules[0]
    free = set(getattr(type(first), "member_attributes", ()))
    plain = {k: v for k, v in _plain_attributes(first).items() if k not in free}
    for k, mod in enumerate(modules[1:], 1):
        if type(mod) is not type(first):
            raise ValueError(f"member {k} has a {type(mod).__name__}, member 0 a {type(first).__name__}")
        other = {a: v for a, v in _plain_attributes(mod).items() if a not in free}
        diff = sorted(a for a in set(plain) | set(other) if plain.get(a) != other.get(a))
        if diff:
            raise ValueError(f"members 0 and {k} of a population differ in {', '.join(diff)} of their "
                             f"{type(first).__name__}: such members cannot be stacked into one batched program")
    out = copy.copy(first)
    out.__dict__ = dict(first.__dict__)
    out._parameters, out._buffers, out._modules = {}, {}, {}
    out._non_persistent_buffers_set = set(first._non_persistent_buffers_set)
    for name, p in first._parameters.items():
        if p is None:
            out._parameters[name] = None
            continue
        stacked = torch.stack([mod._parameters[name].detach() for mod in modules])
        out._parameters[name] = torch.nn.Parameter(stacked, requires_grad=p.requires_grad)
    for name, b in first._buffers.items():
        out._buffers[name] = None if b is None else torch.stack([mod._buffers[name] for mod in modules])
    for name in free:
        setattr(out, name, tuple(getattr(mod, name) for mod in modules))
    if "generator" in first.__dict__:
        out.generator = [mod.generator for mod in modules]
    out.members = len(modules)
    return out


class BodyStack:
    """The members' own bodies (:class:`models.GymWorld`, each with its environments, seed and noise generator)
    behind one world interface with a leading member dimension: ``step(a)`` with a (P, B, m) steps member k's
    bodies with a[k] and returns the stacked sensors (P, B, n). The physics is per body anyway (a vector env
    steps its bodies one by one too); what the population batches is the controller, the model and the rule.
    A member's measures of behaviour (speed, paths, the clip) are its own world's."""

    def __init__(self, worlds):
        self.worlds = list(worlds)
        first = self.worlds[0]
        self.members = len(self.worlds)
        self.batch, self.n_sensors, self.n_motors = first.batch, first.n_sensors, first.n_motors
        self.dt = getattr(first, "dt", None)

    @property
    def state(self) -> torch.Tensor:
        return torch.stack([w.state for w in self.worlds])

    @state.setter
    def state(self, value: torch.Tensor) -> None:
        for w, v in zip(self.worlds, value, strict=True):
            w.state = v

    @property
    def done(self):
        import numpy as np

        done = np.stack([w.done for w in self.worlds])
        if done.any():
            k = int(np.argwhere(done)[0, 0])
            raise RuntimeError(f"member {k}'s body ended its episode (terminated or truncated): a population cannot "
                               f"leave one member's transition out of its batched model update; run it alone")
        return None

    def reset(self) -> torch.Tensor:
        return torch.stack([w.reset() for w in self.worlds])

    def step(self, a: torch.Tensor) -> torch.Tensor:
        return torch.stack([w.step(ak) for w, ak in zip(self.worlds, a, strict=True)])

    def state_dict(self) -> dict:
        return {"members": [w.state_dict() for w in self.worlds]}

    def load_state_dict(self, state: dict) -> None:
        for w, st in zip(self.worlds, state["members"], strict=True):
            w.load_state_dict(st)

    def close(self) -> None:
        for w in self.worlds:
            w.close()


def stack_worlds(worlds):
    """Tensor worlds (:class:`models.LinearWorld`) stacked as modules; bodies kept as a :class:`BodyStack`."""
    if all(isinstance(w, torch.nn.Module) and not hasattr(w, "envs") for w in worlds):
        return stack_modules(worlds)
    return BodyStack(worlds)


def _member_noise(setups, world, controller):
    """A :class:`models.tensors.MemberNoise` for the members' generators, where every draw of the step comes from
    the world's and the controller's Gaussian noise, in float64 on the CPU, and is a multiple of 16 values
    (then it gives each member its single run's noise, drawn ahead in blocks); else None."""
    from models.tensors import MemberNoise

    gens = [su.generator for su in setups]
    if isinstance(world, BodyStack) or not all(isinstance(g, torch.Generator) and g.device.type == "cpu"
                                               for g in gens):
        return None
    for single in ([su.world for su in setups], [su.controller for su in setups]):
        if any(m.generator is not g for m, g in zip(single, gens, strict=True)):
            return None   # a module with a generator of its own
    sizes = [world.batch * world.n_sensors]
    if getattr(controller, "D2_cholesky", None) is not None:
        sizes.append(world.batch * controller.n_motors)
    dtype = world.D1_cholesky.dtype if hasattr(world, "D1_cholesky") else None
    if dtype != torch.float64 or any(n % 16 for n in sizes):
        return None
    return MemberNoise(gens, dtype)


def stack_setups(setups: list[Setup]) -> Setup:
    """One :class:`Setup` whose world, controller, model and rule run the P members' set-ups at once."""
    world = stack_worlds([su.world for su in setups])
    controller = stack_modules([su.controller for su in setups])
    model = stack_modules([su.model for su in setups])
    if hasattr(model, "check"):   # its per-call checks are written for one learner; the loop checks the sensors
        model.check = False
    noise = _member_noise(setups, world, controller)
    if noise is not None:
        world.generator = controller.generator = noise
    param_map = {}
    for su in setups[:1]:
        for name, p in su.controller.named_parameters():
            param_map[id(p)] = getattr(controller, name)
    rules = [su.rule for su in setups]
    kind = _same(rules, type, "the rule")
    if kind is FixedRule:
        rule = FixedRule()
    elif kind is GradientRule:
        rule = MemberGradientRule(rules, controller, model, param_map)
    elif kind is HebbianRule:
        rule = MemberHebbianRule(rules, controller, model, param_map)
    elif kind is TiPIRule:
        rule = MemberTiPIRule(rules, controller, model, param_map)
    elif kind is LinearizedPIRule:
        rule = MemberLinearizedPIRule(rules, controller, model, world, param_map)
    elif kind is DEPRule:
        rule = MemberDEPRule(rules, controller, param_map)
    else:
        raise ConfigError(f"populations do not support the {kind.__name__} yet")
    return Setup(world, controller, model, rule, setups[0].generator,
                 extra_scalars=None, figures=None, info={"members": setups})


# ---- the loop ------------------------------------------------------------------------------------------------

class MemberLoggers:
    """One :class:`train.tensorboard.RunLogger` per member, flushed and closed together."""

    def __init__(self, loggers):
        self.loggers = list(loggers)

    def flush(self) -> None:
        for lg in self.loggers:
            lg.flush()

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


class PopulationLoop(Loop):
    """:class:`train.loop.Loop` over a stacked :class:`Setup`: the same steps, with every per-run quantity
    (the online PI estimate, the prediction error, the guard counters, the rings behind the spectrum and the
    phase portrait, the trajectory) kept per member, and each member's scalars logged to its own logger."""

    def __init__(self, setup: Setup, run_dir, cfg, member_cfgs, *, progress: bool = True, on_log=None):
        super().__init__(setup, run_dir, cfg, progress=progress)
        self.on_log = on_log   # on_log(step, rows): each logging step's scalars of the members (a study reports them)
        self.member_cfgs = member_cfgs
        self.trajectories: list[list[dict]] = [[] for _ in range(self.members)]
        self.member_extras = [su.extra_scalars for su in setup.info["members"]]

    def _account(self, xi: torch.Tensor) -> None:
        self.err_sum += (xi * xi).sum(-1).mean(-1)
        self.err_count += 1

    def _push(self, s: torch.Tensor) -> None:
        self._phase.push(s[:, 0].detach())
        self._recent.push(s[:, :self._recent.buf.shape[2]].detach())

    def state_dict(self) -> dict:
        out = super().state_dict()
        out["generator"] = [su.generator.get_state() for su in self.setup.info["members"]]
        noise = getattr(self.setup.controller, "generator", None)
        if hasattr(noise, "state_dict"):   # the members' noise drawn ahead (models.tensors.MemberNoise)
            out["noise_ahead"] = noise.state_dict()
        out["trajectories"] = [list(t) for t in self.trajectories]
        out["guards"] = {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in self.guards.items()}
        return out

    def load_state_dict(self, state: dict) -> None:
        gens = state["generator"]
        state = dict(state, generator=self.setup.generator.get_state())
        super().load_state_dict(state)
        for g, st in zip((su.generator for su in self.setup.info["members"]), gens, strict=True):
            g.set_state(st)
        noise = getattr(self.setup.controller, "generator", None)
        if hasattr(noise, "load_state_dict") and "noise_ahead" in state:
            noise.load_state_dict(state["noise_ahead"])
        self.trajectories = [list(t) for t in state["trajectories"]]
        self.trajectory = self.trajectories[0]
        device = self.setup.model.D.device   # counters saved on the CPU, added to the rules' outcomes on the device
        self.guards = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.guards.items()}

    def _log(self, logger: MemberLoggers) -> None:
        su = self.setup
        values = member_diagnostics(su.world, su.controller, su.model, su.world.state)
        values["info/pi_estimate"] = self.pi_estimate.value()
        if self.err_count:
            values["model/prediction_error"] = self.err_sum / self.err_count
        self.err_sum.zero_()
        self.err_count = 0
        optimizer = getattr(su.rule, "optimizer", None)
        if optimizer is not None and "lr" in optimizer.param_groups[0]:
            lr = optimizer.param_groups[0]["lr"]
            values["controller/lr"] = lr if isinstance(lr, torch.Tensor) else \
                torch.full((self.members,), float(lr), device="cpu")
        if isinstance(su.world, BodyStack) and hasattr(su.world.worlds[0], "distance"):
            values["world/distance"] = torch.tensor([float(w.distance.mean()) for w in su.world.worlds], device="cpu")
        freq = dominant_frequencies(self._recent.buf[:self._recent.count], self._recent.count)
        if freq is not None:
            values["sensors/dominant_frequency"] = freq
        host = {k: v.detach().cpu().to(torch.float64).tolist() for k, v in values.items()}
        guards = {tag: (v.tolist() if isinstance(v, torch.Tensor) else [v] * self.members)
                  for tag, v in self.guards.items()}
        C = histogram_protos(su.controller.C.detach().cpu().numpy()) \
            if self.global_step % self.cfg.histogram_every == 0 else None
        for k in range(self.members):
            row = {tag: float(v[k]) for tag, v in host.items()}
            row = {tag: v for tag, v in row.items() if not math.isnan(v)}   # e.g. a PI that does not exist
            for tag, v in guards.items():   # a counter appears once it counts, as in a single run
                if v[k] > 0:
                    row[tag] = float(v[k])
            extra = self.member_extras[k]
            if extra is not None:
                row.update({t: float(v) for t, v in extra(self.member_view(k)).items()})
            bad = [tag for tag, v in row.items() if not math.isfinite(v)]
            if bad:
                tag = "guard/nonfinite_scalars"
                counts = self.guards.setdefault(tag, torch.zeros(self.members, dtype=torch.int64, device="cpu"))
                counts[k] += len(bad)
                row = {t: v for t, v in row.items() if t not in bad}
                row[tag] = float(counts[k])
            logger.loggers[k].scalars(self.global_step, row)
            self.trajectories[k].append({"step": self.global_step, **row})
            if C is not None:
                logger.loggers[k].histogram("controller/C", None, self.global_step, proto=C[k])
        self.trajectory = self.trajectories[0]
        if self.on_log is not None:
            self.on_log(self.global_step, [t[-1] for t in self.trajectories])

    def member_view(self, k: int) -> MemberView:
        """Member k as its single run's loop, for the member's own ``extra_scalars`` and ``figures`` (written
        for one run): its single-run modules get member k's current state first (:func:`member_slice`)."""
        su, single = self.setup, self.setup.info["members"][k]
        for stacked, one in ((su.world, single.world), (su.controller, single.controller), (su.model, single.model)):
            if not isinstance(stacked, BodyStack):   # a member's bodies are its own world already
                member_slice(stacked, one, k)
        return MemberView(self, k)


class MemberView:
    """What a member's ``extra_scalars(loop)`` and ``figures(loop)`` read of the population loop, as a single
    run's loop: its set-up, its phase portrait, its spectrum window, its trajectory and the step."""

    def __init__(self, loop: PopulationLoop, k: int):
        self.setup = loop.setup.info["members"][k]
        self.cfg = loop.member_cfgs[k]
        self.global_step = loop.global_step
        self.phase = loop.phase[:, k]
        self.recent = loop.recent[:, k]
        self.trajectory = loop.trajectories[k]


def member_slice(stacked: torch.nn.Module, single: torch.nn.Module, k: int) -> None:
    """Copy member k's parameters and buffers of a stacked module into ``single`` (its own single-run module),
    so that the member's ``extra_scalars`` and ``figures``, written for one run, see member k's state."""
    with torch.no_grad():
        for name, p in single.named_parameters(recurse=False):
            p.copy_(getattr(stacked, name)[k])
        for name, b in single.named_buffers(recurse=False):
            sb = getattr(stacked, name)
            if b is not None and sb is not None:
                if b.shape != sb[k].shape:
                    setattr(single, name, sb[k].clone())
                else:
                    b.copy_(sb[k])
