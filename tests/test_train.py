"""The trainer: GAE with truncation, config errors, learning, checkpoints, resume, failures, fine-tuning,
--init-from."""

import csv
import dataclasses
import io
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge import training
from jaxforge.agents.finetune import NORMAL_FINETUNE_STEPS, WARM_HOLD_FINETUNE_STEPS
from jaxforge.agents.ppo import PPOConfig
from jaxforge.experiment import Experiment, experiment_from_args, load_checkpoint
from jaxforge.experiment.cli import build_parser, flag_name
from jaxforge.experiment.config import SECTIONS
from jaxforge.experiment.evaluation import policy_controllers
from jaxforge.experiment.rundir import load_finetune
from jaxforge.training import Trainer, train

_, FLAGS = build_parser()


def tiny(tmp_path, **kw):
    """A tiny experiment; keywords are flag names (num_envs, segments, finetune_steps, eval_episodes, ...).
    No fine-tuning unless a test asks for it (the default runs 100 steps in normal mode).  The safety filter off: what these tests check (checkpoints, resumption, seeds, fine-tuning, init-from) does
    not depend on it, and it doubles every env program's compile; training with it on runs in
    tests/test_docs.py (docs/api/training.md's example), reverse mode through it in tests/test_safety.py."""
    base = dict(name="tiny", runs_dir=str(tmp_path), segments=10, num_envs=16, num_steps=8, num_minibatches=2,
                update_epochs=2, updates_per_chunk=2, total_timesteps=16 * 8 * 4, hidden=(16,), eval_episodes=0,
                finetune_steps=0, finetune_steps_per_chunk=2, safety_filter="off")
    base.update(kw)
    per = {}
    for name, value in base.items():
        section, field = FLAGS[name]
        per.setdefault(section, {})[field] = value
    return Experiment().replace(**per)


def test_the_episode_pool_needs_an_env_that_declares_it_and_ppo_runs_without_it():
    from jaxforge.agents.ppo import make_train
    from jaxforge.env import EnvConfig, HeatingEnv, wrap
    from jaxforge.twin import LineConfig

    class GymnaxShaped:  # an env with gymnax's step signature only: it does not declare supports_reset_to
        def __init__(self, env):
            self.env = env
            self.num_actions = env.num_actions
            self.observation_size = env.observation_size
            self.metric_names = env.metric_names
            self.reset = env.reset

        def step(self, key, state, action, params):
            return self.env.step(key, state, action, params)

    env = wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=10))))
    params = env.default_params()
    cfg = PPOConfig(num_envs=4, num_steps=2, total_timesteps=8, num_minibatches=1, updates_per_chunk=1,
                    hidden=(8,))
    with pytest.raises(ValueError, match="supports_reset_to"):
        make_train(cfg, GymnaxShaped(env), params)
    init, chunk, _, _ = make_train(dataclasses.replace(cfg, reset_pool=False), GymnaxShaped(env), params)
    state, m = jax.jit(chunk)(jax.jit(init)(jax.random.PRNGKey(0)))
    assert int(state.env_steps) == 8 and bool(np.all(m["finite"]))
    assert np.isfinite(float(m["value_loss"][0])) and set(m) >= {"return_100", "desired_100", "overheated_100"}


def test_minibatch_divisibility_and_a_bad_line_file_fail_clearly_before_compiling(tmp_path, count_compiles, capsys):
    with count_compiles() as seen:
        with pytest.raises(ValueError, match="num_minibatches"):
            Trainer(tiny(tmp_path, num_envs=10, num_steps=3, num_minibatches=4))
        assert training.main(["--num-envs", "10", "--num-steps", "3", "--num-minibatches", "4"]) == 2
        bad = tmp_path / "bad.toml"
        from jaxforge.twin import DEFAULT_LINE_FILE

        bad.write_text(DEFAULT_LINE_FILE.read_text().replace("length_m = 30.0", "length_m = -3.0"))
        assert training.main(["--line", str(bad)]) == 2
    assert seen.compiled == [] and seen.traced == []
    err = capsys.readouterr().err
    assert str(bad) in err and "length_m" in err


def test_every_config_field_is_a_flag_and_presets_yield_to_explicit_flags():
    parser, _ = build_parser()
    help_text = parser.format_help()
    default = Experiment()
    for section in SECTIONS:
        for f in dataclasses.fields(type(getattr(default, section))):
            assert "--" + flag_name(section, f).replace("_", "-") in help_text, (section, f.name)
    exp = experiment_from_args(["--preset", "paper", "--lr", "5e-4", "--num-envs", "64"])
    assert exp.ppo.clip_eps == 0.02 and exp.ppo.lr == 5e-4 and exp.ppo.num_envs == 64 and exp.env.w_exit == 0.0
    assert experiment_from_args(["--no-anneal-lr"]).ppo.anneal_lr is False
    assert experiment_from_args([]).ppo.num_envs == 2048 == PPOConfig().num_envs
    assert experiment_from_args(["--line", "x.toml", "--eval-episodes", "7"]).line.file == "x.toml"
    # config.json round-trips, and an older flat config.json is read section by section.
    assert Experiment.from_json(exp.to_json()) == exp
    flat = {"num_envs": 64, "mode": "warm-hold", "segments": 20, "finetune_steps": 5, "eval_episodes": 9, "seed": 3}
    old = Experiment.from_json(flat)
    assert (old.ppo.num_envs, old.env.mode, old.line.segments, old.finetune.steps, old.eval.episodes,
            old.run.seed) == (64, "warm-hold", 20, 5, 9, 3)


def test_checkpoint_round_trip_gives_identical_actions_and_resume_continues(tmp_path):
    cfg = tiny(tmp_path)
    run_dir = train(cfg)
    trainer = Trainer(cfg)
    template = trainer.initial_state()
    state, saved_cfg, meta = load_checkpoint(run_dir, template)
    assert saved_cfg == cfg and meta["env_steps"] == 16 * 8 * 4
    assert int(state.env_steps[0]) == 16 * 8 * 4
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, trainer.env.observation_size()))
    p0 = jax.tree.map(lambda x: x[0], state.params)
    n0 = jax.tree.map(lambda x: x[0], state.obs_norm)
    a = trainer.policy(p0, n0, obs)
    # The saved state differs from a fresh one (training happened), and reloading it is exact.
    fresh = trainer.policy(jax.tree.map(lambda x: x[0], template.params), jax.tree.map(lambda x: x[0], template.obs_norm), obs)
    assert not np.allclose(a, fresh)
    state2, _, _ = load_checkpoint(run_dir, template)
    np.testing.assert_array_equal(a, trainer.policy(jax.tree.map(lambda x: x[0], state2.params),
                                                    jax.tree.map(lambda x: x[0], state2.obs_norm), obs))
    assert float(jnp.sum(state.obs_norm.count)) > 16
    # Resume with a longer budget: the step count goes on, the CSV grows.
    rows_before = len(list(csv.DictReader(open(run_dir / "progress.csv"))))
    train(tiny(tmp_path, total_timesteps=16 * 8 * 8, resume=True))
    state3, _, meta3 = load_checkpoint(run_dir, template)
    assert int(state3.env_steps[0]) == 16 * 8 * 8 == meta3["env_steps"]
    rows = list(csv.DictReader(open(run_dir / "progress.csv")))
    assert len(rows) == rows_before + 4 and int(rows[-1]["env_steps"]) == 16 * 8 * 8
    assert (run_dir / "training_curve.png").stat().st_size > 5000
    with pytest.raises(ValueError, match="resume"):
        train(tiny(tmp_path))  # the run exists: refuse to overwrite it


def _failing_trainer(kind):
    class Failing(Trainer):
        def __init__(self, cfg):
            super().__init__(cfg)
            real, calls = self.chunk, []

            def chunk(state):
                calls.append(1)
                new_state, m = real(state)
                if len(calls) == 2:
                    if kind == "nan":
                        m = dict(m, finite=jnp.zeros_like(m["finite"]))
                    else:
                        raise KeyboardInterrupt
                return new_state, m

            self.chunk = chunk

    return Failing


@pytest.mark.parametrize("kind", ["nan", "ctrl-c"])
def test_failures_keep_the_last_good_checkpoint(tmp_path, monkeypatch, kind):
    monkeypatch.setattr(training, "Trainer", _failing_trainer(kind))
    # The budget of the resumed run of test_checkpoint_round_trip...: the same compiled chunk (the budget sets
    # the learning-rate schedule); it fails in the second of four chunks.
    cfg = tiny(tmp_path, total_timesteps=16 * 8 * 8)
    if kind == "nan":
        with pytest.raises(FloatingPointError, match="non-finite"):
            train(cfg)
    else:
        train(cfg)
    template = Trainer(cfg).initial_state()
    state, _, meta = load_checkpoint(tmp_path / "tiny", template)
    assert int(state.env_steps[0]) == 16 * 8 * 2  # the first chunk, the last one that completed
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))
    assert meta.get("interrupted", False) == (kind == "ctrl-c")


SEED_INIT_SCRIPT = """
import jax
from jaxforge.experiment import Experiment
from jaxforge.training import Trainer
exp = Experiment().replace(ppo=dict(num_envs=8, num_steps=4), run=dict(num_seeds=8, name="init"), eval=dict(episodes=0))
trainer = Trainer(exp)
for i in range(60):
    jax.block_until_ready(trainer.init(jax.random.split(jax.random.PRNGKey(i), 8)))
print("initialised")
"""


def test_eight_seeds_initialise_again_and_again_without_a_deadlock():
    # The vmapped orthogonal init (a batched QR) deadlocked jaxlib's CPU kernel in most 8-seed starts; a
    # hang here becomes a timeout instead of a stalled suite.
    proc = subprocess.run([sys.executable, "-c", SEED_INIT_SCRIPT], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0 and "initialised" in proc.stdout, proc.stderr[-2000:]


def test_seeds_are_vmapped_in_one_call(source_run):
    cfg = tiny(source_run.parent, name="source", num_seeds=3)  # the three seeds trained by source_run
    run_dir = source_run
    rows = list(csv.DictReader(open(run_dir / "progress.csv")))
    assert {r["seed"] for r in rows} == {"0", "1", "2"}
    trainer = Trainer(cfg)
    state = load_checkpoint(run_dir, trainer.initial_state())[0]
    w = np.asarray(jax.tree.leaves(state.params)[0])
    assert w.shape[0] == 3 and not np.allclose(w[0], w[1])
    # The evaluation gets every seed's policy, stochastic and deterministic.
    names = [c.name for c in policy_controllers(trainer.policy, state.params, state.obs_norm, 3)]
    assert names == ["drl", "drl_deterministic", "drl_seed1", "drl_seed1_deterministic", "drl_seed2",
                     "drl_seed2_deterministic"]


def test_short_training_on_a_tiny_config_improves_the_return():
    """Zone 2 delivers too little power, so the recipe (the untrained policy's mean) leaves the bar cold;
    a few dozen updates must learn to push zones 3-5 up."""
    from jaxforge.agents.ppo import make_train
    from jaxforge.env import EnvConfig, HeatingEnv, wrap
    from jaxforge.twin import MW, LineConfig

    env = wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=10))))
    params = env.default_params("nominal", production_power=(2.0 * MW, 3.95 * MW), move=0.0)
    ppo = PPOConfig(num_envs=64, num_steps=16, total_timesteps=64 * 16 * 100, updates_per_chunk=20,
                    hidden=(32, 32), lr=3e-3, log_std_init=-1.0)
    init, chunk, _, _ = make_train(ppo, env, params)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    chunk = jax.jit(chunk)
    returns = []
    for _ in range(5):
        state, m = chunk(state)
        returns.append(float(m["return_100"][-1]))  # mean return of the last 100 finished episodes
    first, last = returns[0], returns[-1]
    assert np.isfinite(first) and last > first + 10.0, returns


def test_tensorboard_event_files_hold_the_csv_scalars(tmp_path):
    pytest.importorskip("tensorboardX")
    import struct

    from tensorboardX.proto.event_pb2 import Event

    run_dir = train(tiny(tmp_path, tensorboard=True))
    scalars = {}
    for path in (run_dir / "tensorboard" / "seed0").iterdir():  # TFRecord: length, crc, event, crc
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                scalars.setdefault(v.tag, []).append((event.step, v.simple_value))
    assert {"train/value_loss", "train/steps_per_second", "train/desired_100", "train/required_100"} <= set(scalars)
    rows = list(csv.DictReader(open(run_dir / "progress.csv")))
    events = scalars["train/value_loss"]
    assert [step for step, _ in events] == [int(r["env_steps"]) for r in rows]
    np.testing.assert_allclose([v for _, v in events], [float(r["value_loss"]) for r in rows], rtol=1e-6)


def test_finetuning_through_the_twin_lowers_its_objective_and_is_checkpointed(tmp_path, monkeypatch):
    from jaxforge.agents.finetune import FinetuneConfig, make_finetune
    from jaxforge.agents.ppo import normalizer
    import jaxforge.experiment.config as config_module
    from jaxforge.experiment.rundir import load_config

    assert tiny(tmp_path, finetune_steps=4).finetune_resolved().steps == 4 and tiny(tmp_path).finetune_resolved().steps == 0
    by_mode = {mode: Experiment().replace(env=dict(mode=mode)).finetune_resolved().steps
               for mode in ("normal", "warm-hold", "production")}  # the defaults (-1) by mode
    assert by_mode == {"normal": NORMAL_FINETUNE_STEPS, "warm-hold": WARM_HOLD_FINETUNE_STEPS, "production": 0}
    # The run takes normal mode's default (made 4 here), and saves it resolved: the default changed afterwards does
    # not change the run.
    monkeypatch.setattr(config_module, "NORMAL_FINETUNE_STEPS", 4)
    cfg = tiny(tmp_path, finetune_steps=-1, finetune_episodes=4, finetune_lr=3e-3)
    assert cfg.finetune_resolved().steps == 4
    run_dir = train(cfg)
    monkeypatch.setattr(config_module, "NORMAL_FINETUNE_STEPS", 5)
    saved = load_config(run_dir)
    assert saved.finetune.steps == 4 and saved.finetune_resolved().steps == 4
    trainer = Trainer(saved)
    template = trainer.initial_state()
    state, _, meta = load_checkpoint(run_dir, template)
    ft_state = load_finetune(run_dir, trainer.initial_finetune(template))
    assert meta["finetune_steps"] == 4 and int(ft_state.step[0]) == 4
    rows = list(csv.DictReader(open(run_dir / "finetune.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and all(np.isfinite(float(r["loss"])) for r in rows)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(ft_state.params)):
        np.testing.assert_array_equal(a, b)  # the checkpoint's policy is the fine-tuned one
    # Resume with more fine-tuning steps: the step count goes on from 4.
    train(tiny(tmp_path, finetune_steps=6, finetune_episodes=4, finetune_lr=3e-3, resume=True))
    assert load_finetune(run_dir, trainer.initial_finetune(template)).step[0] == 6
    with pytest.raises(ValueError, match="fine-tuned"):  # PPO cannot go on after the fine-tuning
        train(tiny(tmp_path, finetune_steps=6, total_timesteps=16 * 8 * 8, resume=True))

    # On a fixed batch of episodes the gradient steps lower the objective (the gradient is real).
    env, params = trainer.env, trainer.env_params
    ft = FinetuneConfig(steps=6, episodes=3, lr=1e-2, steps_per_chunk=1)
    init, chunk = make_finetune(ft, env, params, trainer.network, normalizer(True))
    p0 = jax.tree.map(lambda x: x[0], template.params)
    n0 = jax.tree.map(lambda x: x[0], template.obs_norm)
    s = init(p0, jax.random.PRNGKey(5))
    step = jax.jit(lambda st: chunk(st.replace(rng=jax.random.PRNGKey(5)), n0))  # same episodes every step
    losses = []
    for _ in range(6):
        s, m = step(s)
        losses.append(float(m["loss"][0]))
    assert losses[-1] < 0.8 * losses[0], losses
    # Only the actor moved: the critic and the log-std are as the fine-tuning found them.
    for path, before in jax.tree_util.tree_leaves_with_path(p0):
        after = dict(jax.tree_util.tree_leaves_with_path(s.params))[path]
        if "actor" in jax.tree_util.keystr(path):
            assert not np.allclose(before, after), jax.tree_util.keystr(path)
        else:
            np.testing.assert_array_equal(before, after)


def test_ctrl_c_during_finetuning_saves_its_last_chunk(tmp_path, monkeypatch):
    class Interrupted(Trainer):
        def __init__(self, cfg):
            super().__init__(cfg)
            real, calls = self.finetune_chunk, []

            def finetune_chunk(ft_state, obs_norm):
                calls.append(1)
                if len(calls) == 2:
                    raise KeyboardInterrupt
                return real(ft_state, obs_norm)

            self.finetune_chunk = finetune_chunk

    monkeypatch.setattr(training, "Trainer", Interrupted)
    # The fine-tuning of test_finetuning_through_the_twin... (the same compiled chunks), interrupted in the
    # second of its two chunks of two steps.
    cfg = tiny(tmp_path, finetune_steps=4, finetune_episodes=4, finetune_lr=3e-3)
    run_dir = train(cfg)
    trainer = Trainer(cfg)
    template = trainer.initial_state()
    state, _, meta = load_checkpoint(run_dir, template)
    ft_state = load_finetune(run_dir, trainer.initial_finetune(template))
    assert meta["interrupted"] and meta["finetune_steps"] == 2 == int(ft_state.step[0])
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(ft_state.params)):
        np.testing.assert_array_equal(a, b)  # the checkpoint's policy is the fine-tuned one


def test_finetuning_config_errors_name_the_field(tmp_path):
    for kw, field in ((dict(finetune_steps=-2), "finetune_steps"), (dict(finetune_episodes=0), "finetune_episodes"),
                      (dict(finetune_lr=0.0), "finetune_lr")):
        with pytest.raises(ValueError, match=field):
            tiny(tmp_path, **kw).validate()
    assert training.main(["--finetune-episodes", "0"]) == 2
    assert experiment_from_args(["--preset", "paper", "--mode", "warm-hold"]).finetune_resolved().steps == 0


# ----------------------------------------------------------------------------------- --init-from
@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    """A tiny trained run of three seeds on the default line: the policy that --init-from carries over, and the
    run test_seeds_are_vmapped_in_one_call reads."""
    return train(tiny(tmp_path_factory.mktemp("source"), name="source", num_seeds=3))


def _fitted_line(tmp_path):
    """The default line with another emissivity: the same layout, other physics (a "calibrated twin")."""
    from jaxforge.twin import DEFAULT_LINE_FILE

    text = DEFAULT_LINE_FILE.read_text()
    assert "emissivity = 0.8 " in text
    path = tmp_path / "fitted.toml"
    path.write_text(text.replace("emissivity = 0.8 ", "emissivity = 0.75 ", 1))
    return path


def test_init_from_starts_every_seed_from_the_source_policy_then_trains_on_the_new_line(tmp_path, source_run):
    from jaxforge.experiment.rundir import load_config, read_checkpoint

    saved = read_checkpoint(source_run)["state"]  # the source's arrays as written, seeds stacked
    src_params = jax.tree.leaves(saved["params"])  # nested dicts on both sides: the same leaf order
    assert not np.allclose(src_params[-1][0], src_params[-1][1])  # its seeds differ: seed 0 is the one taken
    cfg = tiny(tmp_path, name="adapted", num_seeds=2, seed=7, line=str(_fitted_line(tmp_path)),
               init_from=str(source_run))
    start = jax.device_get(Trainer(cfg).initial_state())  # the state before the first update
    for seed in range(2):
        for new, old in zip(jax.tree.leaves(start.params), src_params, strict=True):
            np.testing.assert_array_equal(new[seed], old[0])
        for name in ("mean", "var", "count"):  # the source's normaliser statistics
            np.testing.assert_array_equal(getattr(start.obs_norm, name)[seed], saved["obs_norm"][name][0])
    assert float(start.obs_norm.count[0]) == float(saved["obs_norm"]["count"][0]) > 16 * 8 * 4
    # Fresh optimiser and counters, each seed its own rollout keys.
    assert int(start.env_steps[0]) == 0 == int(start.update[0]) and not np.array_equal(start.rng[0], start.rng[1])
    assert all(not np.any(x) for x in jax.tree.leaves(start.opt_state))  # Adam's moments and step count at 0

    log = io.StringIO()
    run_dir = train(cfg, out=log)
    assert f"every seed starts from the policy of {source_run} (its seed 0, after 512 env steps)" in log.getvalue()
    assert load_config(run_dir).run.init_from == str(source_run) and load_config(run_dir).line.file == cfg.line.file
    end, _, meta = load_checkpoint(run_dir, start)
    assert meta["env_steps"] == int(end.env_steps[0]) == 16 * 8 * 4  # counted from 0
    for seed in range(2):  # trained on: parameters and statistics moved away from the source's
        assert not all(np.allclose(new[seed], old[0]) for new, old in zip(jax.tree.leaves(end.params), src_params))
        assert float(end.obs_norm.count[seed]) > float(start.obs_norm.count[seed])
        assert not np.allclose(end.obs_norm.mean[seed], start.obs_norm.mean[seed])
    assert not np.allclose(jax.tree.leaves(end.params)[-1][0], jax.tree.leaves(end.params)[-1][1])  # own rollouts


def test_init_from_refuses_another_layout_observation_or_network_before_compiling(tmp_path, source_run,
                                                                                  count_compiles):
    four = str(Path(__file__).parent / "data" / "lines" / "four_zones.toml")
    cases = ((dict(line=four), ["line layout", "zones 5 vs 4", "controlled zones (3, 4, 5) vs (3, 4)",
                                "action size 3 vs 2"]),
             (dict(hidden=(32,)), ["hidden (16,) vs (32,) (--hidden)"]),
             (dict(activation="relu"), ["activation 'tanh' vs 'relu' (--activation)"]),
             (dict(observation="pyrometer"), ["observation 'full' vs 'pyrometer' (--observation)", "observation size"]),
             (dict(segments=12), ["observation size 15 vs 17 (--segments 10 vs 12)"]))
    with count_compiles() as seen:
        for kw, expected in cases:
            with pytest.raises(ValueError) as err:
                train(tiny(tmp_path, name="adapted", init_from=str(source_run), **kw))
            msg = str(err.value)
            assert msg.startswith(f"init_from (--init-from {source_run})") and "Allowed: another line file" in msg
            for text in expected:
                assert text in msg, (kw, text, msg)
        assert training.main(["--runs-dir", str(tmp_path), "--init-from", str(source_run), "--segments", "10",
                              "--hidden", "32"]) == 2
        # Allowed: another mode, line physics and PPO settings on the same layout, observation and network.
        assert training.check_init_from(tiny(tmp_path, init_from=str(source_run), mode="warm-hold", lr=1e-4,
                                             line=str(_fitted_line(tmp_path)))) == source_run
        # And the full observation read from an estimate (the same grid): a 'full' source starts an 'estimated' run.
        estimated = tiny(tmp_path, init_from=str(source_run), observation="estimated")
        assert training.check_init_from(estimated) == source_run
    assert seen.compiled == [] and seen.traced == []
    assert not (tmp_path / "adapted").exists()


def test_init_from_a_missing_run_or_with_resume_is_refused(tmp_path, count_compiles, capsys):
    (tmp_path / "empty").mkdir()
    with count_compiles() as seen:
        with pytest.raises(ValueError, match=r"--init-from .*nope\): no such run directory"):
            train(tiny(tmp_path, init_from=str(tmp_path / "nope")))
        with pytest.raises(ValueError, match=r"--init-from .*empty\): .* holds no trained run"):
            train(tiny(tmp_path, init_from=str(tmp_path / "empty")))
        with pytest.raises(ValueError, match="--resume"):
            train(tiny(tmp_path, init_from=str(tmp_path / "empty"), resume=True))
        assert training.main(["--runs-dir", str(tmp_path), "--init-from", str(tmp_path / "nope")]) == 2
    assert seen.compiled == [] and seen.traced == []
    assert "no such run directory" in capsys.readouterr().err
    assert Experiment().run.init_from == "" and experiment_from_args(["--init-from", "r"]).run.init_from == "r"
