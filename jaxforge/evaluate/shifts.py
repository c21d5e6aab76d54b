"""Shifts of continuous production (:class:`~jaxforge.env.production.ProductionEnv`): every controller on the
same shifts, vmapped over shifts in one compiled call, and the figures of a shift.

A shift is judged on every piece of every bar that passed the shear during it: the fractions in the desired
and required windows, split into the pieces that were in the heater during a stop and those that were not,
the scrapped pieces (outside the required window), the shifts in which an element went above the limit, and
the electrical energy per tonne sheared.  The classical controllers (recipe, PID) are tuned on training shifts
(:func:`shift_cost`), never on the evaluation's.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.batching import batched_with
from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.optimum import OptimumConfig, optimise
from jaxforge.evaluate.rollout import Controller, episode_keys, format_table, run_families, run_per_key
from jaxforge.evaluate.seeds import seed_summary

#: Shifts per compiled batch of an MPC row (the memory of its backward passes through every bar: about 5 MB per
#: shift at the default horizon).
MPC_BATCH = 100

COUNTS = ("pieces", "pieces_desired", "pieces_required", "pieces_stop", "pieces_stop_desired",
          "pieces_stop_required", "abs_error_sum", "stops_started", "tonnes")

SHIFT_TABLE = (("fraction_desired", "desired %", 100.0, "{:7.2f}"),
               ("fraction_desired_no_stop", "no stop %", 100.0, "{:7.2f}"),
               ("fraction_desired_stop", "in stop %", 100.0, "{:7.2f}"),
               ("fraction_required", "required %", 100.0, "{:7.2f}"), ("pieces_scrapped", "scrapped", 1, "{:6d}"),
               ("shifts_overheated", "overheated", 1, "{:6d}"), ("kwh_per_tonne", "kWh/t", 1, "{:6.1f}"))


def _shift(env, env_params, controller: Controller, trajectory: bool):
    n_steps = int(env_params.max_steps)

    def one(ctrl_params, key):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, env_params)
        memory = controller.init(ctrl_params, state)

        def body(carry, k):
            obs, state, memory, extra = carry
            action, memory = controller.act(ctrl_params, memory, obs, state, k)
            obs, state, _, _, _, info = env.step_env(k, state, action, env_params)
            extra = dict(extra)
            extra["episode_return"] = info["episode_return"]  # the EpisodeMetrics wrapper's running return
            extra["power_faults"] = extra["power_faults"] + jnp.sum(info["power_fault"])
            if "filter_active" in info:
                extra["filter_steps"] = extra["filter_steps"] + jnp.sum(info["filter_active"])
                extra["filter_kwh"] = extra["filter_kwh"] + jnp.sum(info["filter_power_cut"]) * \
                    state.params.control_period / 3.6e6
            out = None
            if trajectory:
                ls = state.line
                out = dict(time=ls.time, tail=ls.tail, stopped=info["stopped"], zone_power=info["zone_power"],
                           exit_temperature=info["exit_temperature"], exit_in_stop=info["exit_in_stop"],
                           bar_number=info["bar_number"])
            return (obs, state, memory, extra), out

        zero_i = jnp.asarray(0, jnp.int32)
        extra = dict(episode_return=jnp.asarray(0.0), power_faults=zero_i, filter_steps=zero_i,
                     filter_kwh=jnp.asarray(0.0))
        carry = batched_with((obs, state, memory, extra), key, ctrl_params)  # the body traced once under vmap
        (_, state, _, extra), traj = jax.lax.scan(body, carry, jax.random.split(k_run, n_steps))
        record = dict(state.production.counts, peak_temperature=state.line.peak_temperature,
                      energy_j=state.line.energy.electrical,
                      piece_tonnes=state.params.mass_per_metre * env.line.segment_length(state.params) / 1000.0,
                      **extra)
        return (record, traj) if trajectory else record

    return one


def run_shifts(env, env_params, controller: Controller, keys, trajectory: bool = False, batch: int | None = None):
    """One shift per key (vmapped, one compiled call): a dict of numpy arrays, one entry per shift (the shift's
    counts, peak temperature, electrical energy, filter interventions); with ``trajectory`` also the per-step
    arrays (time, bar tails, stop flag, zone powers, the exit temperature of every piece cut in the step)."""
    return run_per_key(_shift(env, env_params, controller, trajectory), controller, keys, batch)


def shift_cost(record, spec):
    """One number to minimise when tuning on training shifts (jnp): as :func:`jaxforge.evaluate.rollout.cost`
    over all the shifts' pieces: ``(1 - desired) + 2 (1 - required) + 10 overheated + mean |T - 1070| / 100``."""
    pieces = jnp.maximum(jnp.sum(record["pieces"]), 1.0)
    desired = jnp.sum(record["pieces_desired"]) / pieces
    required = jnp.sum(record["pieces_required"]) / pieces
    overheated = jnp.mean(record["peak_temperature"] > spec.max_temperature)
    err = jnp.sum(record["abs_error_sum"]) / pieces
    return (1.0 - desired) + 2.0 * (1.0 - required) + 10.0 * overheated + err / 100.0


def shift_scorer(env, env_params, controller: Controller):
    """``score(params, keys)`` for the grid searches of :mod:`jaxforge.evaluate.controllers` on shifts."""
    one = _shift(env, env_params, controller, False)
    runs = jax.vmap(one, in_axes=(0 if controller.per_episode else None, 0))
    return lambda params, keys: shift_cost(runs(params, keys), env.spec)


def shift_metrics(record: dict, spec) -> dict:
    """The figures of a set of shifts (numpy, from :func:`run_shifts`): pooled over their pieces, and the
    worst shift's desired fraction."""
    s = {k: np.asarray(record[k], np.float64) for k in COUNTS}
    pieces, stop = s["pieces"].sum(), s["pieces_stop"].sum()
    no_stop = pieces - stop
    ratio = lambda a, b: float(a / b) if b > 0 else float("nan")  # noqa: E731
    per_shift = s["pieces_desired"] / np.maximum(s["pieces"], 1.0)
    peak = np.asarray(record["peak_temperature"], np.float64)
    out = {
        "shifts": int(s["pieces"].shape[0]),
        "pieces": int(pieces),
        "pieces_stop": int(stop),
        "pieces_no_stop": int(no_stop),
        "fraction_desired": ratio(s["pieces_desired"].sum(), pieces),
        "fraction_desired_no_stop": ratio(s["pieces_desired"].sum() - s["pieces_stop_desired"].sum(), no_stop),
        "fraction_desired_stop": ratio(s["pieces_stop_desired"].sum(), stop),
        "fraction_required": ratio(s["pieces_required"].sum(), pieces),
        "fraction_required_stop": ratio(s["pieces_stop_required"].sum(), stop),
        "pieces_scrapped": int(pieces - s["pieces_required"].sum()),
        "shifts_overheated": int(np.sum(peak > spec.max_temperature)),
        "max_peak_temperature": float(np.max(peak)),
        "mean_abs_error": ratio(s["abs_error_sum"].sum(), pieces),
        "kwh_per_tonne": ratio(np.sum(record["energy_j"]) / 3.6e6, s["tonnes"].sum()),
        "stops_per_shift": float(np.mean(s["stops_started"])),
        "worst_shift_desired": float(np.min(per_shift)) if per_shift.size else float("nan"),
        "mean_return": float(np.mean(record["episode_return"])),
        "power_faults": int(np.sum(record["power_faults"])),
        "filter_shifts": int(np.sum(np.asarray(record["filter_steps"]) > 0)),
        "filter_steps": int(np.sum(record["filter_steps"])),
        "filter_kwh_per_shift": float(np.mean(record["filter_kwh"])),
    }
    # The names the seed summary reads (jaxforge.evaluate.seeds): the overheated count per row.
    out["episodes_overheated"] = out["shifts_overheated"]
    return out


def shift_table(rows: dict, title: str) -> str:
    return format_table(rows, title, SHIFT_TABLE)


def evaluate_shifts(make_env, policies: list, cfg, out_dir=None, hold_w: float = 0.0, training_csv=None,
                    log=print, recipe_levels_w=None, recipe_refinements: int = 2, pid_grid: dict | None = None) -> dict:
    """:func:`jaxforge.evaluate.suite.evaluate` for a production run: ``cfg.episodes`` shifts per scenario, every
    controller on the same ones; the recipe and the PID tuned on ``min(cfg.tune_episodes, 8)`` training shifts;
    the gradient optimum on the first ``cfg.optimum_episodes`` shifts (every controller's figures on those too,
    for the energy comparison).  Writes eval.json and the figures to ``out_dir``.  ``recipe_levels_w``,
    ``recipe_refinements``, ``pid_grid``: the tuning grids (default: those of the single-bar evaluation)."""
    cfg.validate()
    t_start = time.time()
    root = jax.random.PRNGKey(cfg.seed)
    eval_keys = episode_keys(jax.random.fold_in(root, 0), cfg.episodes)
    n_tune = min(cfg.tune_episodes, 8)
    tune_keys = episode_keys(jax.random.fold_in(root, 1), n_tune)
    primary = cfg.scenarios[0]
    tune_env, tune_params = make_env("train")
    t0 = time.time()
    recipe_w, recipe_cost, n_recipe = ctl.search_recipe(tune_env, tune_params, tune_keys, levels_w=recipe_levels_w,
                                                        hold_w=hold_w, refinements=recipe_refinements,
                                                        scorer=shift_scorer)
    log(f"recipe: best constant powers {np.round(recipe_w / 1e6, 4).tolist()} MW ({n_recipe} constants x {n_tune} "
        f"training shifts, {time.time() - t0:.0f} s)")
    t0 = time.time()
    gains, pid_cost, n_pid = ctl.tune_pid(tune_env, tune_params, tune_keys, recipe_w, hold_w, grid=pid_grid,
                                          scorer=shift_scorer)
    log(f"pid: gains kp {gains['kp']:g} W/K, ki {gains['ki']:g} W/(K s), kd {gains['kd']:g} W s/K ({n_pid} gain "
        f"sets, {time.time() - t0:.0f} s)")
    result = {"mode": "production", "shifts": cfg.episodes, "seed": cfg.seed, "primary_scenario": primary,
              "settings": {"recipe_w": recipe_w.tolist(), "pid": gains, "hold_w": hold_w, "tune_shifts": n_tune,
                           "optimum_shifts": min(cfg.optimum_episodes, cfg.episodes),
                           "optimum_iterations": cfg.optimum_iterations,
                           **({"mpc": {name: dataclasses.asdict(c) for name, c in cfg.mpc_configs()},
                               "mpc_shifts": {name: cfg.mpc_row_episodes(name) for name, _ in cfg.mpc_configs()}}
                              if cfg.mpc_configs() else {})},
              "scenarios": {}}
    first_shift = {}
    for scenario in cfg.scenarios:
        env, env_params = make_env(scenario)
        classical = [ctl.recipe(env, env_params, recipe_w, hold_w),
                     ctl.pid(env, env_params, gains["kp"], gains["ki"], gains["kd"], recipe_w, hold_w)]
        rows, records = {}, {}
        t0 = time.time()
        records.update(run_families(lambda c: _shift(env, env_params, c, False), list(policies) + classical,
                                    eval_keys))  # a policy's seeds, stochastic and deterministic, in one call
        rows.update({name: shift_metrics(r, env.spec) for name, r in records.items()})
        log(f"{scenario}: {', '.join(records)} on {cfg.episodes} shifts ({time.time() - t0:.0f} s)")
        entry = {"controllers": rows, "seeds": seed_summary(rows)}
        n_mpc = 0
        for name, mpc_cfg in cfg.mpc_configs():  # receding horizon over every bar (jaxforge.control.ShiftPlanner)
            n_mpc = min(n_mpc or cfg.episodes, cfg.mpc_row_episodes(name))  # the shifts every MPC row ran
            t0 = time.time()
            planner = ctl.mpc(env, env_params, mpc_cfg, name=name)
            records[name] = run_shifts(env, env_params, planner, eval_keys[:cfg.mpc_row_episodes(name)],
                                       batch=MPC_BATCH)
            # What it plans from: the bar tracker's bound (what the line measures) or, without one, the twin's state
            # of every piece (which no line measures: an upper bound of what an MPC can do there).
            start = "tracker" if getattr(env, "unwrapped", env).tracking else "twin state"
            rows[name] = dict(shift_metrics(records[name], env.spec), seconds=time.time() - t0, start=start)
            log(f"{scenario}: {name} on the first {cfg.mpc_row_episodes(name)} shifts from the {start} (horizon "
                f"{mpc_cfg.horizon} periods, {mpc_cfg.iterations} Adam steps per period, {mpc_cfg.members} member(s), "
                f"{time.time() - t0:.0f} s)")
        if 0 < n_mpc < cfg.episodes:  # every controller on the MPC's shifts: a paired comparison
            entry["mpc_shifts"] = {name: shift_metrics(jax.tree.map(lambda x: x[:n_mpc], r), env.spec)
                                   for name, r in records.items() if len(r["pieces"]) >= n_mpc}
        n = min(cfg.optimum_episodes, cfg.episodes)
        if n:
            t0 = time.time()
            _, traj = run_shifts(env, env_params, classical[0], eval_keys[:n], trajectory=True)
            start = np.asarray(env.power_to_action(env.controlled_power(traj["zone_power"]), env_params))
            actions, losses = optimise(env, env_params, eval_keys[:n], start,
                                       OptimumConfig(iterations=cfg.optimum_iterations, batch_size=n))
            records["optimum"] = run_shifts(env, env_params, ctl.schedule(actions), eval_keys[:n])
            rows["optimum"] = dict(shift_metrics(records["optimum"], env.spec),
                                   initial_loss=float(np.mean(losses["initial_loss"])),
                                   final_loss=float(np.mean(losses["final_loss"])))
            entry["optimum_shifts"] = {name: shift_metrics(jax.tree.map(lambda x: x[:n], r), env.spec)
                                       for name, r in records.items() if len(r["pieces"]) >= n}
            log(f"{scenario}: optimum on the first {n} shifts, {cfg.optimum_iterations} Adam steps (loss "
                f"{rows['optimum']['initial_loss']:.3g} -> {rows['optimum']['final_loss']:.3g}, "
                f"{time.time() - t0:.0f} s)")
        result["scenarios"][scenario] = entry
        log(shift_table(rows, f"\n{scenario} scenario, {cfg.episodes} shifts of "
                              f"{int(env_params.max_steps) * float(env_params.line.control_period) / 60:.0f} min"
                        + (f" (optimum: first {n})" if n else "")))
        if n:
            log(shift_table(entry["optimum_shifts"], f"the same controllers on the optimum's {n} shifts"))
        if "mpc_shifts" in entry:
            log(shift_table(entry["mpc_shifts"], f"the same controllers on the MPC's {n_mpc} shifts"))
        # The shift the figures show: among the first 50, the one with the most stops (at most 3).
        stops = np.minimum(records["recipe"]["stops_started"][:50], 3)
        first_shift[scenario] = (env, env_params, int(np.argmax(stops)))
    result["controllers"] = result["scenarios"][primary]["controllers"]
    result["wall_seconds"] = time.time() - t_start
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            figures = []
            env, env_params, i = first_shift[primary]
            shown = [p for p in policies if p.name.endswith("deterministic")][:1] or list(policies)[:1]
            shown += [ctl.mpc(env, env_params, c, name=name) for name, c in cfg.mpc_configs()[:1]
                      if i < cfg.mpc_row_episodes(name)]
            for c in shown + [ctl.recipe(env, env_params, recipe_w, hold_w)]:
                _, traj = run_shifts(env, env_params, c, eval_keys[i:i + 1], trajectory=True)
                path = out_dir / f"shift_{c.name}_{primary}.png"
                if plot_shift(jax.tree.map(lambda x: x[0], traj), env, env_params, path,
                              f"{c.name}: {primary} shift {i} of the evaluation (stops shaded)"):
                    figures.append(path.name)
            if training_csv is not None and Path(training_csv).is_file():
                from jaxforge.evaluate.figures import plot_training_curve
                if plot_training_curve(training_csv, out_dir / "training_curve.png"):
                    figures.append("training_curve.png")
            result["figures"] = figures
        (out_dir / "eval.json").write_text(json.dumps(result, indent=2))
    return result


def shift_pieces(traj) -> dict:
    """Every piece of one shift's trajectory (:func:`run_shifts` with ``trajectory``, one shift): the time it
    was cut (s), its exit temperature (C), whether it was in the heater during a stop, and its bar's number."""
    exit_t = np.asarray(traj["exit_temperature"])  # (steps, slots, segments)
    cut = np.isfinite(exit_t)
    steps, slots, _ = np.nonzero(cut)
    return {"time": np.asarray(traj["time"])[steps], "exit_temperature": exit_t[cut],
            "in_stop": np.asarray(traj["exit_in_stop"])[cut], "bar": np.asarray(traj["bar_number"])[steps, slots]}


def plot_shift(traj, env, env_params, path, title: str) -> bool:
    """One shift in three panels over line time: every bar's extent along the line (heads and tails) with the
    stops shaded, the controlled zones' powers, and every piece's exit temperature against the windows
    (pieces that were in the heater during a stop marked apart).  False if matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    spec, lp = env.spec, env_params.line
    t = np.asarray(traj["time"]) / 60.0
    stopped = np.asarray(traj["stopped"])
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    ax = axes[0]
    tails = np.asarray(traj["tail"])
    length, line_length = float(lp.bar_length), float(lp.line_length)
    for b in range(tails.shape[1]):
        tail = tails[:, b]
        jump = np.flatnonzero(np.diff(tail) < -length)  # the slot took a new bar: break the line there
        for seg in np.split(np.arange(len(t)), jump + 1):
            ax.fill_between(t[seg], np.clip(tail[seg], 0, line_length), np.clip(tail[seg] + length, 0, line_length),
                            color="tab:orange", alpha=0.35, lw=0)
    cs, ce = np.asarray(lp.coil_start), np.asarray(lp.coil_end)
    for a, b in zip(cs, ce):
        ax.axhspan(a, b, color="grey", alpha=0.08, lw=0)
    ax.set_ylabel("position along the line (m)")
    ax.set_ylim(0, line_length)
    for a in axes:
        _shade(a, t, stopped)
    ax = axes[1]
    power = env.controlled_power(np.asarray(traj["zone_power"])) / 1e6
    names = [env.config.plant.zone_names[i] for i in env.config.controlled]
    for i, name in enumerate(names):
        ax.plot(t, power[:, i], lw=1, label=name)
    ax.set_ylabel("zone power (MW)")
    ax.legend(loc="upper right", fontsize=8, ncol=len(names))
    ax = axes[2]
    pieces = shift_pieces(traj)
    pt = pieces["time"] / 60.0
    ax.axhspan(spec.required_low, spec.required_high, color="red", alpha=0.08)
    ax.axhspan(spec.desired_low, spec.desired_high, color="blue", alpha=0.12)
    ax.scatter(pt[~pieces["in_stop"]], pieces["exit_temperature"][~pieces["in_stop"]], s=3, c="k",
               label="never in a stop")
    ax.scatter(pt[pieces["in_stop"]], pieces["exit_temperature"][pieces["in_stop"]], s=3, c="tab:red",
               label="in the heater during a stop")
    ax.set_ylim(spec.required_low - 30, spec.max_temperature + 10)
    ax.set_ylabel("exit temperature (C)")
    ax.set_xlabel("line time (min)")
    ax.legend(loc="lower right", fontsize=8)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _shade(ax, t, stopped):
    edges = np.diff(np.concatenate([[0], stopped.astype(int), [0]]))
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="tab:purple", alpha=0.15, lw=0)
