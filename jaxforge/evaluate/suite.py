"""The evaluation of a trained controller against the recipe, PID, the gradient optimum and (switched on by
``EvalConfig.mpc`` / ``mpc_robust``) receding-horizon control through the twin.

:func:`evaluate` takes the environments (a function of the scenario name) and the trained policies
as controllers, finds the recipe and the PID gains on training episodes, runs every controller on
the same evaluation episodes of every scenario (one vmapped call per controller and scenario), the
gradient optimum on the first ``optimum_episodes`` of them, and writes eval.json and the figures.

It does not know how a run is stored: :mod:`jaxforge.evaluate.cli` loads a run directory and
:mod:`jaxforge.training` calls this at the end of a run.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from jaxforge.control import MpcConfig
from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.optimum import OptimumConfig, optimise
from jaxforge.evaluate.rollout import (Controller, episode_keys, format_table, metrics, run_controllers,
                                      run_episodes)
from jaxforge.evaluate.seeds import seed_summary
from jaxforge.evaluate.shifts import evaluate_shifts
from jaxforge.env.production import PRODUCTION_METRICS
from jaxforge.twin.spec import SPEC

TABLE_METRICS = (("fraction_desired", "desired %", 100.0, "{:7.2f}"), ("fraction_required", "required %", 100.0,
                 "{:7.2f}"), ("pieces_scrapped", "scrapped", 1, "{:6d}"), ("episodes_overheated", "overheated", 1,
                 "{:6d}"), ("mean_abs_error", "mean|dT| K", 1, "{:6.2f}"), ("worst_abs_error", "worst|dT| K", 1,
                 "{:6.1f}"), ("kwh_per_tonne", "kWh/t", 1, "{:6.1f}"), ("mean_return", "return", 1, "{:7.1f}"))


def _f(default, help, **kw):
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The evaluation's settings: one declaration, documented per field (train.py's ``--eval-*`` flags and
    ``python -m jaxforge.evaluate``'s flags are generated from it)."""

    episodes: int = _f(1000, "evaluation episodes per scenario and controller (every controller runs on the same "
                             "ones; 0 in train.py: no evaluation at the end)")
    scenarios: tuple = _f(("train", "held-out"), "scenarios to evaluate on; the first is the primary one",
                          nargs="+")
    seed: int = _f(-1, "seed of the evaluation episodes (-1: the run's seed + 1000003, never its training stream)")
    tune_episodes: int = _f(16, "training-scenario episodes on which the recipe and the PID gains are searched")
    optimum_episodes: int = _f(32, "first N evaluation episodes on which the gradient optimum is computed (0: skip)")
    optimum_iterations: int = _f(160, "Adam steps of the gradient optimum")
    mpc: bool = _f(False, "run the receding-horizon controller on the twin (jaxforge.control.mpc) beside the others")
    mpc_robust: bool = _f(False, "run the robust MPC (expected cost over an ensemble of parameter draws, the "
                                 "limit on the worst member)")
    mpc_horizon: int = _f(MpcConfig.horizon, "control periods the MPC optimises ahead")
    mpc_iterations: int = _f(MpcConfig.iterations, "projected Adam steps of the MPC per control period")
    mpc_members: int = _f(4, "parameter draws of the robust MPC (member 0: the nominal twin)")
    mpc_episodes: int = _f(0, "first N evaluation episodes the MPC row runs on (0: all of them)")
    mpc_robust_episodes: int = _f(0, "first N evaluation episodes the robust MPC row runs on (0: as mpc_episodes; "
                                     "it costs mpc_members times the MPC)")
    figures: bool = _f(True, "write the PNG figures")

    def validate(self):
        checks = (("episodes", self.episodes >= 0, ">= 0"), ("tune_episodes", self.tune_episodes >= 1, ">= 1"),
                  ("optimum_episodes", self.optimum_episodes >= 0, ">= 0 (capped at episodes)"),
                  ("seed", self.seed >= -1, ">= 0, or -1 (the run's seed + 1000003)"),
                  ("optimum_iterations", self.optimum_iterations >= 1, ">= 1"),
                  ("mpc_horizon", self.mpc_horizon >= 1, ">= 1 control period"),
                  ("mpc_iterations", self.mpc_iterations >= 1, ">= 1"),
                  ("mpc_members", self.mpc_members >= 2, ">= 2 (member 0 is the nominal twin)"),
                  ("mpc_episodes", self.mpc_episodes >= 0, ">= 0 (0: every evaluation episode)"),
                  ("mpc_robust_episodes", self.mpc_robust_episodes >= 0, ">= 0 (0: as mpc_episodes)"),
                  ("scenarios", len(self.scenarios) >= 1, "at least one scenario name"))
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(f"evaluation {name} must be {allowed}, got {getattr(self, name)!r}")
        for _, mpc_cfg in self.mpc_configs():
            mpc_cfg.validate()

    def mpc_row_episodes(self, name: str) -> int:
        """Evaluation episodes the MPC row ``name`` runs on."""
        n = (self.mpc_robust_episodes if name == "mpc_robust" else 0) or self.mpc_episodes or self.episodes
        return min(n, self.episodes)

    def mpc_configs(self) -> list:
        """``(row name, MpcConfig)`` of the MPC rows switched on."""
        base = MpcConfig(horizon=self.mpc_horizon, iterations=self.mpc_iterations)
        return ([("mpc", base)] if self.mpc else []) + (
            [("mpc_robust", dataclasses.replace(base, members=self.mpc_members))] if self.mpc_robust else [])


def _table(controllers: dict, title: str) -> str:
    return format_table(controllers, title, TABLE_METRICS)


#: Episodes per compiled batch of an MPC row (the memory of its backward passes: about 0.6 MB per episode at
#: the default horizon).
MPC_BATCH = 250


def _seed_line(kind: str, summary: dict) -> str:
    """One policy kind over its seeds: mean [95 % CI] and IQM of the desired fraction and overheated episodes."""
    d, o = summary["fraction_desired"], summary["episodes_overheated"]
    return (f"{kind} over {summary['num_seeds']} seeds: desired {100 * d['mean']:.2f} % "
            f"[{100 * d['ci_low']:.2f}, {100 * d['ci_high']:.2f}] (IQM {100 * d['iqm']:.2f}), overheated episodes "
            f"{o['mean']:.1f} [{o['ci_low']:.1f}, {o['ci_high']:.1f}] per seed (each seed: "
            f"{', '.join(str(int(v)) for v in o['seeds'])})")


#: Scenarios on a plant that is not the controller's twin, with faulty pyrometers: a full-state policy is
#: also run on the estimator's output there (``<name>_on_estimate``).
ESTIMATE_SCENARIOS = ("mismatch",)


def evaluate(make_env: Callable, policies: list[Controller], cfg: EvalConfig, out_dir: Path | None = None,
             hold_w: float = 0.0, training_csv: Path | None = None, log=print) -> dict:
    """Run the comparison; returns the eval.json content (and writes it and the figures to ``out_dir``).

    ``make_env(scenario, observation=None) -> (env, env_params)`` (``observation``: instead of the run's, for
    the ``_on_estimate`` rows); ``policies``: trained policies as controllers;
    ``hold_w``: the warm-hold recipe power of the controlled zones (W) used by the recipe and PID during a hold.
    """
    cfg.validate()
    if cfg.episodes < 1 or cfg.seed < 0:
        raise ValueError(f"evaluate needs episodes >= 1 and a resolved seed >= 0, got {cfg.episodes}, {cfg.seed}")
    cfg = dataclasses.replace(cfg, optimum_episodes=min(cfg.optimum_episodes, cfg.episodes))
    if getattr(make_env(cfg.scenarios[0])[0], "episode_metric_names", None) == PRODUCTION_METRICS:
        return evaluate_shifts(make_env, policies, cfg, out_dir, hold_w, training_csv, log)
    t_start = time.time()
    root = jax.random.PRNGKey(cfg.seed)
    eval_keys = episode_keys(jax.random.fold_in(root, 0), cfg.episodes)
    tune_keys = episode_keys(jax.random.fold_in(root, 1), cfg.tune_episodes)

    primary = cfg.scenarios[0]
    env, env_params = make_env(primary)
    # Tuned on the run's training distribution, whatever the evaluation scenarios are.
    tune_env, tune_params = make_env("train")
    t0 = time.time()
    recipe_w, recipe_cost, n_recipe = ctl.search_recipe(tune_env, tune_params, tune_keys, hold_w=hold_w)
    log(f"recipe: best constant powers of the controlled zones {np.round(recipe_w / 1e6, 4).tolist()} MW "
        f"({n_recipe} constants x {cfg.tune_episodes} training episodes, {time.time() - t0:.0f} s)")
    t0 = time.time()
    gains, pid_cost, n_pid = ctl.tune_pid(tune_env, tune_params, tune_keys, recipe_w, hold_w)
    log(f"pid: gains kp {gains['kp']:g} W/K, ki {gains['ki']:g} W/(K s), kd {gains['kd']:g} W s/K "
        f"({n_pid} gain sets, {time.time() - t0:.0f} s)")

    def classical(env, env_params):
        return [ctl.recipe(env, env_params, recipe_w, hold_w),
                ctl.pid(env, env_params, gains["kp"], gains["ki"], gains["kd"], recipe_w, hold_w)]

    result = {
        "episodes": cfg.episodes, "seed": cfg.seed, "primary_scenario": primary,
        "settings": {"recipe_w": recipe_w.tolist(), "recipe_tuning_cost": recipe_cost, "pid": gains,
                     "pid_tuning_cost": pid_cost, "hold_w": hold_w, "tune_episodes": cfg.tune_episodes,
                     "optimum_episodes": cfg.optimum_episodes, "optimum_iterations": cfg.optimum_iterations,
                     **({"mpc": {name: dataclasses.asdict(c) for name, c in cfg.mpc_configs()},
                         "mpc_episodes": {name: cfg.mpc_row_episodes(name) for name, _ in cfg.mpc_configs()}}
                        if cfg.mpc_configs() else {})},
        "scenarios": {},
    }
    exit_records = {}
    for scenario in cfg.scenarios:
        env, env_params = make_env(scenario)
        per = {}
        records = {}
        runs = [(env, env_params, list(policies) + classical(env, env_params))]
        if scenario in ESTIMATE_SCENARIOS and env.config.observation == "full" and policies:
            # A full-state policy on a line without its state: the same policy fed by the estimator.
            est_env, est_params = make_env(scenario, "estimated")
            runs.append((est_env, est_params, [dataclasses.replace(c, name=f"{c.name}_on_estimate")
                                               for c in policies]))
        for run_env, run_params, controllers in runs:
            t0 = time.time()
            got = run_controllers(run_env, run_params, controllers, eval_keys)  # a policy's seeds in one call
            for name, record in got.items():
                records[name] = record
                per[name] = metrics(record, env.spec)
                if "estimate_rms_exit" in per[name]:
                    log(f"{scenario}: {name}: estimate RMS error {per[name]['estimate_rms_exit']:.2f} K at the "
                        f"shear, {per[name]['estimate_rms_upstream']:.2f} K at the end of the fixed zones, "
                        f"{per[name]['pyrometers_rejected']} readings rejected")
            log(f"{scenario}: {', '.join(got)} on {cfg.episodes} episodes ({time.time() - t0:.0f} s)")
        for name, mpc_cfg in cfg.mpc_configs():
            n = cfg.mpc_row_episodes(name)
            t0 = time.time()
            records[name] = run_episodes(env, env_params, ctl.mpc(env, env_params, mpc_cfg, name=name), eval_keys[:n],
                                         batch=MPC_BATCH)
            per[name] = dict(metrics(records[name], env.spec), seconds=time.time() - t0)
            log(f"{scenario}: {name} on the first {n} episodes (horizon {mpc_cfg.horizon} periods, "
                f"{mpc_cfg.iterations} Adam steps per period, {mpc_cfg.members} member(s), {time.time() - t0:.0f} s)")
        entry = {"controllers": per, "seeds": seed_summary(per)}
        if cfg.optimum_episodes:
            n = cfg.optimum_episodes
            t0 = time.time()
            recipe_traj = run_episodes(env, env_params, classical(env, env_params)[0], eval_keys[:n], trajectory=True)[1]
            start = np.asarray(env.power_to_action(env.controlled_power(recipe_traj["zone_power"]), env_params))
            actions, losses = optimise(env, env_params, eval_keys[:n], start,
                                       OptimumConfig(iterations=cfg.optimum_iterations))
            rec = run_episodes(env, env_params, ctl.schedule(actions), eval_keys[:n])
            records["optimum"] = rec
            per["optimum"] = dict(metrics(rec, env.spec), initial_loss=float(np.mean(losses["initial_loss"])),
                                  final_loss=float(np.mean(losses["final_loss"])))
            # Every controller on exactly the optimum's episodes, for a paired comparison.
            entry["optimum_episodes"] = {name: metrics(jax.tree.map(lambda x: x[:n], r), env.spec)
                                         for name, r in records.items()}
            log(f"{scenario}: optimum on the first {n} episodes, {cfg.optimum_iterations} Adam steps "
                f"(loss {per['optimum']['initial_loss']:.3g} -> {per['optimum']['final_loss']:.3g}, "
                f"{time.time() - t0:.0f} s)")
        result["scenarios"][scenario] = entry
        exit_records[scenario] = {name: r["exit_temperature"] for name, r in records.items()}
        spec = env.spec
        log(_table(per, f"\n{scenario} scenario, {cfg.episodes} episodes"
                        + (f" (optimum: first {cfg.optimum_episodes})" if cfg.optimum_episodes else "")))
        for kind, summary in entry["seeds"].items():
            if summary["num_seeds"] > 1:
                log(_seed_line(kind, summary))
    result["controllers"] = result["scenarios"][primary]["controllers"]
    result["wall_seconds"] = time.time() - t_start

    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            result["figures"] = _figures(out_dir, make_env, policies, primary, eval_keys, exit_records,
                                         training_csv, log, spec)
        (out_dir / "eval.json").write_text(json.dumps(result, indent=2))
    return result


def _figures(out_dir, make_env, policies, primary, eval_keys, exit_records, training_csv, log, spec=SPEC):
    try:
        from jaxforge.evaluate.figures import plot_exit_per_piece, plot_finetune_curve, plot_training_curve
        from jaxforge.twin.plot import plot_position_time
    except ImportError:
        log("figures skipped: matplotlib is not installed (pip install 'jaxforge[plot]')")
        return []
    written = []
    for scenario, recs in exit_records.items():
        path = out_dir / f"exit_per_piece_{scenario}.png"
        plot_exit_per_piece(recs, path, f"Exit temperature per piece, {scenario} scenario "
                            f"(red: required {spec.required_low:.0f}-{spec.required_high:.0f} C, "
                            f"blue: desired {spec.desired_low:.0f}-{spec.desired_high:.0f} C)", spec=spec)
        written.append(path.name)
        mpc_names = [n for n in ("mpc", "mpc_robust") if n in recs]
        drl_name = next((c.name for c in policies if c.name in recs), None)
        if mpc_names:
            # DRL beside the MPC on the MPC's episodes (it may run on the first N only).
            n = min(len(recs[name]) for name in mpc_names)
            side = {name: recs[name][:n] for name in ([drl_name] if drl_name else []) + mpc_names}
            path = out_dir / f"exit_per_piece_drl_vs_mpc_{scenario}.png"
            plot_exit_per_piece(side, path, f"Exit temperature per piece, {scenario} scenario, first {n} episodes "
                                f"(red: required {spec.required_low:.0f}-{spec.required_high:.0f} C, blue: desired "
                                f"{spec.desired_low:.0f}-{spec.desired_high:.0f} C)", spec=spec)
            written.append(path.name)
    if training_csv is not None and Path(training_csv).is_file():
        if plot_training_curve(training_csv, out_dir / "training_curve.png"):
            written.append("training_curve.png")
        finetune_csv = Path(training_csv).with_name("finetune.csv")
        if finetune_csv.is_file() and plot_finetune_curve(finetune_csv, out_dir / "finetune_curve.png"):
            written.append("finetune_curve.png")
    if policies:
        env, env_params = make_env(primary)
        c = policies[0]
        _, traj = run_episodes(env, env_params, c, eval_keys[:1], trajectory=True)
        live = traj["live"][0]
        lp = env_params.line
        plot_position_time(out_dir / "position_time.png", traj["time"][0][live], traj["position"][0][live],
                           np.where(traj["sheared"][0][live], np.nan, traj["temperature"][0][live]),
                           np.asarray(lp.coil_start), np.asarray(lp.coil_end), float(lp.line_length),
                           env.config.line.coils_per_zone, title=f"{c.name}: one {primary} episode")
        written.append("position_time.png")
    return written
