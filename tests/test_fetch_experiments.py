"""Fetch experiments: typed CLI (--help, presets, exit code 2 naming the option before any
compile), the method tables build valid trainer configs, sequential batching equals vmap,
and one Fetch training run end to end on the CPU at tiny scale writing the run folder."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from experiments import common
from experiments import fetch_common as fc
from experiments import fetch_pick_and_place, fetch_push, fetch_reach, fetch_slide

SCRIPTS = [fetch_reach, fetch_push, fetch_slide, fetch_pick_and_place]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda s: s.__name__.split(".")[-1])
def test_help_lists_every_option_and_the_backend_default(script, capsys):
    with pytest.raises(SystemExit) as e:
        script.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(fc.FetchExperiment):
        if f.name != "preset":
            assert "--" + f.name.replace("_", "-") in out
    gpu = "paper" if script is fetch_reach else "gpu"
    assert "quick=" in out and f"Default preset: 'quick' on a CPU-only JAX backend, '{gpu}' on a GPU" in out


@pytest.mark.parametrize("argv, word", [
    (["--steps", "1234"], "--steps"),            # not a multiple of num_envs x 50
    (["--steps", "200"], "--steps"),             # fewer iterations than eval_every
    (["--eval-every", "7"], "--eval-every"),     # does not divide the iterations
    (["--num-envs", "0"], "--num-envs"),
    (["--eval-episodes", "50"], "--eval-episodes"),
    (["--batching", "gpu"], "--batching"),
    (["--methods", "nonsense"], "nonsense"),
    (["--methods", "PEHID[hid_weight=x]"], "not a Python literal"),
    (["--methods", "PEHID[no_such_field=1]"], "--methods variant"),
    (["--methods", "PEHID[hid_weight=-1.0]"], "hid_weight"),  # the config's own validation
    (["--seeds", "x"], "--seeds"),
    (["--hid-weight", "-1"], "--hid-weight"),
    (["--hid-sampling", "k"], "--hid-sampling"),
    (["--hid-inert-actions", "drop"], "--hid-inert-actions"),
    (["--physics", "timestep=0.01"], "--physics"),   # not a solver lever
    (["--physics", "substeps=ten"], "--physics"),
    (["--physics", "ls_iterations=0"], "--physics"),
    (["--physics", "substeps=500"], "--physics"),    # FetchConfig's own cap (200)
])
def test_bad_values_exit_2_naming_the_option(argv, word, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        fetch_slide.main(["--preset", "quick", "--out", str(tmp_path / "run"), *argv])
    assert e.value.code == 2
    assert word in capsys.readouterr().err


def test_skipping_the_gripper_dim_is_refused_where_the_gripper_moves(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        fetch_pick_and_place.main(["--preset", "quick", "--out", str(tmp_path / "run"), "--hid-inert-actions", "skip"])
    assert e.value.code == 2 and "FetchPickAndPlace moves its gripper" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # rejected before the run folder (and any compile)


def test_cli_exit_code_from_the_shell():
    proc = subprocess.run([sys.executable, "-m", "experiments.fetch_push", "--steps", "1234"], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 2 and "--steps" in proc.stderr


def test_physics_overrides_reach_the_env():
    assert fc.parse_physics("") == {}
    assert fc.parse_physics(" ls_iterations=4 , substeps=10") == {"ls_iterations": 4, "substeps": 10}
    with pytest.raises(ValueError, match="twice"):
        fc.parse_physics("substeps=10,substeps=20")
    assert fc.parse_physics("fast") == {"substeps": 10, "ls_iterations": 4}  # envs.fetch.FAST_PHYSICS
    assert fc.parse_physics("fast,iterations=6") == {"substeps": 10, "ls_iterations": 4, "iterations": 6}
    with pytest.raises(ValueError, match="substeps is given twice"):
        fc.parse_physics("fast,substeps=20")
    with pytest.raises(ValueError, match="neither 'fast'"):
        fc.parse_physics("faster")
    assert fc.parse_physics("fast,finger_condim=3") == {"substeps": 10, "ls_iterations": 4, "finger_condim": 3}
    with pytest.raises(ValueError, match="finger_condim must be one of"):
        fc.parse_physics("finger_condim=2")
    assert fc.parse_physics("fast,solve_head=3") == {"substeps": 10, "ls_iterations": 4, "solve_head": 3}
    with pytest.raises(ValueError, match="solve_head must be 0"):
        fc.parse_physics("solve_head=8")  # iterations 8: the head must leave some to the tail
    assert fc.make_env("FetchPush", "vmap", "solve_head=3")._solve.batched_traces == 0  # the compacted solve
    pair_dims = lambda env: {n: int(env.mj_model.pair_dim[i]) for i, n in enumerate(
        mujoco.mj_id2name(env.mj_model, mujoco.mjtObj.mjOBJ_PAIR, i) for i in range(env.mj_model.npair))}
    default, condim3 = pair_dims(fc.make_env("FetchPush", "vmap", "")), pair_dims(fc.make_env("FetchPush", "vmap", "finger_condim=3"))
    assert {n for n in default if default[n] != condim3[n]} == {n for n in default if "finger" in n}
    assert {condim3[n] for n in condim3 if "finger" in n} == {3} and {default[n] for n in default if "finger" in n} == {4}
    env = fc.make_env("FetchPush", "vmap", "ls_iterations=4,iterations=6")
    assert (env.config.ls_iterations, env.config.iterations) == (4, 6)
    assert (env.mj_model.opt.ls_iterations, env.mj_model.opt.iterations) == (4, 6)


def test_default_preset_follows_the_backend():
    presets = {"paper": {"steps": 1}, "quick": {"steps": 2}}
    assert list(fc.presets_for_backend(presets, "cpu")) == ["quick", "paper"]
    assert list(fc.presets_for_backend(presets, "gpu")) == ["paper", "quick"]
    presets["gpu"] = {"steps": 3}  # the Table-1 tasks' GPU layout, where an experiment has one
    assert list(fc.presets_for_backend(presets, "gpu")) == ["gpu", "paper", "quick"]
    assert list(fc.presets_for_backend(presets, "cpu"))[0] == "quick"


# FetchReach has no gpu preset (its paper preset is 50k env steps)
@pytest.mark.parametrize("table, preset", [("table1", "paper"), ("table1", "gpu"), ("table1", "quick"),
                                           ("reach", "paper"), ("reach", "quick")])
def test_every_method_builds_a_valid_config_of_its_family(table, preset):
    table = {"table1": fc.TABLE1_METHODS, "reach": fc.REACH_METHODS}[table]
    values = dict(fetch_reach.PRESETS[preset]) if table is fc.REACH_METHODS else (
        {"paper": {}, "gpu": fc.GPU_TABLE1, "quick": fc.QUICK_TABLE1}[preset])
    exp = (fetch_reach.ReachExperiment if table is fc.REACH_METHODS else fc.FetchExperiment)(**values)
    exp.validate()
    for name, method in table.items():
        if fc.family_module(method.family) is None:
            continue
        config = fc.method_config(method, exp)
        assert type(config).__module__ == fc.FAMILIES[method.family].module
        assert config.num_iterations * config.num_envs * fc.EPISODE_LENGTH == exp.steps
        assert config.eval_every == exp.eval_every and config.eval_episodes == exp.eval_episodes


def test_method_choices():
    pehid = fc.method_config(fc.TABLE1_METHODS["PEHID"], fc.FetchExperiment())
    assert (pehid.rl, pehid.her_prob, pehid.hid, pehid.test, pehid.k_max, pehid.combine) == \
        ("ddpg", 0.8, "pehid", "interaction", 3, "joint")
    filtered = fc.FetchExperiment(effect_tolerance=0.01)
    assert fc.method_config(fc.TABLE1_METHODS["PEHID"], filtered).effect_tolerance == 0.01
    assert fc.method_config(fc.TABLE1_METHODS["DDPG+HER"], filtered).effect_tolerance == 0.0  # no HID pairs
    with pytest.raises(ValueError, match="--effect-tolerance"):
        fc.FetchExperiment(effect_tolerance=-1.0).validate()
    skip = fc.FetchExperiment(hid_inert_actions="skip")
    assert fc.method_config(fc.TABLE1_METHODS["PEHID"], skip).hid_inert_actions == "skip"
    assert fc.method_config(fc.TABLE1_METHODS["DDPG+HER"], skip).hid_inert_actions == "fit"  # no HID loss
    assert fc.method_config(fc.REACH_METHODS["PCHID+PPO"], fetch_reach.ReachExperiment(hid_inert_actions="skip")) \
        .hid_inert_actions == "skip"
    assert fc.FetchExperiment().iterations == 625  # 1.25M / (40 x 50): baselines' ~658 cycles of 38 episodes
    alone = fc.method_config(fc.TABLE1_METHODS["PEHID alone"], fc.FetchExperiment(k_max=5))
    assert (alone.rl, alone.k_max, alone.her_prob) == ("none", 5, 0.0)
    ddpg = fc.method_config(fc.TABLE1_METHODS["DDPG"], fc.FetchExperiment())
    assert (ddpg.her_prob, ddpg.hid, ddpg.replay_transitions) == (0.0, "none", fc.PAPER_STEPS)
    pchid = fc.method_config(fc.REACH_METHODS["PCHID"], fetch_reach.ReachExperiment(hid_sampling="slots"))
    assert (pchid.hid, pchid.hid_sampling) == ("pchid", "slots")
    faster = fc.method_config(fc.REACH_METHODS["PCHID"], fetch_reach.ReachExperiment(k_growth_window=20,
                                                                                      k_growth_threshold=0.05))
    assert (faster.k_growth_window, faster.k_growth_threshold) == (20, 0.05)
    assert (pehid.k_growth_window, pehid.k_growth_threshold) == (100, 0.03)  # the paper's rule by default
    narrow = fc.method_config(fc.REACH_METHODS["PCHID std 0.2"], fetch_reach.ReachExperiment())
    assert (narrow.rl, narrow.hid) == ("none", "pchid") and np.exp(narrow.init_log_std) == pytest.approx(0.2)
    narrowing = fc.method_config(fc.REACH_METHODS["PCHID std 1 to 0.2"], fetch_reach.ReachExperiment())
    assert (narrowing.rl, narrowing.init_log_std) == ("none", 0.0) and np.exp(narrowing.final_log_std) == pytest.approx(0.2)
    her_narrowing = fc.method_config(fc.REACH_METHODS["PCHID+HER std 1 to 0.2"], fetch_reach.ReachExperiment())
    assert (her_narrowing.rl, her_narrowing.her_prob, her_narrowing.combine) == ("ppo", 0.8, "joint")
    assert np.exp(her_narrowing.final_log_std) == pytest.approx(0.2)
    control = fc.method_config(fc.REACH_METHODS["PPO+HER std 1 to 0.2"], fetch_reach.ReachExperiment())
    assert (control.hid, control.her_prob, control.final_log_std) == ("none", 0.8, her_narrowing.final_log_std)
    for name, combine in (("PCHID+PPO std 1 to 0.2", "joint"), ("PCHID+PPO average std 1 to 0.2", "average")):
        fig5c = fc.method_config(fc.REACH_METHODS[name], fetch_reach.ReachExperiment())
        assert (fig5c.combine, fig5c.her_prob, fig5c.final_log_std) == (combine, 0.0, her_narrowing.final_log_std)
    assert set(fc.TABLE1) <= set(fc.TABLE1_METHODS) and set(fc.REACH_FIG4 + fc.REACH_FIG5C) <= set(fc.REACH_METHODS)
    # results.md's paper column: a std-schedule variant shows its base method's claim, named
    assert set(fc.REACH_PAPER) <= set(fc.REACH_METHODS)
    assert fc.REACH_PAPER["PCHID std 1 to 0.2"] == "PCHID: " + fc.REACH_PAPER["PCHID"]


def test_method_variants_set_fields_last_and_group_with_their_base():
    """``--methods NAME[field=value;...]``: the variant's fields win over the experiment's options
    (--hid-weight here), and a variant differing only in VMAPPABLE fields trains with its base."""
    requested = "PEHID,PEHID[hid_weight=0.1;actor_lr=5e-4],DDPG+HER"
    methods = fc.with_variants(requested, fc.TABLE1_METHODS)
    exp = fc.FetchExperiment(methods=requested, hid_weight=1.0)
    assert fc.select(exp, methods, {}) == ["PEHID", "PEHID[hid_weight=0.1;actor_lr=5e-4]", "DDPG+HER"]
    base, variant = (fc.method_config(methods[n], exp) for n in ("PEHID", "PEHID[hid_weight=0.1;actor_lr=5e-4]"))
    assert (base.hid_weight, variant.hid_weight, variant.actor_lr) == (1.0, 0.1, 5e-4)
    assert dataclasses.replace(variant, hid_weight=1.0, actor_lr=base.actor_lr) == base
    configs = {n: fc.method_config(methods[n], exp) for n in fc.select(exp, methods, {})}
    assert [[n for n, _ in g] for g in common.vmap_groups(configs)] == [
        ["PEHID", "PEHID[hid_weight=0.1;actor_lr=5e-4]"], ["DDPG+HER"]]
    assert common.figures_with_variants({"t": {"methods": ["DDPG+HER", "PEHID"]}}, list(configs)) == {
        "t": {"methods": ["DDPG+HER", "PEHID", "PEHID[hid_weight=0.1;actor_lr=5e-4]"]}}
    for bad, match in (("PEHID[hid_weight]", "not field=value"), ("Nope[k_max=2]", "unknown method 'Nope'"),
                       ("PEHID[k_max=2", "not NAME"), ("PEHID[k_max=[1]]", "not NAME")):
        with pytest.raises(ValueError, match=match):
            fc.with_variants(bad, fc.TABLE1_METHODS)


def test_sequential_batching_equals_vmap():
    def f(x, tree, c):
        return {"a": jnp.sin(x) * c + tree["y"].sum(), "b": tree["y"] * x}

    g = fc.sequential_batching(f)
    x = jnp.arange(3.0)
    tree = {"y": jnp.arange(12.0).reshape(3, 4)}
    c = jnp.float32(2.0)
    want = jax.vmap(f, in_axes=(0, 0, None))(x, tree, c)
    got = jax.jit(jax.vmap(g, in_axes=(0, 0, None)))(x, tree, c)
    jax.tree.map(np.testing.assert_allclose, got, want)
    # nested (seeds x envs) and unbatched calls
    xx, tt = jnp.stack([x, x + 1]), {"y": jnp.stack([tree["y"], -tree["y"]])}
    want = jax.vmap(jax.vmap(f, in_axes=(0, 0, None)), in_axes=(0, 0, None))(xx, tt, c)
    got = jax.vmap(jax.vmap(g, in_axes=(0, 0, None)), in_axes=(0, 0, None))(xx, tt, c)
    jax.tree.map(np.testing.assert_allclose, got, want)
    jax.tree.map(np.testing.assert_allclose, g(x[0], {"y": tree["y"][0]}, c), f(x[0], {"y": tree["y"][0]}, c))


def test_fetch_training_end_to_end_on_cpu(tmp_path):
    """FetchReach, DDPG+HER and a variant of it (one vmapped program): 2 envs x 1 iteration, 2
    gradient steps, 100 evaluation episodes, through the real CLI; summary.json has the schema,
    the table and plots are written, for the variant too."""
    out = tmp_path / "run"
    variant = "DDPG+HER[her_prob=0.5]"
    argv = ["--preset", "quick", "--methods", f"DDPG+HER,{variant}", "--vmap-methods", "true",
            "--seeds", "1", "--steps", "100", "--num-envs", "2",
            "--eval-every", "1", "--eval-episodes", "100", "--updates-per-iteration", "2", "--batch-size", "32",
            "--hid-batch-size", "32", "--hidden", "32", "--hid-buffer-size", "1000", "--compile-cache", "",
            "--out", str(out)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-m", "experiments.fetch_reach", *argv], capture_output=True, text=True,
                          timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2/2" in proc.stdout and "train success" in proc.stdout and "eta" in proc.stdout  # progress lines
    data = json.loads((out / "summary.json").read_text())
    assert {"experiment", "config", "device", "jax_version", "wall_clock_s", "methods", "table"} <= set(data)
    assert data["experiment"] == "fetch_reach" and data["config"]["steps"] == 100
    r = data["methods"]["DDPG+HER"]
    assert {"success_mean", "success_std", "seeds", "env_steps", "family"} <= set(r)
    assert r["seeds"] == 1 and r["env_steps"] == 100 and r["family"] == "ddpg" and 0.0 <= r["success_mean"] <= 1.0
    results_md = (out / "results.md").read_text()
    assert f"| DDPG+HER | ddpg | {r['success_mean']:.2f} ± 0.00 | {r['success_per_seed'][0]:.3f} |" in results_md
    assert "training success by episode" in results_md and "1.25M" not in results_md  # Reach's claims are per episode
    assert data["paper_env_steps"] is None
    assert (out / "success_vs_steps.png").stat().st_size > 0
    assert (out / "methods" / "DDPG+HER.json").exists() and (out / "methods" / f"{variant}.json").exists()
    assert f"| {variant} | ddpg |" in results_md and data["config"]["methods"] == f"DDPG+HER,{variant}"
    assert data["methods"][variant]["trained_with"] == ["DDPG+HER", variant]
    curves = json.loads((out / "curves.json").read_text())
    assert curves["FetchReach: success vs env steps"]["DDPG+HER"]["x"] == [100]
    assert curves["FetchReach: success vs env steps"][variant]["x"] == [100]


def test_first_reaching_and_success_at_episode():
    result = {"episodes": 40, "curves": {"eval_success_per_seed": [[0.1, 0.95, 1.0], [0.2, 0.85, 1.0]],
                                         "env_steps": [500, 1000, 1500], "wall_clock_s": [60.0, 70.0, 80.0],
                                         "train_success_per_seed": [[0, 0, 1, 1], [0, 1, 1, 1]]}}
    # the seed mean 0.9 at 1000 steps reaches 0.9 (float sums give 0.8999999999999999)
    assert fc.first_reaching(result, 0.9) == {"env_steps": 1000, "wall_clock_s": 70.0}
    assert fc.first_reaching(result, 0.91) == {"env_steps": 1500, "wall_clock_s": 80.0}
    # float32 storage of 180 / 200 episodes: 0.89999998 counts as 0.9
    f32 = {"curves": {"eval_success_per_seed": [[float(np.float32(0.5)), float(np.float32(180 / 200))]],
                      "env_steps": [500, 1000], "wall_clock_s": [60.0, 70.0]}}
    assert fc.first_reaching(f32, 0.9) == {"env_steps": 1000, "wall_clock_s": 70.0}
    assert fc.first_reaching(result, 1.01) is None
    # 10 episodes per iteration: episode 20 -> the mean of iterations 0-1 over the last 50 episodes (all of them)
    assert fc.success_at_episode(result, 20) == pytest.approx(0.25)
    assert fc.success_at_episode(result, 40, window=20) == pytest.approx(1.0)
    assert fc.success_at_episode(result, 200) is None
