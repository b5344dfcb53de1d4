"""python -m train.defaults: a study that chooses a body's settings on tuning seeds and evaluates them on others; its
success rule (the rule's ratio to the best floor of the same seed), the Wilson interval and the CLI's errors."""

import json
import math

import pytest

from pitorch.train.config import apply_overrides
from pitorch.train.defaults import main, score, wilson
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.experiments.floors import claim_lines, floor_report, seed_success


def _wilson_closed_form(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k, n", [(0, 8), (3, 8), (7, 8), (8, 8), (12, 20)])
def test_wilson_interval_is_the_closed_form(k, n):
    assert wilson(k, n) == pytest.approx(_wilson_closed_form(k, n), abs=1e-12)


def _results(rule_speed, rule_upright=None, floors=(0.01, 0.02, 0.015, 0.005)):
    names = ("uniform", "colored", "pink", "random")
    out = {v: {"world/speed": s, "world/coverage": 3.0} for v, s in zip(names, floors, strict=True)}
    out["tipi"] = {"world/speed": rule_speed, "world/coverage": 4.0}
    if rule_upright is not None:
        for v in out:
            out[v]["world/upright"] = 0.5
        out["tipi"]["world/upright"] = rule_upright
    return out


def test_a_seed_succeeds_where_the_rule_clears_the_target_against_the_best_floor():
    swimmer = EXPERIMENTS["swimmer"].config()              # speed >= 3x the best floor (here colored's 0.02)
    assert seed_success(swimmer, _results(0.061), "tipi") == {"success": True, "ratio": pytest.approx(3.05),
                                                              "value": 0.061, "failed": []}
    miss = seed_success(swimmer, _results(0.059), "tipi")
    assert not miss["success"] and miss["failed"] == ["world/speed"]
    hopper = EXPERIMENTS["hopper"].config()                # and upright >= 0.8 for a body that tilts
    assert seed_success(hopper, _results(0.07, 0.85), "tipi")["success"]
    fell = seed_success(hopper, _results(0.07, 0.6), "tipi")
    assert fell["failed"] == ["world/upright"] and fell["ratio"] == pytest.approx(3.5)
    ant = EXPERIMENTS["ant"].config()                      # coverage >= 2x: 4 cells against 3
    assert seed_success(ant, _results(1.0), "tipi")["failed"] == ["world/coverage"]


def test_a_setting_is_scored_by_its_success_rate_and_median_ratio():
    swimmer = EXPERIMENTS["swimmer"].config()
    s = score(swimmer, [_results(x) for x in (0.1, 0.08, 0.03, 0.07)], "tipi")
    assert (s["k"], s["n"]) == (3, 4)
    assert s["median_ratio"] == pytest.approx(3.75)
    assert s["wilson95"] == pytest.approx(list(_wilson_closed_form(3, 4)))
    assert s["value_mean"] == pytest.approx(0.07)


@pytest.mark.slow
def test_a_tiny_study_runs_end_to_end(tmp_path, capsys):
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")
    rc = main(["--experiment", "swimmer", "--rule", "dep", "--grid", "dep_time_dist=4,8", "--set", "steps=40",
               "--set", "clip_steps=0", "--set", "log_every=20", "--seeds", "1:2", "--eval-seeds", "101:102",
               "--logdir", str(tmp_path), "--no-progress"])
    assert rc == 0
    (run_dir,) = tmp_path.iterdir()
    report = json.loads((run_dir / "defaults.json").read_text())
    assert [t["setting"] for t in report["trials"]] == [{"dep_time_dist": 4}, {"dep_time_dist": 8}]
    assert all(t["score"]["n"] == 2 for t in report["trials"])
    assert report["best"] in [t["setting"] for t in report["trials"]]
    assert set(report["evaluation"]) <= {"chosen", "defaults"} and report["evaluation"]["chosen"]["n"] == 2
    assert report["study_cpu_seconds"] > 0
    # one floor population serves both grid points (the floors do not read DEP's knobs)
    assert sorted(p.name for p in (run_dir / "study").iterdir()) == ["dep", "floors0"]
    members = json.loads((run_dir / "study" / "dep" / "population.json").read_text())["members"]
    assert [m["name"] for m in members] == ["dep_time_dist=4,seed=1", "dep_time_dist=4,seed=2",
                                            "dep_time_dist=8,seed=1", "dep_time_dist=8,seed=2"]
    out = capsys.readouterr().out
    assert "| dep_time_dist = " in out and "Evaluation on seeds 101-102" in out
    assert (run_dir / "defaults.md").read_text() in out


@pytest.mark.parametrize("args, message", [
    (["--experiment", "tanh-chain", "--rule", "tipi"], "not a body experiment"),
    (["--experiment", "swimmer", "--rule", "hebbian"], "--rule must be one of tipi, dep, sox, linearized"),
    (["--experiment", "swimmer", "--rule", "tipi", "--seeds", "1:8", "--eval-seeds", "8:9"], "share seeds [8]"),
    (["--experiment", "swimmer", "--rule", "tipi", "--grid", "seed=1,2"], "seeds are not a grid axis"),
    (["--experiment", "swimmer", "--rule", "tipi", "--set", "variants=tipi"], "variants is chosen by the study"),
    (["--experiment", "swimmer", "--rule", "tipi", "--grid", "lr=-1"], "lr"),
    (["--experiment", "nosuch", "--rule", "tipi"], "unknown experiment 'nosuch'"),
])
def test_bad_arguments_exit_2_with_the_reason(args, message, tmp_path, capsys):
    assert main([*args, "--logdir", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err


def test_a_floor_that_never_moved_and_a_failed_run_are_scored():
    swimmer = EXPERIMENTS["swimmer"].config()
    still = _results(0.05, floors=(0.0, 0.0, 0.0, 0.0))
    assert seed_success(swimmer, still, "tipi")["success"]             # any motion beats floors that never moved
    assert not seed_success(swimmer, _results(0.0, floors=(0.0, 0.0, 0.0, 0.0)), "tipi")["success"]
    for speed, holds in ((0.05, True), (0.0, False)):     # the claims judge alike: a still rule beats no floor
        (claim,) = [c for c in claim_lines(swimmer, _results(speed, floors=(0.0,) * 4), "tipi",
                                           floor_report(swimmer, _results(speed, floors=(0.0,) * 4)))
                    if c.quantity == "tipi world/speed / floor"]
        assert claim.holds is holds
    failed = {v: r for v, r in _results(0.1).items() if v != "tipi"}   # the rule's run diverged: no results
    s = score(swimmer, [_results(0.1), failed, still], "tipi")
    assert (s["k"], s["n"]) == (2, 3) and s["per_seed"][1]["failed"] == ["the run failed (diverged)"]
    assert math.isfinite(s["ratio_mean"]) and s["ratio_mean"] == pytest.approx(5.0)   # the infinite ratio left out
    with pytest.raises(ValueError, match="logged none of the targets"):
        seed_success(swimmer, {v: {"world/coverage": 1.0} for v in ("tipi", "uniform")}, "tipi")


def test_variant_scalars_undo_flat_scalars():
    from pitorch.train.scalars import flat_scalars, variant_scalars

    named = {"dep": {"world/speed": 0.1, "info/pi_estimate": 2.0}, "uniform": {"world/speed": 0.01}}
    assert flat_scalars(named)["dep/world/speed"] == 0.1
    assert variant_scalars(flat_scalars(named)) == named


def _body_model(world):
    """The MuJoCo model of a world's first body: its actuators' gains and biases."""
    return world.mujoco_envs()[0].unwrapped.model


def _world(env_id: str, **kwargs):
    from models import GymWorld

    return GymWorld(env_id, batch=1, **kwargs)


def _setups(experiment, cfg) -> dict:
    """Each variant's setup, as the runner builds it."""
    import torch

    from pitorch.train.runner import build_setup

    return {name: build_setup(experiment, cfg, options, "cpu", torch.float64)
            for name, options in experiment.variants(cfg)}


def test_the_cheetahs_softer_servos_chosen_by_its_study_reach_its_bodies():
    """HalfCheetah's default servo gain is the study's choice (servo_kp 2, docs/defaults.md), the other bodies keep
    4, and the built world drives its bodies with it: each actuator's gain is the motor's largest torque times
    servo_kp over the joint's half range, as a world built with servo_kp=2 has."""
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")
    import torch

    cheetah = EXPERIMENTS["halfcheetah"]
    cfg = apply_overrides(cheetah.config(), {"variants": "dep", "batch": 1})
    assert (cfg.actuation, cfg.servo_kp, cfg.dep_kappa) == ("servo", 2.0, 2.0)
    assert EXPERIMENTS["swimmer"].config().servo_kp == EXPERIMENTS["hopper"].config().servo_kp == 4.0
    built = _body_model(_setups(cheetah, cfg)["dep"].world)
    ref = _body_model(_world("HalfCheetah-v5", velocities=True, actuation="servo", servo_kp=2.0))
    assert torch.equal(torch.from_numpy(built.actuator_gainprm.copy()), torch.from_numpy(ref.actuator_gainprm.copy()))
    stiff = _body_model(_world("HalfCheetah-v5", velocities=True, actuation="servo", servo_kp=4.0))
    assert not (stiff.actuator_gainprm == built.actuator_gainprm).all()


def test_the_humanoids_settings_chosen_by_its_studies_reach_its_rules_and_motors():
    """The humanoid's defaults are its studies' choices (docs/defaults.md): the body's torques, DEP's κ = 10 (the
    pre-activation's norm over 17 motors) and TiPI's ε_C = 3, with ``servo_kp`` 8 for its servos. The built setups
    carry them: DEP's controller normalizes to κ = 10, TiPI's rule steps with ε_C = 3, the world's actuators are
    the body's own motors, and ``--set actuation=servo`` gives the servos of a world built with ``servo_kp=8``
    (gains and biases), not those of ``servo_kp`` 4; the ant keeps the bodies' torques, with the small κ, ε_C and
    Sox rate of its own studies."""
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")

    humanoid = EXPERIMENTS["humanoid"]
    cfg = apply_overrides(humanoid.config(), {"variants": "tipi,dep", "batch": 1})
    assert (cfg.actuation, cfg.servo_kp, cfg.dep_kappa, cfg.lr) == ("torque", 8.0, 10.0, 3.0)
    ant = EXPERIMENTS["ant"].config()
    assert (ant.actuation, ant.dep_kappa, ant.lr, ant.sox_lr) == ("torque", 0.45, 1.0, 1.0)   # its own studies'
    setups = _setups(humanoid, cfg)
    assert setups["dep"].controller.kappa == 10.0 and setups["tipi"].rule.lr == 3.0
    torques = _body_model(_world("Humanoid-v5"))
    assert (_body_model(setups["dep"].world).actuator_biastype == torques.actuator_biastype).all()
    built = _body_model(_setups(humanoid, apply_overrides(cfg, {"actuation": "servo"}))["dep"].world)
    servo = _body_model(_world("Humanoid-v5", actuation="servo", servo_kp=8.0))
    for prm in ("actuator_gainprm", "actuator_biasprm", "actuator_biastype"):
        assert (getattr(built, prm) == getattr(servo, prm)).all(), prm
    for other in (_world("Humanoid-v5", actuation="servo", servo_kp=4.0), _world("Humanoid-v5")):
        assert not (built.actuator_gainprm == _body_model(other).actuator_gainprm).all()


def test_the_hoppers_settings_chosen_by_its_studies_reach_its_rules_sensors_and_motors():
    """The hopper's defaults are its studies' choices (docs/defaults.md): servos sensing the torso's tilt, DEP's
    κ = 0.6 and Sox's ε_C = 1 (TiPI keeps 0.3). The built setups carry them: DEP's controller normalizes to 0.6,
    Sox's rule steps with 1, the sensors are the three joint angles and the tilt's two components, and the
    actuators are the servos of a world built with ``actuation="servo"`` (gains and biases), not the torques."""
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")

    hopper = EXPERIMENTS["hopper"]
    cfg = apply_overrides(hopper.config(), {"variants": "tipi,dep,sox", "batch": 1})
    assert (cfg.actuation, cfg.orientation, cfg.servo_kp, cfg.dep_kappa, cfg.sox_lr, cfg.lr) == \
        ("servo", True, 4.0, 0.6, 1.0, 0.3)
    setups = _setups(hopper, cfg)
    assert setups["dep"].controller.kappa == 0.6 and setups["sox"].rule.lr == 1.0 and setups["tipi"].rule.lr == 0.3
    world = setups["dep"].world
    assert (world.n_sensors, world.n_motors) == (5, 3)
    built = _body_model(world)
    servo = _body_model(_world("Hopper-v5", orientation=True, actuation="servo", servo_kp=4.0))
    for prm in ("actuator_gainprm", "actuator_biasprm", "actuator_biastype"):
        assert (getattr(built, prm) == getattr(servo, prm)).all(), prm
    assert not (built.actuator_biastype == _body_model(_world("Hopper-v5")).actuator_biastype).all()


def test_the_ants_settings_chosen_by_its_studies_reach_its_rules_on_its_torques():
    """The ant's defaults are its studies' choices (docs/defaults.md): the body's torques, DEP's κ = 0.45, TiPI's
    ε_C = 1 and Sox's 1. The built setups carry them, and its actuators are the body's own motors."""
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")

    ant = EXPERIMENTS["ant"]
    cfg = apply_overrides(ant.config(), {"variants": "tipi,dep,sox", "batch": 1})
    setups = _setups(ant, cfg)
    assert setups["dep"].controller.kappa == 0.45
    assert setups["tipi"].rule.lr == 1.0 and setups["sox"].rule.lr == 1.0
    built = _body_model(setups["dep"].world)
    assert (built.actuator_biastype == _body_model(_world("Ant-v5")).actuator_biastype).all()
    assert not (built.actuator_biastype == _body_model(_world("Ant-v5", actuation="servo")).actuator_biastype).all()
