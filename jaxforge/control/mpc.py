"""Receding-horizon control (MPC) of the controlled zones through the differentiable twin.

Every control period the :class:`Planner` optimises the next ``horizon`` periods' actions of the controlled
zones (in [-1, 1], i.e. [0, P_max]) on the controller's twin started from the bar as it is now (the twin's
state, or the estimator's), applies the first period's and keeps the rest, shifted by one period, as the
next period's warm start.

* Objective: that of the open-loop gradient optimum (:mod:`jaxforge.evaluate.optimum`), over the horizon:
  the env's process objective (:func:`~jaxforge.env.episode_objective`: mean squared exit error of the
  pieces reaching the shear within the horizon in units of 5 K, plus ``overheat_weight`` times the squared
  excess over 1097 C).  The line file prices no energy, so there is no energy term.  ``terminal_weight``
  adds the mean squared deviation (5 K units) from the env's target profile of the segments still in the
  controlled zones at the horizon's end: what a piece has yet to gain beyond the horizon (a piece takes
  172 s, 35 periods, from zone 3's entry to the shear on the default line; a 12-period horizon with this
  cost beat a 20-period one with it and a 12-period one without it: docs/evaluation.md).  With a horizon
  over the whole episode it is 0 (every piece is cut).
* The 1100 C limit: an exact (L1) penalty ``constraint_weight`` per K of any element's growth above
  ``limit - constraint_margin`` within the horizon.  An L1 penalty is exact (the constrained optimum is
  the unconstrained one for a weight above the constraint's multiplier), where the objective's squared
  term alone trades a little overheat for exit accuracy; the margin covers the model's error over the
  horizon (the twin is the nominal line, the plant is this episode's).
* Solver: projected Adam, a fixed number of iterations (``iterations``), the best iterate kept.  A fixed
  count has no data-dependent loop: the evaluation vmaps it over episodes in one jit and the solve time
  has no tail; the projection (clip to [-1, 1]) makes the power bounds exact; it is the open-loop
  optimum's step rule, so with a horizon over the episode the two solve the same problem.
* Robust variant (``members > 1``): the same horizon cost over an ensemble of line-parameter draws
  (member 0 the nominal twin, the others drawn from ``ensemble_scenario``'s ranges in
  :mod:`jaxforge.env.scenarios`: diameter, specific heat, coil efficiency, emissivity, ambient, converter
  drift), vmapped: the expected cost (mean over members) plus the limit's penalty on the worst member.

What the planner knows: the twin (nominal parameters: ``env_params.estimator.line``, the controller's
twin), the bar's segment temperatures (every ring of them on a radial twin), its position and the line's
mode.  It learns of a downstream stop when the line reports it (as the PID does:
:meth:`~jaxforge.env.HeatingEnv.is_holding`); in a warm hold the pattern and its end are known (they are the
line's).

Continuous production (:class:`ShiftPlanner`, on a :class:`~jaxforge.env.production.ProductionEnv`): the same
solve over every bar in the heater (:class:`MeasuredLine`), the bars that empty a slot within the horizon replaced
by new ones at the trajectory's entry temperature.  A stop is known only as the line reports it (stopped, and for
how long), never how long it will last: the model holds the line's mode over the horizon (running: no stop;
stopped: the warm-hold strokes go on), and the plan follows the line when it changes.

The control layer knows the env and the twin, never the evaluation or an application: the evaluation wraps
:class:`Planner` as a controller (:func:`jaxforge.evaluate.controllers.mpc`), the edge controller calls
:meth:`Planner.compiled` directly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxforge.batching import batched_with
from jaxforge.env import episode_objective
from jaxforge.env import scenarios as scn
from jaxforge.env.heating import EXIT_ERROR_SCALE, OBJECTIVE_TERMS, EnvState
from jaxforge.env.wrappers import randomise_line
from jaxforge.twin import NORMAL, STOPPED, WARM_HOLD, HeatingLine


def _f(default, help, **kw):
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass(frozen=True)
class MpcConfig:
    """Settings of the receding-horizon controller (static: they shape the compiled graph)."""

    horizon: int = _f(12, "control periods optimised ahead (12 x 5 s: zone 5 and most of zone 4 to the shear; what "
                          "lies beyond, the terminal cost holds to the target profile)")
    iterations: int = _f(5, "projected Adam steps per control period")
    learning_rate: float = _f(0.05, "Adam step in action units (0.01 MW), cosine-decayed to a fifth over the steps")
    overheat_weight: float = _f(10.0, "weight of the objective's squared excess over 1097 C (as the optimum's)")
    constraint_weight: float = _f(10.0, "exact (L1) penalty per K of an element's growth above limit - margin")
    constraint_margin: float = _f(3.0, "K below the 1100 C limit where the exact penalty starts")
    terminal_weight: float = _f(1.0, "weight of the squared deviation from the target profile (5 K units) of "
                                     "the segments in the controlled zones at the horizon's end")
    members: int = _f(1, "parameter draws of the twin (1: the nominal twin; > 1: the robust variant)")
    ensemble_scenario: str = _f("train", "scenario whose ranges the robust variant's members are drawn from")
    seed: int = _f(0, "seed of the robust variant's member draws")

    def validate(self):
        def bad(name, allowed):
            raise ValueError(f"MpcConfig.{name} must be {allowed}, got {getattr(self, name)!r}")

        for name, lo in (("horizon", 1), ("iterations", 1), ("members", 1), ("seed", 0)):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                bad(name, f"an integer >= {lo}")
        if not (np.isfinite(self.learning_rate) and 0 < self.learning_rate <= 1):
            bad("learning_rate", "in (0, 1]")
        for name in ("overheat_weight", "constraint_weight", "terminal_weight"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                bad(name, "finite and >= 0")
        if not (np.isfinite(self.constraint_margin) and 0 <= self.constraint_margin <= 50):
            bad("constraint_margin", "in [0, 50] K")
        if self.ensemble_scenario not in scn.SCENARIOS:
            bad("ensemble_scenario", f"one of {sorted(scn.SCENARIOS)}")
        return self


@struct.dataclass
class MeasuredBar:
    """What the planner starts from: the bar and the line's mode now (one bar, the env's layout)."""

    temperature: jnp.ndarray  # (n_segments,) C, every segment (the twin's, or the estimator's mean); on a radial
    # twin (n_segments, n_radial), every ring of every segment, core first
    on_line: jnp.ndarray  # (n_segments,) bool, not yet cut at the shear
    tail: jnp.ndarray  # m, the bar's tail
    time: jnp.ndarray  # s since the episode (bar) began
    mode: jnp.ndarray  # int32, NORMAL or WARM_HOLD
    mode_time: jnp.ndarray  # s in that mode (the warm hold's progress)
    hold_done: jnp.ndarray  # bool, this bar's warm hold has happened
    hold_start: jnp.ndarray  # s, when the line stops (inf: no stop announced)


class Planner:
    """The receding-horizon controller of an env's controlled zones (pure functions, jit/vmap-able).

    ``env``: the env (wrapped or not) whose twin, action mapping, zone layout and objective terms the
    planner uses; ``env_params``: its parameters (the model is ``env_params.estimator.line``, the
    controller's twin).  Validates ``cfg`` here, before anything is compiled.
    """

    def __init__(self, env, env_params, cfg: MpcConfig = MpcConfig()):
        self.cfg = cfg.validate()
        self.env, self.env_params = env, env_params
        self.model = HeatingLine(env.config.model)
        self.nominal = env_params.estimator.line
        self.p_max = env.controlled_power(self.nominal.zone_max_power)
        self.members, self.upstream = self._ensemble()
        cpz = env.config.line.coils_per_zone
        self._controlled_start = float(np.asarray(self.nominal.coil_start)[env.config.controlled[0] * cpz])

    # -------------------------------------------------------------------------------- ensemble
    def _ensemble(self):
        """Stacked line parameters of the members and their fixed zones' delivered power fraction."""
        n_fixed = len(self.env.config.fixed)
        lp = jax.tree.map(lambda x: jnp.asarray(x)[None], self.nominal)
        scale = jnp.ones((1, n_fixed), jnp.float32)
        m = self.cfg.members
        if m == 1:
            return lp, scale
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), 0x3C), m - 1)
        draws = jax.vmap(lambda k: scn.sample(k, scn.SCENARIOS[self.cfg.ensemble_scenario]))(keys)
        drawn = jax.vmap(randomise_line, in_axes=(None, 0))(self.nominal, draws)
        drift = jnp.asarray(self.env.config.plant.power_drift)[jnp.asarray(self.env.config.fixed, jnp.int32)]
        drawn_scale = jnp.where(drift[None, :], draws["upstream_power_scale"][:, None], 1.0).astype(jnp.float32)
        cat = lambda a, b: jnp.concatenate([a, jnp.asarray(b, a.dtype)], 0)  # noqa: E731
        return jax.tree.map(cat, lp, drawn), cat(scale, drawn_scale)

    # -------------------------------------------------------------------------------- inputs
    def initial_plan(self):
        """(horizon, n_controlled) actions of the recipe: the warm start of a bar's first period."""
        recipe = self.env.controlled_power(jnp.asarray(self.env.config.plant.recipe_power, jnp.float32))
        a = jnp.clip(2.0 * recipe / self.p_max - 1.0, -1.0, 1.0)
        return jnp.broadcast_to(a, (self.cfg.horizon, a.shape[-1]))

    def bar_from_env(self, env_state, estimated: bool = False) -> MeasuredBar:
        """The bar of an env state: the twin's segment temperatures, or (``estimated``) the estimator's mean
        of them (on a radial twin every ring's); position, mode and a stop from the line (a stop as soon as the
        env's controllers learn of it)."""
        env, lp, ls = self.env, env_state.params, env_state.line
        radial = self.model.config.n_radial > 1
        if estimated:
            est = env.estimator.ring_temperature if radial else env.estimator.temperature
            temps = est(self.env_params.estimator, env_state.sensing.estimator)[0]
        else:
            temps = (env.line.ring_temperature if radial else env.line.temperature)(lp, ls)[0]
        hold_start = jnp.where(env.is_holding(env_state), lp.hold_start, jnp.inf)
        return MeasuredBar(temperature=temps, on_line=~ls.sheared[0], tail=ls.tail[0], time=ls.time, mode=ls.mode,
                           mode_time=ls.mode_time, hold_done=ls.hold_done, hold_start=hold_start)

    @staticmethod
    def measured(temperature, on_line, tail, time_s, in_hold, hold_time, hold_done=None, hold_start=np.inf):
        """A :class:`MeasuredBar` from host values (what the edge controller has each cycle): segment
        temperatures (C; on a radial twin every ring, (n_segments, n_radial)) and whether each is still on the
        line (the estimator's mean and ``on_line``), the
        tail (m), time since the bar began (s), whether the line is in a warm hold and for how long (s)."""
        in_hold = bool(in_hold)
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return MeasuredBar(temperature=f(temperature), on_line=jnp.asarray(on_line, bool), tail=f(tail),
                           time=f(time_s), mode=jnp.asarray(WARM_HOLD if in_hold else NORMAL, jnp.int32),
                           mode_time=f(hold_time if in_hold else 0.0),
                           hold_done=jnp.asarray(in_hold if hold_done is None else hold_done, bool),
                           hold_start=f(hold_start))

    # -------------------------------------------------------------------------------- cost
    def _line_state(self, lp, bar: MeasuredBar):
        """The twin's state of the measured bar for one member (its enthalpy from the member's specific heat;
        every element's running maximum restarted at its (hottest ring's) temperature now: the limit binds from
        now on)."""
        n_radial = self.model.config.n_radial
        want = (self.model.config.n_segments,) + ((n_radial,) if n_radial > 1 else ())
        if bar.temperature.shape != want:
            raise ValueError(f"MeasuredBar.temperature must have shape {want}" + (
                f" (every ring of every segment, core first: the twin has LineConfig.n_radial = {n_radial})"
                if n_radial > 1 else "") + f", got {bar.temperature.shape}")
        rings = dict(ring_temperature_c=bar.temperature[None]) if n_radial > 1 else dict(
            temperature_c=bar.temperature[None])
        ls = self.model.initial_state(lp, head_position=bar.tail + lp.bar_length, **rings)
        return ls.replace(time=jnp.asarray(bar.time, ls.time.dtype), mode=bar.mode,
                          mode_time=jnp.asarray(bar.mode_time, ls.mode_time.dtype), hold_done=bar.hold_done,
                          sheared=~bar.on_line[None])

    def member_cost(self, actions, lp, upstream, bar: MeasuredBar):
        """(tracking cost, K of growth above limit - margin) of ``actions`` (horizon, n) for one member."""
        env, env_params, cfg = self.env, self.env_params, self.cfg
        lp = lp.replace(hold_start=jnp.asarray(bar.hold_start, lp.hold_start.dtype))
        ls0 = self._line_state(lp, bar)
        st0 = EnvState(line=ls0, params=lp, upstream_scale=upstream, step=jnp.asarray(0, jnp.int32), extras={})

        def body(carry, a):
            st, sums = carry
            controlled = self.action_power(a)
            ls, _ = self.model.step(lp, st.line, env.zone_powers(st, env_params, controlled))
            new = st.replace(line=ls)
            terms = env.objective_terms(st, new, env_params)
            return (new, tuple(s + terms[k] for s, k in zip(sums, OBJECTIVE_TERMS))), None

        zero = jnp.asarray(0.0, jnp.float32)
        carry = batched_with((st0, (zero, zero, zero)), actions, lp, upstream, bar)  # the body traced once under vmap
        (st, sums), _ = jax.lax.scan(body, carry, actions)
        track = episode_objective(*sums, overheat_weight=cfg.overheat_weight)
        limit = env.spec.max_temperature - cfg.constraint_margin
        excess = lambda t: jnp.sum(jax.nn.relu(t - limit))  # noqa: E731
        growth = excess(st.line.max_temperature) - excess(ls0.max_temperature)
        if cfg.terminal_weight > 0:
            ls = st.line
            centres = self.model.segment_centres(lp, ls.tail)[0]
            inside = ~ls.sheared[0] & (centres >= self._controlled_start)
            dev = (self.model.temperature(lp, ls)[0] - env.target_at(centres, lp, env_params)) / EXIT_ERROR_SCALE
            track = track + cfg.terminal_weight * jnp.sum(jnp.where(inside, dev**2, 0.0)) / jnp.maximum(
                jnp.sum(inside), 1)
        return track, growth

    def cost(self, actions, bar: MeasuredBar):
        """The horizon's cost of ``actions``: the members' mean tracking cost plus the exact penalty on the
        worst member's growth above the limit's margin."""
        track, growth = jax.vmap(self.member_cost, in_axes=(None, 0, 0, None))(actions, self.members, self.upstream,
                                                                               bar)
        return jnp.mean(track) + self.cfg.constraint_weight * jnp.max(growth)

    # -------------------------------------------------------------------------------- solve
    def solve(self, bar: MeasuredBar, warm, iterations: int | None = None):
        """``iterations`` (default ``cfg.iterations``) projected Adam steps from ``warm`` (horizon, n).
        Returns ``(best actions, best cost, cost of every iterate (iterations,))``."""
        k = self.cfg.iterations if iterations is None else int(iterations)
        opt = optax.adam(optax.cosine_decay_schedule(self.cfg.learning_rate, max(k, 1), alpha=0.2))
        value_and_grad = jax.value_and_grad(self.cost)
        a0 = jnp.clip(jnp.asarray(warm, jnp.float32), -1.0, 1.0)

        def body(carry, _):
            a, opt_state, best_a, best_l = carry
            l, g = value_and_grad(a, bar)
            better = l < best_l
            best_a, best_l = jnp.where(better, a, best_a), jnp.where(better, l, best_l)
            upd, opt_state = opt.update(g, opt_state, a)
            a = jnp.clip(optax.apply_updates(a, upd), -1.0, 1.0)  # projection onto the power bounds
            return (a, opt_state, best_a, best_l), l

        carry = batched_with((a0, opt.init(a0), a0, jnp.asarray(jnp.inf, jnp.float32)), a0, bar)
        (a, _, best_a, best_l), hist = jax.lax.scan(body, carry, None, length=k)
        final_l = self.cost(a, bar)
        better = final_l < best_l
        return jnp.where(better, a, best_a), jnp.where(better, final_l, best_l), hist

    def action_power(self, action):
        """The controlled zones' powers (W) of actions in [-1, 1] (clipped there): [0, P_max]."""
        return 0.5 * (jnp.clip(action, -1.0, 1.0) + 1.0) * self.p_max

    @staticmethod
    def shift(plan):
        """The plan one period on: drop the period just applied, repeat the last."""
        return jnp.concatenate([plan[1:], plan[-1:]], axis=0)

    def act(self, bar: MeasuredBar, warm):
        """One control period: ``(action (n,) in [-1, 1], next warm start, cost)``."""
        plan, best, _ = self.solve(bar, warm)
        return plan[0], self.shift(plan), best

    def compiled(self):
        """``next_powers(bar, warm) -> (controlled zones' powers W (n,), next warm start, cost)``, jitted once
        (the edge controller's call, warm start carried between calls; start from :meth:`initial_plan`)."""

        def next_powers(bar, warm):
            action, nxt, best = self.act(bar, warm)
            return self.action_power(action), nxt, best

        return jax.jit(next_powers)


@struct.dataclass
class MeasuredLine:
    """What the shift planner starts from in continuous production: every bar slot of the heater (the production
    env's layout) and the line's mode as the line reports it.  No stop's end: nobody knows it."""

    temperature: jnp.ndarray  # (n_slots, n_segments) C; on a radial twin (n_slots, n_segments, n_radial), core first
    sheared: jnp.ndarray  # (n_slots, n_segments) bool: cut at the shear (or left before the shift)
    tail: jnp.ndarray  # (n_slots,) m, each bar's tail
    time: jnp.ndarray  # s into the shift
    mode: jnp.ndarray  # int32, NORMAL (running) or WARM_HOLD (stopped)
    mode_time: jnp.ndarray  # s in that mode: into the stop, or since the restart
    still: jnp.ndarray = False  # bool: stopped without the warm-hold strokes (the line's "stopped"), the bars at rest


class ShiftPlanner(Planner):
    """:class:`Planner` for continuous production (module docstring): the horizon's cost over every bar in the
    heater.  ``env`` a production env (:class:`~jaxforge.env.production.ProductionEnv`, wrapped or not)."""

    def __init__(self, env, env_params, cfg: MpcConfig = MpcConfig()):
        if env.config.mode != "production":
            raise ValueError(f"ShiftPlanner plans continuous production: EnvConfig.mode must be 'production', got "
                             f"{env.config.mode!r} (the one-bar episode has Planner)")
        super().__init__(env, env_params, cfg)
        self.n_slots = getattr(env, "unwrapped", env).n_slots
        self.model = HeatingLine(dataclasses.replace(env.config.model, n_bars=self.n_slots, hold_repeat=True))

    def line_from_env(self, env_state) -> MeasuredLine:
        """Every bar of a production env state as the twin has it (its surface temperatures, every ring on a radial
        twin), and the line's mode.  Nothing of the shift's stop draws (``state.production``) is read."""
        lp, ls = env_state.params, env_state.line
        radial = self.model.config.n_radial > 1
        temps = (self.env.line.ring_temperature if radial else self.env.line.temperature)(lp, ls)
        return MeasuredLine(temperature=temps, sheared=ls.sheared, tail=ls.tail, time=ls.time,
                            mode=jnp.where(ls.mode != NORMAL, WARM_HOLD, NORMAL).astype(jnp.int32),
                            mode_time=ls.mode_time, still=ls.mode == STOPPED)

    def line_from_tracker(self, env_state) -> MeasuredLine:
        """Every bar as the bar tracker of a production env state has it (``state.extras["tracker"]``), the line's
        mode as the line reports it (:meth:`line_from_tracker_state`)."""
        if "tracker" not in env_state.extras:
            raise ValueError("ShiftPlanner.line_from_tracker needs an env that tracks the bars (EnvConfig.observation "
                             "or safety_state 'tracked')")
        ls = env_state.line
        return self.line_from_tracker_state(env_state.extras["tracker"], ls.time, ls.mode != NORMAL, ls.mode_time)

    def line_from_tracker_state(self, tracker_state, time_s, stopped, mode_time) -> MeasuredLine:
        """Every bar as a bar tracker has it (:mod:`jaxforge.estimate.tracking`, built from what the line measures:
        an upper bound of each piece), at the line's state: ``time_s`` into the shift, ``stopped``, ``mode_time`` s
        into the stop (or since the restart).  What the edge controller plans from."""
        core = getattr(self.env, "unwrapped", self.env)
        tl = tracker_state.line
        temps = core.tracker.temperature(core.tracker_params(self.env_params), tracker_state)
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        stopped = jnp.asarray(stopped, bool)
        return MeasuredLine(temperature=temps, sheared=tl.sheared, tail=tl.tail, time=f(time_s),
                            mode=jnp.where(stopped, WARM_HOLD, NORMAL).astype(jnp.int32), mode_time=f(mode_time),
                            still=stopped & tracker_state.still)

    @staticmethod
    def measured(temperature, sheared, tail, time_s, stopped, mode_time, still=False) -> MeasuredLine:
        """A :class:`MeasuredLine` from host values: every slot's segment temperatures (C) and whether each piece is
        cut, the tails (m), the shift time (s), whether the line is stopped and for how long it has been stopped
        (or running since the restart), s; ``still``: stopped without the strokes."""
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return MeasuredLine(temperature=f(temperature), sheared=jnp.asarray(sheared, bool), tail=f(tail),
                            time=f(time_s), mode=jnp.asarray(WARM_HOLD if stopped else NORMAL, jnp.int32),
                            mode_time=f(mode_time), still=jnp.asarray(bool(stopped) and bool(still)))

    def _model_params(self, lp, line: MeasuredLine):
        """A member's line with the line's mode held over the horizon: no stop starts (``hold_start`` inf) and a
        stop under way does not end (``hold_duration`` inf), its strokes repeating every pattern
        (``hold_cycle``, the line's pattern), none where the line is stopped still (``hold_speed`` 0)."""
        inf = jnp.asarray(jnp.inf, lp.hold_start.dtype)
        speed = jnp.where(jnp.asarray(line.still, bool), 0.0, lp.hold_speed).astype(lp.hold_speed.dtype)
        return lp.replace(hold_cycle=lp.hold_duration, hold_start=inf, hold_duration=inf, hold_speed=speed)

    def _line_state(self, lp, line: MeasuredLine):
        n_radial = self.model.config.n_radial
        want = (self.n_slots, self.model.config.n_segments) + ((n_radial,) if n_radial > 1 else ())
        if line.temperature.shape != want:
            raise ValueError(f"MeasuredLine.temperature must have shape {want} (every bar slot" + (
                ", every ring of every segment, core first" if n_radial > 1 else "") + f"), got "
                f"{line.temperature.shape}")
        rings = dict(ring_temperature_c=line.temperature) if n_radial > 1 else dict(temperature_c=line.temperature)
        ls = self.model.initial_state(lp, **rings)
        return ls.replace(tail=jnp.asarray(line.tail, ls.tail.dtype), sheared=line.sheared,
                          time=jnp.asarray(line.time, ls.time.dtype), mode=line.mode,
                          mode_time=jnp.asarray(line.mode_time, ls.mode_time.dtype),
                          hold_done=jnp.asarray(line.mode != NORMAL))

    def member_cost(self, actions, lp, upstream, line: MeasuredLine):
        """(tracking cost, K of growth above limit - margin) of ``actions`` (horizon, n) for one member, over every
        piece of every bar: the pieces cut within the horizon, the live pieces' growth above the limit's margin,
        and at the horizon's end the pieces in the controlled zones against the target profile."""
        env, env_params, cfg = self.env, self.env_params, self.cfg
        lp = self._model_params(lp, line)
        ls0 = self._line_state(lp, line)
        st0 = EnvState(line=ls0, params=lp, upstream_scale=upstream, step=jnp.asarray(0, jnp.int32), extras={})
        # A slot that empties within the horizon takes a bar at the trajectory's entry temperature: it enters far
        # from the controlled zones, so within a horizon only its place in the queue matters.
        stock = jnp.broadcast_to(env.target_at(0.0, lp, env_params), ls0.max_temperature.shape)
        limit = env.spec.max_temperature - cfg.constraint_margin

        def live_excess(ls, sheared):
            return jnp.sum(jnp.where(sheared, 0.0, jax.nn.relu(ls.max_temperature - limit)))

        def body(carry, a):
            st, sums, growth = carry
            fed = st.replace(line=self.model.feed(lp, st.line, stock))
            controlled = self.action_power(a)
            ls, _ = self.model.step(lp, fed.line, env.zone_powers(fed, env_params, controlled))
            new = fed.replace(line=ls)
            terms = env.objective_terms(fed, new, env_params)
            # Growth above the margin of the pieces on the line this period (a refilled slot's old maxima go).
            growth = growth + live_excess(ls, fed.line.sheared) - live_excess(fed.line, fed.line.sheared)
            return (new, tuple(s + terms[k] for s, k in zip(sums, OBJECTIVE_TERMS)), growth), None

        zero = jnp.asarray(0.0, jnp.float32)
        carry = batched_with((st0, (zero, zero, zero), zero), actions, lp, upstream, line)
        (st, sums, growth), _ = jax.lax.scan(body, carry, actions)
        track = episode_objective(*sums, overheat_weight=cfg.overheat_weight)
        if cfg.terminal_weight > 0:
            ls = st.line
            centres = self.model.segment_centres(lp, ls.tail)
            inside = ~ls.sheared & (centres >= self._controlled_start) & (centres < lp.line_length)
            dev = (self.model.temperature(lp, ls) - env.target_at(centres, lp, env_params)) / EXIT_ERROR_SCALE
            track = track + cfg.terminal_weight * jnp.sum(jnp.where(inside, dev**2, 0.0)) / jnp.maximum(
                jnp.sum(inside), 1)
        return track, growth
