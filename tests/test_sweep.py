"""Sweeps in one jit (jaxforge/experiment/sweep.py): the flag's checks before anything compiles, a
2-configuration x 2-seed sweep equal to the four runs done one by one, the report, and --config."""

import json

import jax
import numpy as np
import pytest
from test_train import tiny

from jaxforge import training
from jaxforge.agents.ppo import make_train
from jaxforge.evaluate.seeds import seed_summary
from jaxforge.experiment import build_env, experiment_from_args, load_runs
from jaxforge.experiment import sweep as sweeps
from jaxforge.experiment.evaluation import policy_controllers
from jaxforge.experiment.rundir import save_checkpoint, save_config
from jaxforge.training import Trainer


@pytest.mark.parametrize("entry, message", [
    ("hidden=8,16", "--sweep hidden: hidden (ppo section) sets a shape"),
    ("num-envs=8,16", "--sweep num-envs: num_envs (ppo section) sets a shape"),
    ("learning-rate=1e-3", "--sweep learning-rate: unknown name"),
    ("lr=1e-3,abc", "--sweep lr=1e-3,abc: 'abc' is not a number"),
    ("lr=1e-3,2", "--sweep lr=2: lr must be in (0, 1), got 2.0"),
    ("w-exit=1,-1", "--sweep w-exit=-1: w_exit must be finite and >= 0"),
    ("gae-lambda=0.9,0.9", "0.9 is given twice"),
    ("lr", "expected NAME=V1,V2"),
    ("lr=", "expected a comma-separated list"),
])
def test_a_bad_sweep_is_refused_before_anything_compiles(tmp_path, count_compiles, capsys, entry, message):
    with count_compiles() as seen:
        assert training.main(["--sweep", entry, "--runs-dir", str(tmp_path)]) == 2
    assert seen.compiled == [] and seen.traced == []
    err = capsys.readouterr().err
    assert message in err
    if "unknown" in message or "shape" in message or "NAME=" in message:
        assert "lr, ent-coef, clip-eps, gae-lambda, gamma, vf-coef, max-grad-norm, w-even, w-heat, w-move, w-exit" in err
    with pytest.raises(ValueError, match="given twice"):
        experiment_from_args(["--sweep", "lr=1e-4", "--sweep", "lr=3e-4"]).validate()
    assert not (tmp_path / "normal-0").exists()


def test_the_grid_is_the_product_of_the_flags_first_flag_slowest():
    exp = experiment_from_args(["--sweep", "lr=1e-4,3e-4,1e-3", "--sweep", "ent-coef=0,0.01", "--num-seeds", "4"])
    configs = exp.sweep_configs()
    assert configs == [{"lr": lr, "ent_coef": e} for lr in (1e-4, 3e-4, 1e-3) for e in (0.0, 0.01)]
    assert exp.num_runs == 24
    hp = sweeps.hyperparameters(configs, 4)
    assert hp["lr"].shape == (24,) and hp["lr"].dtype == np.float32
    np.testing.assert_allclose(hp["lr"][[0, 3, 4, 23]], [1e-4, 1e-4, 1e-4, 1e-3])  # run = config * seeds + seed
    np.testing.assert_allclose(hp["ent_coef"][[3, 4, 8]], [0.0, 0.01, 0.0])
    assert experiment_from_args([]).sweep_configs() == [{}] and experiment_from_args([]).num_runs == 1


def test_a_sweep_of_two_configurations_and_two_seeds_equals_the_four_runs_one_by_one(tmp_path):
    # Two learning rates; every other swept value is traced too (one value each), the reward weight included.
    entries = ("lr=3e-4,3e-3", "ent-coef=0.01", "clip-eps=0.1", "gae-lambda=0.9", "w-even=0.5")
    # The safety filter off and one epoch of one minibatch: the smallest program (compile time), same mechanism.
    exp = tiny(tmp_path, num_seeds=2, total_timesteps=16 * 8 * 2, safety_filter="off", update_epochs=1,
               num_minibatches=1).replace(run=dict(sweep=entries))
    trainer = Trainer(exp)
    assert trainer.num_runs == 4 and sorted(trainer.hp) == ["clip_eps", "ent_coef", "gae_lambda", "lr", "w_even"]
    start = trainer.initial_state()
    state, m = trainer.chunk(start)
    swept = jax.device_get(state.params)
    keys = jax.random.split(jax.random.PRNGKey(exp.run.seed), 2)
    singles = []
    for c, config in enumerate(trainer.configs):
        one = sweeps.apply(exp.replace(run=dict(sweep=())), config)  # the configuration's values, static
        assert one.ppo.lr == config["lr"] and one.env.w_even == 0.5 and one.ppo.clip_eps == 0.1
        env, env_params = build_env(one)
        assert float(env_params.reward.even) == 0.5
        init, chunk, _, _ = make_train(one.ppo, env, env_params)
        chunk = jax.jit(chunk)
        for s in range(2):
            r = c * 2 + s
            # The run's own start is init(seed's key): the sweep's run r starts there too (one compile of init
            # for all four, checked on the rollout keys and the environments).
            first = jax.tree.map(lambda x: x[r], start)
            if c == 0 and s == 0:
                own = jax.jit(init)(keys[s])
                for a, b in zip(jax.tree.leaves(own), jax.tree.leaves(first)):
                    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6)
            np.testing.assert_array_equal(first.rng, jax.random.split(keys[s], 3)[2])
            ref, ref_m = chunk(first)
            for a, b in zip(jax.tree.leaves(jax.device_get(ref.params)), jax.tree.leaves(swept)):
                np.testing.assert_allclose(b[r], a, rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(m["value_loss"][r], ref_m["value_loss"], rtol=1e-4)
            assert int(m["env_steps"][r, -1]) == int(ref_m["env_steps"][-1]) == 16 * 8 * 2
            singles.append(jax.device_get(ref.params))
    # The comparison has teeth: the two learning rates and the two seeds give four different policies.
    kernels = [np.asarray(p["params"]["actor_out"]["kernel"]) for p in singles]
    assert all(not np.allclose(kernels[i], kernels[j]) for i in range(4) for j in range(i + 1, 4))
    # The sweep's run directory read back whole (what `python -m jaxforge.evaluate RUN_DIR` evaluates): every
    # configuration x seed, run c * num_seeds + s, and the configuration count for drl_config<c>[_seed<s>].
    run_dir = tmp_path / "sweep-run"
    run_dir.mkdir()
    save_config(run_dir, exp)
    save_checkpoint(run_dir, state, exp, {"env_steps": 16 * 8 * 2})
    artifact, params, obs_norm, configs = load_runs(run_dir)
    assert configs == 2
    for r, single in enumerate(singles):
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(params)):
            np.testing.assert_allclose(np.asarray(b[r]), a, rtol=1e-4, atol=1e-6)
    names = [c.name for c in policy_controllers(artifact.policy, params, obs_norm, 2, configs)]
    assert names[::2] == ["drl_config0", "drl_config0_seed1", "drl_config1", "drl_config1_seed1"]


def _fake_result(fractions: dict, overheated: dict, scenario="train") -> dict:
    """An eval.json of a sweep's controllers with given per-seed desired fractions (no training needed)."""
    per = {}
    for c, values in fractions.items():
        for s, v in enumerate(values):
            for suffix, shift in (("", 0.0), ("_deterministic", 0.01)):
                name = f"drl_config{c}" + (f"_seed{s}" if s else "") + suffix
                per[name] = dict(fraction_desired=v + shift, fraction_required=1.0, pieces_scrapped=0,
                                 episodes_overheated=overheated[c][s], mean_abs_error=2.0, worst_abs_error=5.0,
                                 kwh_per_tonne=450.0, mean_return=100.0)
    return {"episodes": 50, "primary_scenario": scenario,
            "scenarios": {scenario: {"controllers": per, "seeds": seed_summary(per)}}}


def test_the_report_picks_the_best_configuration_and_writes_a_config_that_train_takes(tmp_path):
    exp = experiment_from_args(["--sweep", "lr=1e-4,3e-4,1e-3", "--num-seeds", "3", "--preset", "paper",
                                "--name", "sw", "--runs-dir", str(tmp_path)])
    configs = exp.sweep_configs()
    # Configuration 1 has the best mean; 2 ties with 1 on the mean but overheats more.
    result = _fake_result({0: [0.90, 0.92, 0.91], 1: [0.95, 0.97, 0.96], 2: [0.96, 0.96, 0.96]},
                          {0: [0, 0, 0], 1: [0, 0, 0], 2: [1, 0, 2]})
    out = sweeps.write_report(tmp_path, exp, configs, result, log=lambda msg: None)
    assert out["best"] == 1 and out["best_values"] == {"lr": 3e-4}
    row = out["configs"][1]["scenarios"]["train"]["stochastic"]["fraction_desired"]
    assert row["n"] == 3 and row["mean"] == pytest.approx(0.96) and row["ci_low"] <= 0.96 <= row["ci_high"]
    table = (tmp_path / "sweep.md").read_text()
    assert "| 1 **(best)** | 0.0003 | train | stochastic | 3 | 96.00 [95.00, 97.00] (IQM 96.00)" in table
    assert "| 2 | 0.001 | train | stochastic | 3 | 96.00 [96.00, 96.00]" in table
    assert (tmp_path / "sweep.png").stat().st_size > 0
    # best_config.json: the best values, no sweep, a fresh name; --config takes it, flags given replace its
    # values, and its preset's values are not applied over it again (lr 3e-4 stays, though --preset paper has 1e-4).
    best = experiment_from_args(["--config", str(tmp_path / "best_config.json")])
    assert best.ppo.lr == 3e-4 and best.run.sweep == () and best.run.name == "" and best.run.num_seeds == 3
    assert best.ppo.clip_eps == 0.02 and best.run.preset == "paper"  # the rest of the swept experiment
    assert best == sweeps.best_experiment(exp, {"lr": 3e-4})
    again = experiment_from_args(["--config", str(tmp_path / "best_config.json"), "--num-seeds", "5"])
    assert again.run.num_seeds == 5 and again.ppo.lr == 3e-4
    # A run's own config.json is a config file as well.
    (tmp_path / "config.json").write_text(json.dumps(dict(exp.to_json(), env_description={"line": "x"})))
    assert experiment_from_args(["--config", str(tmp_path / "config.json")]) == exp
    with pytest.raises(ValueError, match="--config .*nope.json: no such file"):
        experiment_from_args(["--config", str(tmp_path / "nope.json")])
    (tmp_path / "flat.json").write_text('{"learning_rate": 1}')
    with pytest.raises(ValueError, match=r"--config .*flat.json: unknown section\(s\) \['learning_rate'\]"):
        experiment_from_args(["--config", str(tmp_path / "flat.json")])
    (tmp_path / "bad.json").write_text('{"ppo": {"learning_rate": 1}}')
    with pytest.raises(ValueError, match=r"--config .*bad.json: .*unknown field\(s\) \['learning_rate'\]"):
        experiment_from_args(["--config", str(tmp_path / "bad.json")])
