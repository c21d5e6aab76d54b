"""A line that is not the default one, end to end: 4 zones of 3 coils, 2 of them controlled
(tests/data/lines/four_zones.toml).  The twin CLI runs on it, a tiny PPO trains, the recipe and PID
controllers evaluate, and the OPC-UA PLC serves one setpoint per controlled zone."""

import asyncio
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.rollout import episode_keys, metrics, run_episodes
from jaxforge.experiment import Experiment, build_env, load_policy

FOUR_ZONES = str(Path(__file__).parent / "data" / "lines" / "four_zones.toml")


def experiment(tmp_path, **env):
    return Experiment().replace(
        run=dict(name="four", runs_dir=str(tmp_path)), line=dict(file=FOUR_ZONES, segments=10),
        env=dict(scenario="nominal", **env), ppo=dict(num_envs=16, num_steps=8, num_minibatches=2, hidden=(16,),
                                                      total_timesteps=16 * 8 * 2, updates_per_chunk=2),
        eval=dict(episodes=0), finetune=dict(steps=0))


def test_the_twin_cli_takes_one_power_per_controlled_zone(capsys):
    from jaxforge.twin.cli import main

    assert main(["--line", FOUR_ZONES, "--powers", "0.25", "0.25", "--segments", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["zone_powers_mw"] == [2.0, 4.2, 0.25, 0.25] and out["pieces"] == 10
    assert 1060 <= out["exit_mean"] <= 1080  # the line file's recipe is its own calibration
    assert main(["--line", FOUR_ZONES, "--powers", "0.2", "0.2", "0.2"]) == 2  # three powers for two zones
    assert "takes 2 value(s)" in capsys.readouterr().err


def test_the_env_recipe_and_pid_follow_the_line_file():
    # The safety filter off (it doubles the compile; on this line's layout it runs in the training test below).
    env, params = build_env(experiment(Path("/tmp"), safety_filter="off"))
    assert env.num_actions == 2 and env.action_space().shape == (2,)
    assert env.observation_size() == 10 + 5
    assert env.unwrapped.config.plant.name == "four-zones"
    keys = episode_keys(jax.random.PRNGKey(0), 2)
    recipe = run_episodes(env, params, ctl.recipe(env, params, [0.25e6, 0.25e6]), keys)
    m = metrics(recipe, env.spec)
    assert m["pieces"] == 20 and m["fraction_desired"] == 1.0 and m["episodes_overheated"] == 0
    # A PID with no gains is its feed-forward: the recipe, piece for piece.
    pid0 = run_episodes(env, params, ctl.pid(env, params, 0.0, 0.0, 0.0, [0.25e6, 0.25e6]), keys)
    np.testing.assert_allclose(pid0["exit_temperature"], recipe["exit_temperature"], atol=1e-3)
    # With gains it acts on the pyrometers after zones 3 and 4 (indices 8 and 11 of 12): other powers.
    pid = run_episodes(env, params, ctl.pid(env, params, 4e3, 50.0, 0.0, [0.15e6, 0.15e6]), keys)
    assert not np.allclose(pid["exit_temperature"], recipe["exit_temperature"], atol=0.5)
    assert metrics(pid, env.spec)["pieces"] == 20


def test_a_tiny_ppo_trains_on_the_line_and_its_policy_loads_with_two_actions(tmp_path):
    from jaxforge.training import train

    run_dir = train(experiment(tmp_path))
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["line"]["file"] == FOUR_ZONES and saved["env_description"]["num_actions"] == 2
    assert saved["env_description"]["controlled_zones"] == ["trim A", "trim B"]
    art = load_policy(run_dir)
    obs, _ = art.env.reset(jax.random.PRNGKey(0), art.env_params)
    assert art.act(obs[None]).shape == (1, 2)


def test_the_plc_serves_one_setpoint_per_controlled_zone(free_endpoint):
    pytest.importorskip("asyncua")
    from asyncua import Client

    from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT
    from jaxforge.deploy.plc import TwinPLC

    env, params = build_env(experiment(Path("/tmp")), safety_filter="off")
    endpoint = free_endpoint()
    plc = TwinPLC(env, params, endpoint=endpoint, speedup=200.0)
    assert plc.setpoint_names == ("ZonePowerSetpoint3", "ZonePowerSetpoint4")
    np.testing.assert_allclose(plc.recipe_w, [0.25e6, 0.25e6])

    async def main():
        await plc.start_server()
        try:
            async with Client(endpoint, timeout=2) as client:
                idx = await client.get_namespace_index(NAMESPACE_URI)
                obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
                names = {(await n.read_browse_name()).Name for n in await obj.get_children()}
                pyro = await (await obj.get_child(f"{idx}:PyrometerTemperature")).read_value()
                zone_power = await (await obj.get_child(f"{idx}:ZonePower")).read_value()
                return names, pyro, zone_power
        finally:
            await plc.stop_server()

    names, pyro, zone_power = asyncio.run(main())
    assert {n for n in names if n.startswith("ZonePowerSetpoint")} == {"ZonePowerSetpoint3", "ZonePowerSetpoint4"}
    assert len(pyro) == 12 and len(zone_power) == 4
