"""What is not the heating MDP, as thin wrappers with the same ``reset``/``step`` signature (gymnax and
Brax style): each is read, tested and reused on its own.

* :class:`DomainRandomization` - this episode's line physics drawn from ``params.scenario`` (diameter,
  specific heat, coil efficiency, emissivity, ambient, converter drift): domain randomisation through the
  params pytree.
* :class:`Shield` - the safety shield (paper 3.5): a controlled zone with an element within
  ``params.shield_margin`` of the limit gets no power.  One implementation (:func:`hot_zones`), used by
  training, the evaluation and the edge controller.
* :class:`SafetyFilter` - the predictive safety filter: before an action is applied the twin predicts the
  coming control period at the hottest corner of ``params.safety_uncertainty``; a controlled zone whose
  elements would pass ``max_temperature - params.safety_margin`` gets the largest fraction of its power that
  keeps them below (:func:`safe_zone_power`, the pure function the edge controller calls too).
* :class:`TimeLimit` - truncation at ``params.max_steps`` (a truncation, not a termination: the trainer
  bootstraps it).
* :class:`EpisodeMetrics` - the episode's return and length, and at its end the env's per-episode
  figures (``env.episode_metrics``), in ``info["episode"]``: a trainer logs them without knowing their
  names (gymnax's LogWrapper).
* :class:`AutoReset` - a fresh episode where one ended, ``info["final_obs"]`` the observation before the
  reset; ``step(..., reset_to=(obs, state))`` starts a fresh episode drawn ahead (the reset pool, declared
  by ``supports_reset_to``).  ``step_env`` is the wrapped env's step without the reset.

:func:`wrap` assembles the standard stack; attribute access falls through to the wrapped env, so
``env.line``, ``env.observation_size()`` and the like work on any wrapper.
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp

from jaxforge.env import scenarios as scn
from jaxforge.env.heating import EnvState
from jaxforge.estimate.tracking import TrackerParams, TrackerState
from jaxforge.physics import above_curie_weight, convective_loss, enthalpy, radiative_loss
from jaxforge.physics import temperature as temperature_of
from jaxforge.twin import NORMAL, WARM_HOLD


class Wrapper:
    """Passes everything through to the wrapped env; subclasses override ``reset`` and ``step``."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)


# ------------------------------------------------------------------------------ domain randomisation
def randomise_line(lp, draw: dict):
    """The line ``lp`` with the physics of one scenario draw (``scenarios.sample``)."""
    return lp.replace(
        diameter=lp.diameter * draw["diameter_scale"],
        cp_scale=lp.cp_scale * draw["cp_scale"],
        efficiency_above_curie=lp.efficiency_above_curie * draw["efficiency_scale"],
        emissivity=draw["emissivity"],
        ambient_temperature=draw["ambient_temperature"],
    )


class DomainRandomization(Wrapper):
    """Each episode's line physics drawn from ``params.scenario`` (the same draw the core takes its
    initial bar from), and the converter drift of the fixed zones the line file marks ``power_drift``."""

    def reset(self, key, params):
        k_draw, _ = jax.random.split(key)
        draw = scn.sample(k_draw, params.scenario)
        obs, state = self.env.reset(key, params.replace(line=randomise_line(params.line, draw)))
        drift = jnp.asarray(self.config.plant.power_drift)
        scale = jnp.where(drift, draw["upstream_power_scale"], 1.0).astype(state.upstream_scale.dtype)
        return obs, state.replace(upstream_scale=scale)


# ----------------------------------------------------------------------------------------- shield
def hot_zones(position, temperature, valid, zone_lo, zone_hi, limit):
    """(n_zones,) True for each zone ``[zone_lo, zone_hi]`` (m) holding a valid measurement point at or
    above ``limit`` (C).  Points: segment centres in the twin, pyrometer positions on the line."""
    hot = (temperature >= limit) & valid
    inside = (position[None, :] >= zone_lo[:, None]) & (position[None, :] <= zone_hi[:, None])
    return jnp.any(inside & hot[None, :], axis=1)


def controlled_zone_bounds(env, lp):
    """Start of the first coil and end of the last coil of each controlled zone (m)."""
    cpz = env.config.line.coils_per_zone
    lo = env.controlled_power(lp.coil_start[::cpz])
    hi = env.controlled_power(lp.coil_end[cpz - 1::cpz])
    return lo, hi


class Shield(Wrapper):
    """Cuts a controlled zone's power while an element inside the zone is within ``params.shield_margin``
    of the maximum temperature (``EnvConfig.shield``: "auto" is on for bars longer than 10 m).  Reports
    ``info["shield_active"]`` per controlled zone; ``info["power_fault"]`` still judges the action asked for."""

    def active(self, lp):
        mode = self.config.shield
        if mode == "on":
            return jnp.asarray(True)
        if mode == "off":
            return jnp.asarray(False)
        return lp.bar_length > 10.0

    def zones_to_cut(self, state, params):
        """(n_controlled,) True where the shield cuts the zone in the coming control period."""
        lp, ls = state.params, state.line
        lo, hi = controlled_zone_bounds(self, lp)
        centres = self.line.segment_centres(lp, ls.tail)[0]
        hot = hot_zones(centres, self.line.temperature(lp, ls)[0], ~ls.sheared[0], lo, hi,
                        self.spec.max_temperature - params.shield_margin)
        return self.active(lp) & hot

    def step(self, key, state, action, params):
        if self.config.shield == "off":
            obs, state, reward, term, trunc, info = self.env.step(key, state, action, params)
            return obs, state, reward, term, trunc, dict(info, shield_active=jnp.zeros(self.num_actions, bool))
        cut = self.zones_to_cut(state, params)
        safe = jnp.where(cut, -1.0, jnp.asarray(action, jnp.float32))  # -1 is exactly 0 W
        obs, state, reward, term, trunc, info = self.env.step(key, state, safe, params)
        return obs, state, reward, term, trunc, dict(info, shield_active=cut, power_fault=self.action_fault(action))


# --------------------------------------------------------------------------------- safety filter
def worst_case_line(lp, nominal, uncertainty: scn.Uncertainty):
    """``lp`` (this episode's line: its movement, hold and layout) with the physics at the hottest corner of
    ``uncertainty`` around ``nominal``: the thinnest bar (least mass per watt), the lowest specific heat,
    the highest coil efficiency, the lowest emissivity and the warmest air.  While a coil heats an element
    each of these makes it hotter, so the twin's prediction with them bounds the true temperatures from above
    whenever the true physics lies inside the ranges."""
    u = uncertainty
    return lp.replace(
        diameter=nominal.diameter * u.diameter_scale[..., 0],
        cp_scale=nominal.cp_scale * u.cp_scale[..., 0],
        efficiency_above_curie=nominal.efficiency_above_curie * u.efficiency_scale[..., 1],
        emissivity=u.emissivity[..., 0],
        ambient_temperature=u.ambient_temperature[..., 1],
    )


def predicted_peaks(line, lp, line_state, temperature, zone_power):
    """Each element's highest temperature (C) over the coming control period, predicted by the twin ``line``
    with the parameters ``lp`` from the temperatures ``temperature`` ((n_bars, n_segments), C: the measured or
    estimated ones) at the zone powers ``zone_power`` (W); and the bars' tails at its end (m).  Only
    ``line_state``'s positions, modes and clocks are used: the heat content is ``temperature`` under ``lp``
    (with rings: ``line_state``'s ring enthalpies, expressed under ``lp``'s specific heat)."""
    if line.config.n_radial > 1:
        # Rings: one temperature per segment cannot give the core, so the state's own rings, whose enthalpy the
        # caller has expressed under ``lp``'s specific heat (:func:`rings_under`), the hottest ring as the start
        # of the peak.
        start = line_state.replace(max_temperature=jnp.max(line.ring_temperature(lp, line_state), axis=-1))
    else:
        start = line_state.replace(enthalpy=enthalpy(temperature, lp.cp_scale), max_temperature=temperature)
    end, _ = line.step(lp, start, zone_power)
    return end.max_temperature, end.tail


def rings_under(line_state, cp_scale, cp_scale_model):
    """``line_state`` with its ring enthalpies (J/kg, taken under the specific heat ``cp_scale``: the twin's own)
    re-expressed under ``cp_scale_model`` (the prediction's): the same ring temperatures.  The prediction then
    starts where the bar is; read under a lower specific heat the same enthalpy is a hotter bar (at 1050 C
    about 50 K hotter for 5 % less), and the filter cut zones whose hottest ring was 45 K below the limit."""
    # The enthalpy tables scale with the specific heat (h = cp_scale h_ref(T)), so the same temperatures under
    # another scale are the enthalpies times the ratio: no look-up, and no round trip through two tables.
    ratio = jnp.asarray(cp_scale_model, line_state.enthalpy.dtype) / jnp.asarray(cp_scale, line_state.enthalpy.dtype)
    return line_state.replace(enthalpy=line_state.enthalpy * ratio)


def zone_reach(line, lp, tail_start, tail_end, sheared, zone_lo, zone_hi):
    """(n_controlled, n_bars, n_segments) True where a live element can be under a controlled zone's coils
    ``[zone_lo, zone_hi]`` (m) during the period: its extent over the movement from ``tail_start`` to
    ``tail_end``, padded by the largest travel of one period (a warm-hold stroke may turn inside it)."""
    dx = line.segment_length(lp)
    pad = jnp.maximum(lp.line_speed, lp.hold_speed) * lp.control_period
    c0, c1 = line.segment_centres(lp, tail_start), line.segment_centres(lp, tail_end)
    near = jnp.minimum(c0, c1) - 0.5 * dx - pad
    far = jnp.maximum(c0, c1) + 0.5 * dx + pad
    lo, hi = zone_lo[:, None, None], zone_hi[:, None, None]
    return (far[None] >= lo) & (near[None] <= hi) & ~sheared[None]


def safe_zone_power(line, lp_worst, line_state, temperature, zone_power, controlled: tuple, zone_lo, zone_hi,
                    limit, iterations: int = 1, aim: float = 0.1):
    """The predictive safety filter as a pure function (jit- and vmap-able).

    ``zone_power`` (n_zones,) W is what is about to be applied; ``controlled`` (static) the indices of the
    zones that may be reduced, ``zone_lo``/``zone_hi`` (n_controlled,) m their coil spans.  The twin ``line``
    with ``lp_worst`` (:func:`worst_case_line`) predicts the coming period from ``temperature``; an element
    under a controlled zone whose predicted peak passes ``limit`` (C: one for every zone, or (n_controlled,), one
    per zone) flags the zone, and each flagged zone's power is scaled by the largest factor found that keeps its
    elements at or below its limit.  With rings the
    heat content is ``line_state``'s ring enthalpies, which must be expressed under ``lp_worst``'s specific heat
    (:func:`rings_under`; the env's filter does so).

    Why one period and 0 W as the fallback: less power never heats an element, and with its zone at 0 W an
    element only cools (no heat source; conduction cannot raise a maximum).  So an action is safe if its
    period is predicted safe, because the filter can then hold every later period safe with 0 W: looking
    further ahead under the fallback finds nothing new in the controlled zones, and an action whose period is
    unsafe has no safe continuation.  The search: two predictions (the request, and 0 W in the flagged
    zones) bracket every element's peak; ``iterations`` steps each try, per zone, the lowest crossing of
    ``limit - aim`` among its elements on the lines through their bracketing peaks, and narrow the bracket.  A zone still too hot at the last step, or already too hot at 0 W, gets 0 W (the old shield's
    cut): the result holds every element the prediction sees at or below ``limit`` whatever the search did.

    Returns ``(zone_power_safe, scale, flagged)``: the powers to apply (W), each controlled zone's factor
    on its request (1 where untouched) and the zones the filter reduced.  Costs ``2 + iterations`` predicted
    periods (one twin step each) where :func:`peak_bound` says an element under a zone it checks could pass
    ``limit``, nothing more than that bound elsewhere (under vmap: for a batch in which no env needs them).
    """
    ops, static, c0 = _filter_inputs(line, lp_worst, line_state, temperature, zone_power, controlled, zone_lo,
                                     zone_hi, limit, iterations, aim)
    idx = jnp.asarray(controlled)
    requested = zone_power[idx]
    # The predictions only where a bound without the twin says an element could pass the limit; where skipped
    # they would have flagged nothing (factors 1).  Batched, a batch in which no env needs them skips them
    # (:func:`_only_where_needed`); the program holds one predicted step.
    if _has_peak_bound(line):
        rounds = lambda ops, c: _filter_rounds(static, ops, c, 0, static["n_rounds"])  # noqa: E731
        c = _only_where_needed(rounds, _may_pass_limit(line, ops), ops, c0)
    else:
        # No bound without the twin (rings, axial conduction: heat paths :func:`peak_bound` leaves out): the
        # request's own prediction (round 0) is the check, for every env, and the search (rounds 1 on) runs only
        # where it flagged a zone; where nothing is flagged the later rounds change nothing (factors 1), so the
        # result is the same as all rounds run.  Two predicted steps in the program, but at the env's step one
        # prediction instead of three where no env of the batch is flagged (bench/NOTES.md, "The radial model").
        c = _filter_rounds(static, ops, c0, 0, 1)
        search = lambda ops, c: _filter_rounds(static, ops, c, 1, static["n_rounds"])  # noqa: E731
        c = _only_where_needed(search, jnp.any(c["flagged"]), ops, c)
    flagged, scale = c["flagged"], c["scale"]
    # Unflagged zones keep their request exactly (no rounding through the scale).
    safe = jnp.where(flagged, requested * scale, requested)
    return zone_power.at[idx].set(safe), scale, flagged


def _filter_inputs(line, lp_worst, line_state, temperature, zone_power, controlled, zone_lo, zone_hi, limit,
                   iterations: int = 1, aim: float = 0.1):
    """:func:`safe_zone_power`'s arguments as the arrays its rounds read (``ops``) and the rest (``static``),
    and the rounds' loop state before round 0 (nothing flagged, every factor 1)."""
    static = dict(line=line, controlled=tuple(controlled), n_rounds=2 + iterations, aim=aim)
    n, shape = len(static["controlled"]), temperature.shape
    # One limit per filtered zone (a scalar: the same for every zone).
    limit = jnp.broadcast_to(jnp.asarray(limit, temperature.dtype), (n,))
    ops = dict(lp=lp_worst, line_state=line_state, temperature=temperature, zone_power=zone_power,
               zone_lo=zone_lo, zone_hi=zone_hi, limit=limit)
    ones, no = jnp.ones(n, zone_power.dtype), jnp.zeros(n, bool)
    c0 = dict(peak_hi=jnp.zeros(shape, temperature.dtype), peak_lo=jnp.zeros(shape, temperature.dtype),
              reach=jnp.zeros((n,) + shape, bool), flagged=no, off=ones, searchable=no,
              lo=jnp.zeros(n, zone_power.dtype), hi=ones, scale=ones)
    return ops, static, c0


def _filter_rounds(static: dict, ops: dict, c: dict, first_round: int, stop_round: int) -> dict:
    """Rounds ``first_round`` to ``stop_round - 1`` of :func:`safe_zone_power`'s predictions, on its loop state
    ``c``: one loop over a single twin step, each round's power chosen from what the earlier rounds found
    (round 0 the request, round 1 the flagged zones at 0 W, then the search's trials).  One step in the
    program instead of one per round (the env's compile is a third shorter); ``ops`` holds every array the
    rounds read (passed, not closed over: :func:`_only_where_needed` batches them by its own rule), ``static``
    the rest."""
    line, n_rounds, aim = static["line"], static["n_rounds"], static["aim"]
    idx = jnp.asarray(static["controlled"])
    zone_power, limit = ops["zone_power"], ops["limit"]
    line_state = ops["line_state"]
    requested = zone_power[idx]
    ones = jnp.ones_like(requested)

    def predict(scale):
        """Each element's predicted peak (C), and where each controlled zone can reach during the period."""
        peak, tail_end = predicted_peaks(line, ops["lp"], line_state, ops["temperature"],
                                         zone_power.at[idx].set(requested * scale))
        reach = zone_reach(line, ops["lp"], line_state.tail, tail_end, line_state.sheared, ops["zone_lo"],
                           ops["zone_hi"])
        return peak, reach

    def excess(peak, reach):
        """(n_controlled,) K: the hottest predicted element under each controlled zone, above its ``limit``."""
        return jnp.max(jnp.where(reach, peak[None] - per_zone(limit), -jnp.inf), axis=(1, 2))

    def per_zone(x):
        return x[:, None, None]

    target = limit - aim

    def trial_scale(c):
        # Each element's crossing of ``target`` on the line through its peaks at its zone's lo and hi (the
        # heat an element takes in over one period is nearly linear in its zone's power), and each zone's
        # trial the lowest crossing among its elements.  Per element, not on the zone's hottest element: which
        # element is hottest changes with the power (a cooling one at 0 W, a heated one at full power).
        rise = c["peak_hi"][None] - c["peak_lo"][None]
        frac = jnp.where(c["peak_hi"][None] > per_zone(target),
                         jnp.clip((per_zone(target) - c["peak_lo"][None]) / jnp.maximum(rise, 1e-6), 0.0, 1.0), 1.0)
        cross = per_zone(c["lo"]) + per_zone(c["hi"] - c["lo"]) * frac
        s_try = jnp.min(jnp.where(c["reach"], cross, per_zone(c["hi"])), axis=(1, 2))
        return jnp.where(c["searchable"], s_try, c["off"])

    def round_(i, c):
        first, second, last = i == 0, i == 1, i == n_rounds - 1
        trial = trial_scale(c)
        scale_i = jnp.where(first, ones, jnp.where(second, c["off"], trial))
        peak, reach_i = predict(scale_i)
        over = excess(peak, reach_i)
        ok = over <= 0
        # Round 0: the request's peaks bound every element from above; the zones too hot are flagged.
        flagged = jnp.where(first, over > 0, c["flagged"])
        off = jnp.where(flagged, 0.0, 1.0)
        # Round 1: 0 W in the flagged zones bounds them from below; a zone too hot even then is not searched.
        searchable = jnp.where(second, flagged & ok & (requested > 0), c["searchable"])
        reach = jnp.where(first, reach_i, jnp.where(second, c["reach"] | reach_i, c["reach"]))
        # Later rounds: the trial narrows each zone's bracket; the last round's trial is kept where it is safe.
        search = i >= 2
        good = jnp.any(reach_i & per_zone(searchable & ok), axis=0)
        bad = jnp.any(reach_i & per_zone(searchable & ~ok), axis=0)
        peak_hi = jnp.where(first, peak, jnp.where(search & bad, peak, c["peak_hi"]))
        peak_lo = jnp.where(second, peak, jnp.where(search & good & ~bad, peak, c["peak_lo"]))
        lo = jnp.where(search & searchable & ok, trial, c["lo"])
        hi = jnp.where(search & searchable & ~ok, trial, c["hi"])
        scale = jnp.where(last & search, jnp.where(searchable & ok, trial, off), off)
        return dict(peak_hi=peak_hi, peak_lo=peak_lo, reach=reach, flagged=flagged, off=off,
                    searchable=searchable, lo=lo, hi=hi, scale=scale)

    return jax.lax.fori_loop(first_round, stop_round, round_, c)


def peak_bound(line, ops: dict):
    """Each element's highest temperature over the period (C) bounded without the twin, and where each checked
    zone can reach over the movement of one period either way.  Not for rings or axial conduction (heat paths
    the bound leaves out).

    An element's heat balance is its own in 1-D: its enthalpy gains at most the largest coil power per metre
    among the zones that can reach it (a segment lies under at most its length of coil) times the coupling
    efficiency, and loses at least its least loss of the period.  Three passes, each from what the last found:

    1. ``hot``: every watt at the higher of the two efficiencies and no loss, an upper bound on every
       temperature the element takes in the period;
    2. ``cold``: no gain and the loss at ``hot`` (losses rise with the temperature; the higher of the two
       emissivities), a lower bound on them;
    3. the bound: the efficiency the element can have at or above ``cold`` (above the Curie point only the
       zone's own, 0.25-0.44 on the default line against 0.9 below it) and the loss at ``cold`` subtracted (the
       lower emissivity), since every sub-step's loss is taken at a temperature at or above it.

    An element below the air is started at the air's temperature (the air warms it by less than 0.01 K in a
    period).  Passes 2-3 make the bound 2-3 times tighter where it matters, a piece above the Curie point near
    the limit: a trained DRL_n policy's env-steps that need the check 1.5 % -> 0.07 % (bench/NOTES.md)."""
    lp, ls = ops["lp"], ops["line_state"]
    n_zones, cpz = line.config.n_zones, line.config.coils_per_zone
    start, end = lp.coil_start.reshape(n_zones, cpz), lp.coil_end.reshape(n_zones, cpz)
    period, mass, air = lp.control_period, lp.mass_per_metre, lp.ambient_temperature
    per_metre = (ops["zone_power"] / jnp.sum(end - start, axis=-1))[:, None, None]  # (n_zones, 1, 1) W/m
    pad = jnp.maximum(lp.line_speed, lp.hold_speed) * period
    heated = zone_reach(line, lp, ls.tail - pad, ls.tail + pad, ls.sheared, start[:, 0], end[:, -1])
    t0 = jnp.maximum(ops["temperature"], air)
    h0 = enthalpy(t0, lp.cp_scale)
    perimeter = jnp.pi * lp.diameter

    def loss(t, eps):  # W/m at the temperature t (C), at or above the air (0 at the air)
        return perimeter * (convective_loss(t, air, 1.0, lp.convection_coefficient, lp.convection_exponent)
                            + radiative_loss(t, air, 1.0, eps))

    def most_absorbed(efficiency):  # W/m: the largest coupled power among the zones that can reach the element
        return jnp.max(jnp.where(heated, per_metre * efficiency, 0.0), axis=0)

    above = lp.efficiency_above_curie[:, None, None]
    hot = temperature_of(h0 + most_absorbed(jnp.maximum(lp.efficiency_below_curie, above)) * period / mass,
                         lp.cp_scale)
    lost = loss(hot, jnp.maximum(lp.emissivity, lp.liner_emissivity))
    cold = temperature_of(h0 - lost * period / mass, lp.cp_scale)
    # The efficiency at the coldest the element can be (the logistic weight rises with the temperature; sharp:
    # above the Curie point exactly), and the zone's own above it: the higher of the two in the period.
    w = jnp.where(lp.curie_width > 0, above_curie_weight(cold, lp.curie_temperature, lp.curie_width),
                  (cold >= lp.curie_temperature).astype(cold.dtype))
    efficiency = jnp.maximum(above, lp.efficiency_below_curie + (above - lp.efficiency_below_curie) * w[None])
    least = loss(jnp.maximum(cold, air), jnp.minimum(lp.emissivity, lp.liner_emissivity))
    net = jnp.maximum(most_absorbed(efficiency) - least, 0.0)
    bound = temperature_of(h0 + net * period / mass, lp.cp_scale)
    checked = zone_reach(line, lp, ls.tail - pad, ls.tail + pad, ls.sheared, ops["zone_lo"], ops["zone_hi"])
    return bound, checked


def _has_peak_bound(line) -> bool:
    """Whether :func:`peak_bound` holds for ``line``: not with rings or axial conduction (heat paths it leaves
    out)."""
    return line.config.n_radial == 1 and not line.config.axial_conduction


def _may_pass_limit(line, ops: dict, slack: float = 0.05):
    """False where :func:`safe_zone_power`'s check cannot flag a zone: no element under a checked zone has a
    :func:`peak_bound` above ``limit - slack``.  Always True without a bound (:func:`_has_peak_bound`)."""
    if not _has_peak_bound(line):
        return jnp.asarray(True)
    bound, checked = peak_bound(line, ops)
    return jnp.any(checked & (bound[None] > ops["limit"][:, None, None] - slack))


#: A batch of at least ``FILTER_FEW_FROM`` envs in which at most ``FILTER_FEW`` need the filter's predictions
#: runs them on those envs alone, gathered (in training from a trained DRL_n policy at 2048 envs: none in 60-78 %
#: of the steps, at most 11 in any; bench/NOTES.md).  Smaller batches (the tests, the evaluation's few episodes)
#: keep the one ``cond`` and compile no second copy of the predictions.
FILTER_FEW = 16
FILTER_FEW_FROM = 256


def _only_where_needed(f, needed, ops: dict, c: dict):
    """``f(ops, c)`` where ``needed``, ``c`` elsewhere: the caller's ``f`` gives ``c`` back (in what is read
    after it) wherever it is not needed, so per env this is ``f`` itself, skipped.  One env (the edge
    controller): a ``lax.cond``.  Batched (the trainer's and the evaluation's vmap over environments, seeds
    and configurations) a vmapped ``cond`` would run ``f`` for every env at every step, so a rule for the
    whole batch skips it in one ``cond`` when no env of the batch needs it; in a batch of at least
    :data:`FILTER_FEW_FROM` envs of which at most :data:`FILTER_FEW` need it, ``f`` runs on those alone,
    gathered, and its results are scattered back (the rest of the batch as skipped).  Nested vmaps are merged
    into one batch first.  Reverse mode (fine-tuning through the twin) differentiates the plain per-env form:
    ``custom_vmap`` has no reverse-mode rule."""

    def keep(ops, c):
        return c

    def plain(needed, ops, c):
        return jax.tree.map(lambda a, b: jnp.where(needed, a, b), f(ops, c), c)

    def broadcast(n, batched, tree):
        return jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(a, (n,) + jnp.shape(a)), tree, tuple(batched))

    def all_batched(tree):
        return jax.tree.map(lambda _: True, tree)

    @jax.custom_batching.custom_vmap
    def on_batch(needed_b, ops_b, c_b):
        """A batch of envs stacked on a leading axis: one decision for all of them."""
        b = needed_b.shape[0]
        full = lambda o, c: jax.vmap(plain)(needed_b, o, c)  # noqa: E731
        if b < FILTER_FEW_FROM:
            return jax.lax.cond(jnp.any(needed_b), full, lambda o, c: c, ops_b, c_b)

        def few(o, c):
            (idx,) = jnp.nonzero(needed_b, size=FILTER_FEW, fill_value=b)
            take = jnp.minimum(idx, b - 1)
            o_k, c_k = jax.tree.map(lambda a: a[take], (o, c))
            out_k = jax.vmap(plain)(needed_b[take] & (idx < b), o_k, c_k)
            return jax.tree.map(lambda a, v: a.at[idx].set(v, mode="drop"), c, out_k)

        count = jnp.sum(needed_b)
        branch = jnp.where(count == 0, 0, jnp.where(count <= FILTER_FEW, 1, 2))
        return jax.lax.switch(branch, [lambda o, c: c, few, full], ops_b, c_b)

    @on_batch.def_vmap
    def _merge_outer(n, batched, needed_b, ops_b, c_b):
        # An outer vmap (seeds, configurations) over a batch of envs: one batch of n x m envs.
        tree = broadcast(n, batched, (needed_b, ops_b, c_b))
        m = tree[0].shape[1]
        out = on_batch(*jax.tree.map(lambda a: a.reshape((n * m,) + a.shape[2:]), tree))
        return jax.tree.map(lambda a: a.reshape((n, m) + a.shape[1:]), out), all_batched(out)

    @jax.custom_batching.custom_vmap
    def per_env(needed, ops, c):
        return jax.lax.cond(needed, f, keep, ops, c)

    @per_env.def_vmap
    def _batched(n, batched, needed_b, ops_b, c_b):
        out = on_batch(*broadcast(n, batched, (needed_b, ops_b, c_b)))
        return out, all_batched(out)

    @jax.custom_vjp
    def differentiable(needed, ops, c):
        return per_env(needed, ops, c)

    def backward(res, g):
        needed, ops, c = res
        d_ops, d_c = jax.vjp(lambda ops, c: plain(needed, ops, c), ops, c)[1](g)
        return np.zeros(np.shape(needed), jax.dtypes.float0), d_ops, d_c

    differentiable.defvjp(lambda needed, ops, c: (per_env(needed, ops, c), (needed, ops, c)), backward)
    return differentiable(jnp.asarray(needed, bool), ops, c)


def _filter_zone_powers(env, params, state, controlled_power, uncertainty, with_fixed: bool = False,
                        fixed_only: bool = False):
    """The filter on the state ``state`` (an :class:`~jaxforge.env.heating.EnvState`) and the controlled zones'
    requested powers (W): ``(safe controlled powers W, flagged)``.  ``with_fixed`` (static): the fixed zones are
    filtered in the same predictions (the line's interlock: in continuous production, where a warm-hold stroke
    takes pieces that have passed a fixed zone back under it, and with ``EnvConfig.safety_zones = "all"``); then
    also ``(fixed zones' factors, their flags)``.  ``fixed_only`` (static): only the fixed zones may be reduced,
    the controlled zones kept at ``controlled_power`` in the prediction; returns ``(fixed zones' factors, their
    flags)`` (:func:`fixed_zone_interlock`).  The controlled zones' elements are held at most
    ``params.window_margin`` above the required window's top as well (every mode, on the twin's state and on the
    bar tracker's; ``inf``: the limit alone), the fixed zones at the limit alone."""
    lp, ls = state.params, state.line
    u = params.safety_uncertainty if uncertainty is None else uncertainty
    lp_worst = worst_case_line(lp, params.line, u)
    drift = jnp.asarray(env.config.plant.power_drift)
    worst_drift = jnp.where(drift, u.upstream_power_scale[..., 1], 1.0).astype(jnp.float32)
    unscaled = state.replace(upstream_scale=worst_drift)
    if (with_fixed or fixed_only) and state.production is not None:
        unscaled = unscaled.replace(production=state.production.replace(
            fixed_scale=jnp.ones_like(state.production.fixed_scale)))
    zone_power = env.zone_powers(unscaled, params, controlled_power)
    limit = env.spec.max_temperature - params.safety_margin
    if with_fixed or fixed_only:
        zones = tuple(env.config.fixed) if fixed_only else tuple(range(env.config.plant.n_zones))
        cpz = env.config.line.coils_per_zone
        lo, hi = params.line.coil_start[::cpz], params.line.coil_end[cpz - 1::cpz]
        lo, hi = lo[np.asarray(zones, int)], hi[np.asarray(zones, int)]
    else:
        zones = env.config.controlled
        lo, hi = controlled_zone_bounds(env, params.line)
    if not fixed_only:
        # A piece heated past the window's top plus the margin under a controlled zone leaves the shear above the
        # window (docs/production.md, "The window's top under the controlled zones"; a single bar after a warm
        # hold the same: docs/training.md, "The window's top in every mode").
        ctrl = np.isin(np.asarray(zones, int), np.asarray(env.config.controlled, int))
        limit = jnp.where(jnp.asarray(ctrl), jnp.minimum(limit, env.spec.required_high + params.window_margin), limit)
    temperature = env.line.temperature(lp, ls)
    if env.line.config.n_radial > 1:
        ls = rings_under(ls, lp.cp_scale, lp_worst.cp_scale)
    safe_power, scale, flagged = safe_zone_power(
        env.line, lp_worst, ls, temperature, zone_power, zones, lo, hi, limit, env.config.safety_iterations)
    if fixed_only:
        return scale, flagged
    if not with_fixed:
        return env.controlled_power(safe_power), flagged
    fixed = np.asarray(env.config.fixed, int)
    ctrl = np.asarray(env.config.controlled, int)
    return env.controlled_power(safe_power), flagged[ctrl], scale[fixed], flagged[fixed]


def fixed_zone_interlock(env, params, state, controlled_power, uncertainty=None):
    """The line's interlock on its fixed zones alone: ``(factors, reduced)``, each (n_fixed,), the factor on each
    fixed zone's power this period that keeps every element under it at or below the filter's limit (the same
    prediction as the filter's, at the worst corner of ``uncertainty``) with the controlled zones at
    ``controlled_power`` (W) as they are.  What the twin PLC applies in continuous production, where the
    controller's setpoints reach the line as written and a warm-hold stroke takes pieces that have passed a
    fixed zone back under it (docs/production.md)."""
    if not env.config.fixed:
        return jnp.ones(0, jnp.float32), jnp.zeros(0, bool)
    return _filter_zone_powers(env, params, state, jnp.asarray(controlled_power, jnp.float32), uncertainty,
                               fixed_only=True)


def safe_action(env, state, action, params, uncertainty=None):
    """The env's filter on one action: ``(action_safe, flagged, power_cut_w)``.  The prediction starts from
    the twin's own temperatures (the truth in simulation) at the hottest corner of ``uncertainty`` (default
    ``params.safety_uncertainty``) around the nominal line ``params.line``, the fixed zones at their powers
    with the largest converter drift of the ranges.  Unflagged zones keep the action as asked (clipped)."""
    requested, _ = env.action_to_power(action, params)
    safe_ctrl, flagged = _filter_zone_powers(env, params, state, requested, uncertainty)
    a = jnp.clip(jnp.where(jnp.isnan(jnp.asarray(action, jnp.float32)), -1.0, action), -1.0, 1.0)
    action_safe = jnp.where(flagged, env.power_to_action(safe_ctrl, params), a)
    return action_safe, flagged, jnp.where(flagged, requested - safe_ctrl, 0.0)


def safe_setpoints(env, params, power, temperature, present, tail, time_s, in_hold, hold_time, uncertainty=None):
    """The filter on what a real line gives the edge controller (pure, jit-able): the controlled zones'
    powers ``power`` (W) about to be written, the segment temperatures ``temperature`` (C; the estimator's
    mean, or mean + k std for a margin on the estimate; on a radial twin every ring of every segment,
    (n_segments, n_radial) core first, the estimator's ``ring_temperature``) and whether each segment is on
    the line (``present``), the bar's tail (m), the time since it entered (s), the warm-hold flag and the time
    into the hold (s).  ``uncertainty``: the calibration's or the estimator's physics ranges
    (:class:`~jaxforge.env.scenarios.Uncertainty`; default ``params.safety_uncertainty``, the training
    scenario's).  The period is predicted with the line's own movement: line speed, or the warm-hold pattern
    from ``hold_time`` (no automatic hold: the line reports it).  Returns ``(safe powers W, flagged zones)``."""
    n_radial = env.line.config.n_radial
    temperature = jnp.asarray(temperature, jnp.float32)
    want = (env.line.config.n_segments, n_radial) if n_radial > 1 else (env.line.config.n_segments,)
    if temperature.shape != want:
        # A radial line's surface alone is no bound: the hottest ring lies under it (12-34 K above it after a
        # finishing coil), so one temperature per segment is refused there.
        raise ValueError(f"safe_setpoints: temperature must have shape {want} (" + (
            "every ring of every segment, core first: the estimator's ring_temperature; LineConfig.n_radial = "
            f"{n_radial}" if n_radial > 1 else "one per segment") + f"), got {temperature.shape}")
    lp = params.line.replace(hold_start=jnp.asarray(jnp.inf, params.line.hold_start.dtype))
    if n_radial > 1:
        ls = env.line.initial_state(lp, ring_temperature_c=temperature[None])
    else:
        ls = env.line.initial_state(lp, temperature_c=temperature[None])
    in_hold = jnp.asarray(in_hold, bool)
    ls = ls.replace(tail=jnp.reshape(jnp.asarray(tail, ls.tail.dtype), ls.tail.shape),
                    sheared=~jnp.asarray(present, bool)[None], time=jnp.asarray(time_s, ls.time.dtype),
                    mode=jnp.where(in_hold, WARM_HOLD, NORMAL).astype(ls.mode.dtype),
                    mode_time=jnp.where(in_hold, hold_time, 0.0).astype(ls.mode_time.dtype), hold_done=in_hold)
    state = EnvState(line=ls, params=lp, upstream_scale=jnp.ones(len(env.config.fixed), jnp.float32),
                     step=jnp.asarray(0, jnp.int32), extras={})
    return _filter_zone_powers(env, params, state, jnp.asarray(power, jnp.float32), uncertainty)


def tracked_safe_power(env, params, tp: TrackerParams, tracker_state: TrackerState, controlled_power,
                       uncertainty=None):
    """The filter on the controlled zones from the tracker's bound (pure): ``(safe controlled powers W,
    flagged)``.  What the edge controller runs on a production line, and the env's filter with
    ``EnvConfig.safety_state = "tracked"``.

    The prediction starts from ``tracker_state`` (every bar where the line put it, in its mode, at the tracker's
    temperatures; a piece the tracker holds no bound for, one that was in the heater when it started and that no
    reading has set since, at the limit) at the hottest corner of
    ``uncertainty`` (default ``params.safety_uncertainty``) around the controller's twin (``params.estimator.line``),
    the fixed zones at their powers with the largest converter drift.  Nobody knows whether the line will stop (or
    restart) inside the coming period, so the period is predicted as it goes on (held at the limit minus
    ``params.safety_margin``, and at most ``params.window_margin`` above the required window's top: a piece hotter
    under a controlled zone leaves the shear above the window) and with the stop (restart) at each of its sub-steps
    (held at the limit), and each zone
    gets the least of the safe powers: less power never heats anything, so that is safe whichever happens."""
    n_sub = env.line.config.n_substeps
    lp = tp.line
    ls = tracker_state.line.replace(time=jnp.zeros_like(tracker_state.line.time))
    dt = lp.control_period / n_sub
    limit = env.spec.max_temperature - params.safety_margin
    unbounded = ~tracker_state.bounded & ~ls.sheared & (env.line.segment_centres(lp, ls.tail) >= 0.0)
    ls = ls.replace(enthalpy=jnp.where(unbounded, jnp.maximum(ls.enthalpy, enthalpy(limit, lp.cp_scale)), ls.enthalpy))
    stopped = ls.mode != NORMAL
    event = jnp.concatenate([jnp.full((1,), jnp.inf), jnp.arange(n_sub) * dt])  # none, then at each sub-step
    # The period as it goes on is held at the limit minus the margin and at the window's top plus its margin; a stop
    # or restart nobody announced inside it at the limit itself (the next period's decision sees it; with the margin
    # there as well the pyrometer policy scrapped 2221 / 2519 pieces of 1000 held-out shifts instead of 1715 / 2034,
    # docs/production.md).
    event_h = jnp.isfinite(event)
    margin = jnp.where(event_h, 0.0, params.safety_margin)
    window = jnp.where(event_h, jnp.inf, params.window_margin)

    def hypothesis(at, margin_h, window_h):
        nominal = params.replace(line=params.estimator.line, safety_margin=margin_h, window_margin=window_h)
        lp_h = lp.replace(hold_start=jnp.where(stopped, jnp.inf, at).astype(lp.hold_start.dtype),
                          hold_duration=jnp.where(stopped, jnp.where(jnp.isfinite(at), ls.mode_time + at, lp.hold_duration),
                                                  lp.hold_duration).astype(lp.hold_duration.dtype),
                          hold_speed=jnp.where(tracker_state.still, 0.0, lp.hold_speed).astype(lp.hold_speed.dtype))
        state = EnvState(line=ls, params=lp_h, upstream_scale=jnp.ones(len(env.config.fixed), jnp.float32),
                         step=jnp.asarray(0, jnp.int32), extras={})
        return _filter_zone_powers(env, nominal, state, jnp.asarray(controlled_power, jnp.float32), uncertainty)

    safe, flagged = jax.vmap(hypothesis)(event, margin, window)
    return jnp.min(safe, axis=0), jnp.any(flagged, axis=0)


class SafetyFilter(Wrapper):
    """The predictive safety filter (``EnvConfig.safety_filter``, :func:`safe_zone_power`) in front of the
    env: reports ``info["filter_active"]`` (per controlled zone: the filter reduced it this period) and
    ``info["filter_power_cut"]`` (W taken off each zone's request); ``info["power_fault"]`` still judges the
    action asked for."""

    def step(self, key, state, action, params):
        n = self.num_actions
        if self.config.safety_state == "tracked":
            return self._step_tracked(key, state, action, params)
        if self.config.safety_filter == "off":
            obs, state, reward, term, trunc, info = self.env.step(key, state, action, params)
            return obs, state, reward, term, trunc, dict(info, filter_active=jnp.zeros(n, bool),
                                                         filter_power_cut=jnp.zeros(n, jnp.float32))
        production = getattr(self.unwrapped, "interlocks_fixed_zones", False)
        if self.config.safety_zones == "fixed":
            # The line's interlock alone, the controlled zones as asked: what the twin PLC runs under a controller
            # without a filter of its own (docs/production.md, "Deployed").
            requested, _ = self.action_to_power(action, params)
            fixed_scale, fixed_flag = fixed_zone_interlock(self, params, state, requested)
            a = jnp.clip(jnp.where(jnp.isnan(jnp.asarray(action, jnp.float32)), -1.0, action), -1.0, 1.0)
            obs, state, reward, term, trunc, info = self._step_fixed_scaled(key, state, a, params, fixed_scale,
                                                                           production)
            return obs, state, reward, term, trunc, dict(info, filter_active=jnp.zeros(n, bool),
                                                         filter_power_cut=jnp.zeros(n, jnp.float32),
                                                         interlock_active=fixed_flag,
                                                         power_fault=self.action_fault(action))
        if production or (self.config.safety_zones == "all" and self.config.fixed):
            # The line's interlock: the fixed zones in the same predictions.
            requested, _ = self.action_to_power(action, params)
            safe_ctrl, flagged, fixed_scale, fixed_flag = _filter_zone_powers(self, params, state, requested, None,
                                                                              with_fixed=True)
            a = jnp.clip(jnp.where(jnp.isnan(jnp.asarray(action, jnp.float32)), -1.0, action), -1.0, 1.0)
            safe = jnp.where(flagged, self.power_to_action(safe_ctrl, params), a)
            cut = jnp.where(flagged, requested - safe_ctrl, 0.0)
            obs, state, reward, term, trunc, info = self._step_fixed_scaled(key, state, safe, params, fixed_scale,
                                                                           production)
            return obs, state, reward, term, trunc, dict(info, filter_active=flagged, filter_power_cut=cut,
                                                         interlock_active=fixed_flag,
                                                         power_fault=self.action_fault(action))
        safe, flagged, cut = safe_action(self, state, action, params)
        obs, state, reward, term, trunc, info = self.env.step(key, state, safe, params)
        return obs, state, reward, term, trunc, dict(info, filter_active=flagged, filter_power_cut=cut,
                                                     power_fault=self.action_fault(action))

    def _step_tracked(self, key, state, action, params):
        """Continuous production as deployed: the edge's filter on the controlled zones from its tracker's bound
        (the core's, updated in its step with what the line reports), the line's interlock on the fixed zones from
        the twin's state (the PLC's)."""
        requested, _ = self.action_to_power(action, params)
        safe_ctrl, flagged = tracked_safe_power(self, params, self.tracker_params(params), state.extras["tracker"],
                                                requested)
        fixed_scale, fixed_flag = fixed_zone_interlock(self, params, state, safe_ctrl)
        a = jnp.clip(jnp.where(jnp.isnan(jnp.asarray(action, jnp.float32)), -1.0, action), -1.0, 1.0)
        safe = jnp.where(flagged, self.power_to_action(safe_ctrl, params), a)
        obs, state, reward, term, trunc, info = self._step_fixed_scaled(key, state, safe, params, fixed_scale, True)
        return obs, state, reward, term, trunc, dict(
            info, filter_active=flagged, filter_power_cut=jnp.where(flagged, requested - safe_ctrl, 0.0),
            interlock_active=fixed_flag, power_fault=self.action_fault(action))

    def _step_fixed_scaled(self, key, state, action, params, fixed_scale, production: bool):
        """The core's step with the fixed zones' powers times ``fixed_scale`` for this period: in continuous
        production through the state (the core applies it), for a single bar through the episode's converter
        factor for this step only."""
        if production:
            state = state.replace(production=state.production.replace(fixed_scale=fixed_scale))
            return self.env.step(key, state, action, params)
        drift = state.upstream_scale
        obs, state, reward, term, trunc, info = self.env.step(key, state.replace(upstream_scale=drift * fixed_scale),
                                                              action, params)
        return obs, state.replace(upstream_scale=drift), reward, term, trunc, info  # the episode's own drift again


# ------------------------------------------------------------------------------------- time limit
class TimeLimit(Wrapper):
    """Truncates an episode after ``params.max_steps`` control periods; ``info["done"]`` is its end."""

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        truncated = truncated | ((state.step >= params.max_steps) & ~terminated)
        return obs, state, reward, terminated, truncated, dict(info, done=terminated | truncated)


# -------------------------------------------------------------------------------- episode metrics
class EpisodeMetrics(Wrapper):
    """The running episode return and length in ``info["episode_return"]`` / ``info["episode_length"]``,
    and ``info["episode"]``: ``return``, ``length`` and every entry of ``env.episode_metrics(info)``, meant
    to be read where ``info["done"]``.  ``metric_names`` lists the keys of ``info["episode"]``."""

    KEY = "episode_return"

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        return obs, state.replace(extras=dict(state.extras, **{self.KEY: jnp.asarray(0.0, jnp.float32)}))

    @property
    def metric_names(self) -> tuple:
        return ("return", "length") + tuple(self._domain_names())

    def _domain_names(self):
        names = getattr(self.env, "episode_metric_names", None)
        return names if names is not None else ("desired", "required", "overheated")

    def step(self, key, state, action, params):
        ret = state.extras[self.KEY]
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        ret = ret + reward
        state = state.replace(extras=dict(state.extras, **{self.KEY: ret}))
        episode = {"return": ret, "length": state.step.astype(jnp.float32)}
        episode.update(self.env.episode_metrics(info))
        return obs, state, reward, terminated, truncated, dict(info, episode_return=ret, episode_length=state.step,
                                                               episode=episode)


# ------------------------------------------------------------------------------------- auto-reset
class AutoReset(Wrapper):
    """A fresh episode where one ended (``info["done"]``, from TimeLimit), in the same step;
    ``info["final_obs"]`` holds the observation before the reset, to bootstrap a truncation from.

    ``step(..., reset_to=(obs, state))``: the fresh episode to start where this one ends, drawn ahead
    by the trainer once per rollout (a reset for every env at every step is about a fifth of the step's
    work).  By default one is drawn from ``key`` at every step, as gymnax does.
    """

    supports_reset_to = True

    def step_env(self, key, state, action, params):
        """The wrapped env's step, without the reset."""
        return self.env.step(key, state, action, params)

    def step(self, key, state, action, params, reset_to=None):
        obs_final, stepped, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        done = info["done"]
        obs_reset, state_reset = self.env.reset(key, params) if reset_to is None else reset_to
        state_next = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_reset, stepped)
        obs = jnp.where(done, obs_reset, obs_final)
        return obs, state_next, reward, terminated, truncated, dict(info, final_obs=obs_final)


def wrap(core, randomise: bool = True, auto_reset: bool = True):
    """The standard stack around an MDP core: domain randomisation, safety filter, shield, time limit,
    episode metrics, and (``auto_reset``) the automatic reset.  Training uses it whole; an evaluation may call
    ``step_env`` for episodes without the reset."""
    env = DomainRandomization(core) if randomise else core
    env = EpisodeMetrics(TimeLimit(Shield(SafetyFilter(env))))
    return AutoReset(env) if auto_reset else env
