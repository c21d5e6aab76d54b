"""Evaluation: metrics, recipe search, PID limits, the gradient optimum, and the CLI on a tiny run."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.env import EnvConfig, HeatingEnv, wrap
from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.optimum import OptimumConfig, episode_loss, optimise
from jaxforge.evaluate.rollout import cost, episode_keys, metrics, run_controllers, run_episodes
from jaxforge.twin import MW, LineConfig

ENV = wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=10))))


@pytest.fixture(scope="module")
def nominal():
    return ENV.default_params("nominal")


def test_metrics_on_hand_made_exit_records():
    exit_t = np.array([[1070.0, 1065.0, 1085.0, np.nan],  # desired, desired, required only, not cut
                       [1000.0, 1095.0, 1070.0, 1079.0]])  # scrapped (cold), scrapped (hot), desired, desired
    rec = dict(exit_temperature=exit_t, peak_temperature=np.array([1080.0, 1101.0]), kwh_per_tonne=np.array([450, 460]),
               episode_return=np.array([10.0, 20.0]), truncated=np.array([False, True]), shield_steps=np.array([0, 3]))
    m = metrics(rec)
    assert m["pieces"] == 7 and m["pieces_not_sheared"] == 1 and m["episodes"] == 2
    assert m["fraction_desired"] == pytest.approx(4 / 7) and m["fraction_required"] == pytest.approx(5 / 7)
    assert m["pieces_scrapped"] == 2 and m["episodes_overheated"] == 1 and m["episodes_truncated"] == 1
    assert m["mean_abs_error"] == pytest.approx((0 + 5 + 15 + 70 + 25 + 0 + 9) / 7)
    assert m["worst_abs_error"] == 70.0 and m["kwh_per_tonne"] == 455.0 and m["shield_steps"] == 3
    # The tuning cost: (1 - 4/7) + 2 (1 - 5/7) + 10 * 1/2 + mean error / 100
    expected = (1 - 4 / 7) + 2 * (2 / 7) + 5.0 + m["mean_abs_error"] / 100
    assert float(cost({k: jnp.asarray(v) for k, v in rec.items()})) == pytest.approx(expected, rel=1e-5)


def test_recipes_at_the_documented_powers_give_the_documented_exits_and_fractions(nominal):
    """docs/physics.md: zones 3-5 off, at 0.2 MW and at 0.4 MW each give exits of 981.0, 1070.6 and 1159.2 C
    at 413, 453 and 493 kWh/t; every piece of a bar leaves at the same temperature, so each recipe's
    pieces are all in the desired window (1060-1080 C) or all scrapped (outside 1010-1090 C)."""
    levels = np.array([0.0, 0.2, 0.4]) * MW
    base = ctl.recipe(ENV, nominal, 0.0)
    # One compiled call: episode i runs the recipe at levels[i] (per-episode controller parameters).
    three = dataclasses.replace(base, params={"production": jnp.asarray(np.repeat(levels[:, None], 3, 1), jnp.float32),
                                              "hold": jnp.zeros((3, 3), jnp.float32)}, per_episode=True)
    rec = run_episodes(ENV, nominal, three, episode_keys(jax.random.PRNGKey(0), 3))
    n_seg = ENV.config.line.n_segments
    assert rec["exit_temperature"].shape == (3, n_seg) and rec["finished"].all() and not rec["truncated"].any()
    np.testing.assert_allclose(rec["exit_temperature"], np.repeat([[981.0], [1070.6], [1159.2]], n_seg, 1), atol=0.5)
    np.testing.assert_allclose(rec["kwh_per_tonne"], [413.2, 453.2, 493.2], atol=0.5)
    for i, (desired, overheated) in enumerate(((0.0, 0), (1.0, 0), (0.0, 1))):
        m = metrics({k: v[i:i + 1] for k, v in rec.items()})
        assert m["pieces"] == n_seg and m["pieces_not_sheared"] == 0
        assert m["fraction_desired"] == desired and m["fraction_required"] == desired
        assert m["pieces_scrapped"] == (1 - desired) * n_seg and m["episodes_overheated"] == overheated
    m = metrics(rec)  # the three together
    assert m["pieces"] == 3 * n_seg and m["fraction_desired"] == pytest.approx(1 / 3)
    assert m["pieces_scrapped"] == 2 * n_seg and m["episodes_overheated"] == 1


def test_recipe_search_finds_the_known_best_constant_on_a_tiny_grid(nominal):
    """On the nominal line the calibrated recipe (0.2 MW in zones 3-5) puts every piece at 1070.6 C.
    Zones 3-5 heat with the same efficiency, so what matters is the total: on the levels 0.1, 0.2 and
    0.35 MW only 0.2 + 0.2 + 0.2 gives the calibrated 0.6 MW (the next are 0.55 and 0.65 MW, 8 K off)."""
    keys = episode_keys(jax.random.PRNGKey(0), 2)
    levels = np.array([0.1, 0.2, 0.35]) * MW
    best, best_cost, n = ctl.search_recipe(ENV, nominal, keys, levels_w=levels, refinements=0)
    assert n == 27
    np.testing.assert_allclose(best, [0.2 * MW] * 3)
    # Same as scoring each constant on its own.
    loop = [float(cost(run_episodes(ENV, nominal, ctl.recipe(ENV, nominal, p), keys)))
            for p in ([0.2 * MW] * 3, [0.35 * MW, 0.1 * MW, 0.1 * MW], [0.1 * MW] * 3)]
    assert loop[0] == pytest.approx(best_cost, abs=1e-5) and loop[0] < min(loop[1:])


def test_pid_output_stays_within_the_power_limits(nominal):
    """Huge gains on a cold bar: the output saturates, never leaves [0, P_max], and is never a fault."""
    params = ENV.default_params("train")
    c = ctl.pid(ENV, params, kp=1e6, ki=1e5, kd=1e6, feedforward_w=[0.2 * MW] * 3)
    rec, traj = run_episodes(ENV, params, c, episode_keys(jax.random.PRNGKey(1), 3), trajectory=True)
    p = traj["zone_power"][..., 2:][traj["live"]]
    assert p.min() >= 0.0 and p.max() <= 0.4 * MW * (1 + 1e-6)
    assert np.any(p == 0.0) and np.any(np.isclose(p, 0.4 * MW))  # it did saturate both ways
    assert int(rec["power_faults"].sum()) == 0 and bool(rec["finished"].all())


def test_a_family_of_controllers_runs_in_one_call_and_each_gets_what_it_gets_alone(nominal, count_compiles):
    """A policy's stochastic and deterministic controllers (one family, like every seed of a run) are one compiled
    call; each record equals the controller's run on its own; a member with params of another shape is refused."""
    n_obs = ENV.observation_size()

    def policy_fn(net, norm, obs, key=None):  # a linear policy, with noise when it samples
        mean = jnp.tanh((obs - norm) @ net)
        return mean if key is None else jnp.clip(mean + 0.3 * jax.random.normal(key, mean.shape), -1, 1)

    net = jax.random.normal(jax.random.PRNGKey(3), (n_obs, ENV.num_actions)) * 0.05
    norm = jnp.zeros(n_obs)
    family = [ctl.policy(policy_fn, net, norm, deterministic=False), ctl.policy(policy_fn, net, norm, True)]
    controllers = family + [ctl.recipe(ENV, nominal, [0.2 * MW] * 3)]
    keys = episode_keys(jax.random.PRNGKey(4), 2)
    with count_compiles() as seen:
        together = run_controllers(ENV, nominal, controllers, keys)
    assert list(together) == ["drl", "drl_deterministic", "recipe"]
    assert len([f for f in seen.traced if f == "one"]) == 2  # the policy family once, the recipe once
    for c in controllers:
        alone = run_episodes(ENV, nominal, c, keys)
        for k, v in alone.items():
            np.testing.assert_allclose(together[c.name][k], v, rtol=1e-6, atol=1e-3, err_msg=f"{c.name} {k}")
    # the sampling matters (else the family's flag would not be tested)
    assert not np.array_equal(together["drl"]["exit_temperature"], together["drl_deterministic"]["exit_temperature"])
    odd = ctl.policy(policy_fn, net[:, :2], norm, True, name="narrow")
    with pytest.raises(ValueError, match="'narrow'.*shape"):
        run_controllers(ENV, nominal, family + [odd], keys)


def test_gradient_optimum_improves_on_its_start_and_respects_the_bounds(nominal):
    keys = episode_keys(jax.random.PRNGKey(2), 2)
    n_steps = int(nominal.max_steps)
    start = np.full((n_steps, 3), -0.6, np.float32)  # 0.08 MW: far too cold
    actions, losses = optimise(ENV, nominal, keys, start, OptimumConfig(iterations=6, learning_rate=0.1))
    assert actions.shape == (2, n_steps, 3)
    assert actions.min() >= -1.0 and actions.max() <= 1.0
    assert np.all(losses["final_loss"] < 0.5 * losses["initial_loss"]), losses
    loss = jax.jit(episode_loss(ENV, nominal, OptimumConfig()))
    assert float(loss(jnp.asarray(actions[0]), keys[0])) == pytest.approx(float(losses["final_loss"][0]), rel=1e-4)
    before = metrics(run_episodes(ENV, nominal, ctl.schedule(np.broadcast_to(start, actions.shape)), keys))
    after = metrics(run_episodes(ENV, nominal, ctl.schedule(actions), keys))
    assert after["mean_abs_error"] < before["mean_abs_error"]


def test_cli_evaluates_a_tiny_run_and_writes_eval_json_and_figures(tmp_path):
    from jaxforge.evaluate.cli import main
    from jaxforge.experiment import Experiment
    from jaxforge.training import train

    # The run of docs/api/training.md's first example without the safety filter: the evaluation compiles a dozen
    # programs, each twice as long with the filter (its own tests: tests/test_safety.py).
    cfg = Experiment().replace(run=dict(name="tiny", runs_dir=str(tmp_path)), line=dict(segments=10),
                               ppo=dict(num_envs=16, num_steps=8, num_minibatches=2, update_epochs=1,
                                        updates_per_chunk=2, total_timesteps=16 * 8 * 2, hidden=(16,)),
                               eval=dict(episodes=0), env=dict(safety_filter="off"), finetune=dict(steps=0))
    run_dir = train(cfg)
    out = tmp_path / "eval"
    assert main([str(run_dir), "--episodes", "3", "--optimum-episodes", "2", "--optimum-iterations", "2",
                 "--tune-episodes", "1", "--scenario", "train", "--out", str(out)]) == 0
    ev = json.loads((out / "eval.json").read_text())
    names = {"drl", "drl_deterministic", "recipe", "pid", "optimum"}
    assert set(ev["controllers"]) == names
    for name in names:
        m = ev["controllers"][name]
        assert m["episodes"] == (2 if name == "optimum" else 3)
        # The counts add up: every piece of every episode (10 segments) is sheared or counted as not, and
        # the required fraction is the share of pieces not scrapped.
        assert m["pieces"] + m["pieces_not_sheared"] == 10 * m["episodes"], (name, m)
        assert m["fraction_required"] == pytest.approx(1 - m["pieces_scrapped"] / m["pieces"]), (name, m)
    # The paired comparison is the same evaluation on the optimum's episodes: the optimum's own figures agree.
    paired = ev["scenarios"]["train"]["optimum_episodes"]
    assert set(paired) == names
    for key in ("fraction_desired", "fraction_required", "mean_abs_error", "kwh_per_tonne"):
        assert paired["optimum"][key] == pytest.approx(ev["controllers"]["optimum"][key]), key
    for png in ("exit_per_piece_train.png", "position_time.png", "training_curve.png"):
        assert (out / png).stat().st_size > 10_000, png
    assert main([str(tmp_path / "missing")]) == 2


def test_readme_table_is_generated_from_eval_json(tmp_path):
    from jaxforge.evaluate import table

    m = dict(episodes=10, fraction_desired=0.5, fraction_required=1.0, pieces_scrapped=0, episodes_overheated=1,
             mean_abs_error=2.0, worst_abs_error=9.0, kwh_per_tonne=450.0)
    run = tmp_path / "normal-0"
    run.mkdir()
    (run / "eval.json").write_text(json.dumps({"scenarios": {"train": {"controllers": {"pid": m}}}}))
    (run / "config.json").write_text(json.dumps({"mode": "normal", "num_envs": 2048, "seed": 0}))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{table.BEGIN}\nold\n{table.END}\nafter\n")
    assert table.main([str(run / "eval.json"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and text.startswith("intro\n") and text.endswith("after\n")
    assert "| normal-0 | train | pid | - | 10 | 50.00 % | 100.00 % | 0 | 1 | 2.00 K | 9.0 K | 450.0 |" in text
    assert "python train.py --num-envs 2048 --name normal-0" in text
    # The evaluation's own scenarios (train alone), not the run's default ones (its training scenario first).
    assert f"python -m jaxforge.evaluate {run} --scenarios train" in text
    (tmp_path / "plain.md").write_text("no markers")
    assert table.main([str(run / "eval.json"), "--readme", str(tmp_path / "plain.md")]) == 2
