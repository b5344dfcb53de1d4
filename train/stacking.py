"""Stacking: the P members' set-ups, each built exactly as its own run, made into one set-up whose tensors carry
a leading member dimension P. A single run is a population of one (P = 1), stacked at the same door.

Each member's :class:`train.setup.Setup` comes from its experiment's builder with its own config and its own
seeded generator. :func:`stack_setups` stacks every parameter and buffer of the world, the controller and the
forward model along a new leading dimension, turns the member generators into a list (member k draws its noise
from its own generator, in the order and the shapes of its run) and builds the one batched rule of
:mod:`train.updates` from the members' rule records (:mod:`train.rule_specs`): the one place where its optimizer
is made. Member k's numbers equal
those of the population of one with its seed and config to rounding (``tests/train/test_population.py``).

Members can be stacked only where they share their structure (sizes, the estimator, the schedule, the logging
cadence...): :func:`train.members.groups` splits a member list into such batches.
"""

from __future__ import annotations

import copy

import torch

from pitorch.models.bodies.stack import BodyStack
from pitorch.train import rule_specs, updates
from pitorch.train.config import ConfigError
from pitorch.train.setup import Setup

__all__ = ["stack_modules", "stack_worlds", "stack_setups", "BodyStack", "MemberView", "member_view", "member_slice",
           "UPDATES"]

UPDATES = {
    rule_specs.GradientRule: updates.GradientUpdate,
    rule_specs.HebbianRule: updates.HebbianUpdate,
    rule_specs.TiPIRule: updates.TiPIUpdate,
    rule_specs.DEPRule: updates.DEPUpdate,
    rule_specs.SoxRule: updates.SoxUpdate,
    rule_specs.LinearizedPIRule: updates.LinearizedPIUpdate,
    rule_specs.FixedRule: updates.NoUpdate,
}
"""The batched update that steps the members of each kind of rule record."""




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
    # a copy of member 0 through public APIs only: its own tensors and generator are not copied (they are replaced
    # below), everything else is; then the stacked tensors are registered in place of member 0's
    own = [*first.parameters(recurse=False), *first.buffers(recurse=False)]
    own += [getattr(first, name) for name in ("generator", *free) if hasattr(first, name)]
    out = copy.deepcopy(first, {id(x): x for x in own})
    persistent = set(first.state_dict(keep_vars=True))
    for name, p in first.named_parameters(recurse=False):
        stacked = torch.stack([mod.get_parameter(name).detach() for mod in modules])
        out.register_parameter(name, torch.nn.Parameter(stacked, requires_grad=p.requires_grad))
    for name, _ in first.named_buffers(recurse=False):
        out.register_buffer(name, torch.stack([mod.get_buffer(name) for mod in modules]),
                            persistent=name in persistent)
    for name in free:
        setattr(out, name, tuple(getattr(mod, name) for mod in modules))
    if hasattr(first, "generator"):
        out.generator = [mod.generator for mod in modules]
    out.members = len(modules)
    if hasattr(out, "set_impl"):   # the implementation is chosen anew for the stack (one member or many)
        out.set_impl()
    return out


def stack_worlds(worlds):
    """Tensor worlds (:class:`models.LinearWorld`) stacked as modules; worlds of bodies as a
    :class:`models.bodies.stack.BodyStack` (one physics call and one set of NumPy operations for all members)."""
    if all(isinstance(w, torch.nn.Module) and not hasattr(w, "envs") for w in worlds):
        return stack_modules(worlds)
    return BodyStack(worlds)


def _member_noise(setups, world, controller):
    """A :class:`models.tensors.MemberNoise` for the members' generators, where every draw of the step comes from
    the world's and the controller's Gaussian noise, in float64 on the CPU, and is a multiple of 16 values
    (then it gives each member its single run's noise, drawn ahead in blocks); else None."""
    from pitorch.models.tensors import MemberNoise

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
    noise = _member_noise(setups, world, controller)
    if noise is not None:
        world.generator = controller.generator = noise
    param_map = {id(p): getattr(controller, name) for name, p in setups[0].controller.named_parameters()}
    specs = [su.rule for su in setups]
    kinds = {type(r) for r in specs}
    if len(kinds) > 1:
        raise ValueError(f"the members' rules differ in their kind ({sorted(k.__name__ for k in kinds)}): such "
                         f"members cannot be stacked")
    kind = kinds.pop()
    if kind not in UPDATES:
        raise ConfigError(f"the loop does not know the rule {kind.__name__}: a rule is one of the records of "
                          f"train.rule_specs")
    rule = UPDATES[kind](specs, controller, model, world, param_map)
    return Setup(world, controller, model, rule, setups[0].generator,
                 extra_scalars=None, figures=None, info={"members": setups})


def member_view(loop, k: int) -> MemberView:
    """Member k of a loop as its own run's loop, for the member's own ``extra_scalars`` and ``figures``: its
    own modules get member k's current state first (:func:`member_slice`)."""
    su, single = loop.setup, loop.setup.info["members"][k]
    for stacked, one in ((su.world, single.world), (su.controller, single.controller), (su.model, single.model)):
        if not isinstance(stacked, BodyStack):   # a member's bodies are its own world already
            member_slice(stacked, one, k)
    return MemberView(loop, k)


class MemberView:
    """What a member's ``extra_scalars(loop)`` and ``figures(loop)`` read of the loop, written for one member: its
    own set-up (:func:`member_view` has copied member k's state into it first), its phase portrait, its spectrum
    window, its trajectory and the step."""

    def __init__(self, loop, k: int):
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
