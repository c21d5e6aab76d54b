"""Fit the twin's physical parameters to what the line logged, by gradient through the replay.

The unknowns are the chosen ``LineParams`` entries (each inside bounds from physics, through a logistic
map so that the optimiser works unconstrained) and, per bar, its entry temperature profile (stock from the
yard is not at the line file's ambient temperature: an offset, a head-to-tail gradient and ``entry_modes - 2``
cosine modes along the bar, :func:`~jaxforge.calibrate.replay.entry_profile`, under a weak Gaussian prior of
``entry_prior_k``).  The loss is a Huber loss of the standardised residuals (pyrometer readings and exit
temperatures, each over its noise): a reading ``huber`` standard deviations off counts linearly, so a stuck
or scaled pyrometer does not pull the fit.

The optimiser (``method``) is Levenberg-Marquardt by default: Gauss-Newton steps on the Huber-reweighted
residuals, with the Jacobian in forward mode bar by bar (a bar's residuals depend only on the line's
parameters and its own entry profile, so each bar needs ``n_fit + entry_modes`` tangents, vmapped over bars and
over ``n_starts`` starting points in one compiled call), the normal equations assembled and solved on the
host in float64.  It converges in tens of iterations where L-BFGS (``method="lbfgs"``, ``optax.lbfgs``
from the same starts, vmapped, in chunks of ``chunk`` iterations) needs hundreds: the measurements are in
docs/digital-twin.md.  Progress is reported between compiled calls.

Uncertainty: Gauss-Newton around the best optimum.  With J the Jacobian of the standardised residuals
(forward mode, ``jax.jacfwd``) and W the Huber weights there, the covariance of all unknowns is
``s^2 (J^T W J + P)^-1``; ``P`` holds the entry prior and, for the physical parameters, the uniform prior
of their bounds as a Gaussian of the same variance (it only matters for a parameter the logs do not
determine), and ``s^2`` (the weighted residual variance per degree of freedom) rescales for noise that
is not what was assumed.  Readings of one bar are not independent (they share its unmodelled entry profile),
so the cluster-robust (sandwich) covariance with the bars as units is computed too, and each standard
deviation is the larger of the two.  The per-bar unknowns are marginalised out of the physical parameters'
block.

On a radial line (``heat_transfer.radial_rings > 1``) the same fit runs on the ring twin: the pyrometers and the
exit temperatures are the surface ring (``HeatingLine.temperature``, ``exit_temperature``), each bar's entry
profile is every ring of its segment (the stock comes through-soaked from the yard), and the Jacobian is taken in
forward mode through the ring solve as in 1-D.  ``axial_conductivity`` is refused there (:func:`refuse_on_rings`).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxforge.batching import batched_with
from jaxforge.calibrate.replay import Replays, replay, replay_bar
from jaxforge.twin import HeatingLine, LineParams, line_config, line_params

#: Names a user may give to ``--fit``, and the ``LineParams`` field each means.
ALIASES = {"k_hot": "efficiency_above_curie", "k_cold": "efficiency_below_curie",
           "emissivity_coil": "liner_emissivity", "emissivity_air": "emissivity"}

#: Bounds from physics: (low, high, relative to the base value?, what it is).
BOUNDS = {
    "efficiency_above_curie": (0.05, 0.95, False, "coil-to-bar efficiency above the Curie point"),
    "efficiency_below_curie": (0.3, 0.99, False, "coil-to-bar efficiency below the Curie point"),
    "liner_emissivity": (0.02, 0.6, False, "effective emissivity inside a refractory-lined coil"),
    "emissivity": (0.3, 0.98, False, "emissivity of the oxidised bar in open air"),
    "diameter": (0.9, 1.1, True, "bar diameter (x the base line's)"),
    "density": (0.95, 1.05, True, "steel density (x the base line's)"),
    "cp_scale": (0.85, 1.15, False, "specific heat (x EN 1993-1-2)"),
    "convection_coefficient": (0.3, 6.0, False, "free convection coefficient, W/m^2/K^n"),
    "curie_temperature": (720.0, 800.0, False, "Curie temperature, C"),
    "axial_conductivity": (0.0, 60.0, False, "conduction along the bar, W/m/K (EN 1993-1-2: 27-54)"),
}


@dataclasses.dataclass(frozen=True)
class FitParameter:
    """One fitted entry of ``LineParams``: a scalar field, or one zone of a per-zone field."""

    field: str
    zone: int | None  # 0-based zone of efficiency_above_curie, None for a scalar
    low: float
    high: float

    @property
    def name(self) -> str:
        return self.field if self.zone is None else f"{self.field}[{self.zone + 1}]"


def parse_fit(text, line) -> tuple:
    """The parameters of ``--fit`` (comma separated; ``efficiency_above_curie`` is every zone,
    ``efficiency_above_curie[3]`` zone 3 alone; aliases: :data:`ALIASES`).  ValueError names the bad one."""
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    if not names:
        raise ValueError(f"--fit must name at least one parameter; allowed: {', '.join(BOUNDS)} "
                         f"(aliases {', '.join(ALIASES)})")
    base = line.param_values()
    out = []
    for name in names:
        field, zone = name, None
        if "[" in name and name.endswith("]"):
            field, _, idx = name[:-1].partition("[")
            try:
                zone = int(idx) - 1
            except ValueError:
                zone = -1
            if not 0 <= zone < line.n_zones:
                raise ValueError(f"--fit {name!r}: the zone must be 1..{line.n_zones}, got {idx!r}")
        field = ALIASES.get(field, field)
        if field not in BOUNDS:
            raise ValueError(f"--fit {name!r} is not a parameter that can be fitted; allowed: {', '.join(BOUNDS)} "
                             f"(aliases {', '.join(ALIASES)}; one zone: efficiency_above_curie[3])")
        if zone is not None and field != "efficiency_above_curie":
            raise ValueError(f"--fit {name!r}: only efficiency_above_curie has one value per zone")
        refuse_on_rings(line, [FitParameter(field, zone, 0.0, 0.0)])
        low, high, relative, _ = BOUNDS[field]
        zones = range(line.n_zones) if field == "efficiency_above_curie" and zone is None else [zone]
        for z in zones:
            value = float(np.asarray(base[field])[z]) if z is not None else float(base[field])
            lo, hi = (low * value, high * value) if relative else (low, high)
            p = FitParameter(field, z, lo, hi)
            if any(q.name == p.name for q in out):
                raise ValueError(f"--fit names {p.name} twice")
            if not lo <= value <= hi:
                raise ValueError(f"--fit {p.name}: the base line's value {value:g} is outside the physical bounds "
                                 f"[{lo:g}, {hi:g}]")
            out.append(p)
    return tuple(out)


def refuse_on_rings(line, fit) -> None:
    """ValueError naming the field if ``fit`` holds a parameter a radial twin (``radial_rings > 1``) does not
    have: ``axial_conductivity`` (the radial model has no conduction along the bar; ``LineConfig`` refuses the two
    together)."""
    if line.radial_rings > 1 and any(p.field == "axial_conductivity" for p in fit):
        raise ValueError(f"--fit axial_conductivity: {line.source} has heat_transfer.radial_rings = "
                         f"{line.radial_rings}, and the radial model has no conduction along the bar "
                         f"(axial_conductivity needs radial_rings = 1)")


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """How the fit runs (static: changes the compiled program)."""

    pyrometer_noise: float = 3.0
    """K, standard deviation of a pyrometer reading (what the residuals are standardised by)."""
    exit_noise: float = 3.0
    """K, standard deviation of a logged exit temperature."""
    huber: float = 3.0
    """Standardised residual beyond which the loss grows linearly (robust to bad readings)."""
    entry_prior_k: float = 30.0
    """K, prior standard deviation of each bar's entry temperature offset (from ambient) and gradient."""
    n_starts: int = 4
    """Starting points, vmapped: the base line and draws inside the bounds."""
    method: str = "lm"
    """"lm" (Levenberg-Marquardt on the reweighted residuals) or "lbfgs" (optax.lbfgs on the Huber loss)."""
    iterations: int = 40
    """Iterations of every start (L-BFGS needs some hundreds)."""
    tolerance: float = 1e-7
    """Levenberg-Marquardt stops when no start's loss falls by more than this fraction in an iteration."""
    chunk: int = 25
    """L-BFGS iterations per compiled call (progress is reported between calls)."""
    entry_modes: int = 4
    """Shapes of each bar's entry profile that are fitted: offset, gradient, then cosine modes along the bar."""
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.entry_modes, int) or not 1 <= self.entry_modes <= 12:
            raise ValueError(f"CalibrationConfig.entry_modes must be an integer in [1, 12], got {self.entry_modes!r}")
        for name in ("pyrometer_noise", "exit_noise", "huber", "entry_prior_k"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"CalibrationConfig.{name} must be a number > 0, got {v!r}")
        if self.method not in ("lm", "lbfgs"):
            raise ValueError(f"CalibrationConfig.method must be 'lm' or 'lbfgs', got {self.method!r}")
        if not (0 < self.tolerance < 1):
            raise ValueError(f"CalibrationConfig.tolerance must be in (0, 1), got {self.tolerance!r}")
        for name in ("n_starts", "iterations", "chunk"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"CalibrationConfig.{name} must be an integer >= 1, got {v!r}")


def _logit(p):
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


class Calibrator:
    """The fit of ``fit`` (:func:`parse_fit`) on a line description ``line`` (the base twin)."""

    ENTRY_SCALE = 10.0  # K per unit of the optimiser's per-bar unknowns (conditioning)

    def __init__(self, line, fit: tuple, config: CalibrationConfig = CalibrationConfig(), n_segments: int = 40):
        refuse_on_rings(line, fit)
        self.line_desc, self.fit, self.config = line, tuple(fit), config
        conduction = line.axial_conductivity > 0 or any(p.field == "axial_conductivity" for p in self.fit)
        self.twin = HeatingLine(line_config(line, n_segments=n_segments, axial_conduction=conduction))
        self.base = line_params(line, self.twin.config)
        self.low = np.asarray([p.low for p in self.fit], np.float64)
        self.high = np.asarray([p.high for p in self.fit], np.float64)
        self.base_values = np.asarray([self.value_of(self.base, p) for p in self.fit], np.float64)
        self.n_modes = config.entry_modes
        self._compiled = self._compiled_replay = None  # jitted on first use (_lm_functions, _replay)

    # ----------------------------------------------------------------------------------- params
    @staticmethod
    def value_of(params: LineParams, p: FitParameter) -> float:
        v = np.asarray(getattr(params, p.field), np.float64)
        return float(v if p.zone is None else v[p.zone])

    def with_values(self, theta) -> LineParams:
        """The base parameters with the fitted entries set to ``theta`` (traceable)."""
        params = self.base
        for i, p in enumerate(self.fit):
            if p.zone is None:
                params = params.replace(**{p.field: theta[i].astype(params.diameter.dtype)})
            else:
                params = params.replace(**{p.field: getattr(params, p.field).at[p.zone].set(theta[i])})
        return params

    def theta(self, u):
        lo, hi = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return lo + (hi - lo) * jax.nn.sigmoid(u)

    def u_of(self, theta) -> np.ndarray:
        return _logit((np.asarray(theta, np.float64) - self.low) / (self.high - self.low)).astype(np.float32)

    # -------------------------------------------------------------------------------- residuals
    def split(self, z, n_bars):
        """The optimiser's unknowns -> (u, entry (bars, modes) K)."""
        n_fit = len(self.fit)
        return z[..., :n_fit], self.ENTRY_SCALE * z[..., n_fit:].reshape(z.shape[:-1] + (n_bars, self.n_modes))

    def bar_residuals(self, theta, entry, bar, use_exits: bool = True):
        """One bar's standardised residuals (twin minus log) and where they count (``bar``: Replays without
        the bar axis; ``entry``: its (modes,) entry profile, K)."""
        pred = replay_bar(self.twin, self.with_values(theta), bar, entry)
        cfg = self.config
        r = jnp.concatenate([((pred.pyrometer - bar.reading) / cfg.pyrometer_noise).reshape(-1),
                             (pred.exit - bar.exit) / cfg.exit_noise])
        m = jnp.concatenate([pred.compare.reshape(-1), bar.has_exit & pred.sheared & use_exits])
        return jnp.where(m, r, 0.0), m

    def huber_loss(self, r, m, entry):
        delta = self.config.huber
        a = jnp.abs(r)
        rho = jnp.where(a <= delta, 0.5 * r**2, delta * (a - 0.5 * delta))
        return jnp.sum(jnp.where(m, rho, 0.0)) + 0.5 * jnp.sum(entry**2) / self.config.entry_prior_k**2

    def bars_loss(self, theta, entry, bars: Replays, use_exits: bool = True):
        res = lambda e, b: self.bar_residuals(theta, e, b, use_exits)  # noqa: E731
        r, m = jax.vmap(res)(entry, bars)
        return self.huber_loss(r, m, entry)

    def loss(self, z, bars: Replays, use_exits: bool = True):
        u, entry = self.split(z, bars.n_bars)
        return self.bars_loss(self.theta(u), entry, bars, use_exits)

    # ------------------------------------------------------------------------------------ L-BFGS
    def _minimiser(self, bars: Replays, frozen: np.ndarray, use_exits: bool):
        """``(z, state) -> (z, state, loss)`` after ``chunk`` L-BFGS iterations, vmapped over starts;
        ``frozen``: unknowns kept where they are (their gradient is zeroed)."""
        free = jnp.asarray(~frozen, jnp.float32)
        loss = lambda z: self.loss(z, bars, use_exits)  # noqa: E731
        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(loss)

        def iteration(carry, _):
            z, state = carry
            value, grad = value_and_grad(z, state=state)
            grad = grad * free
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss)
            z = optax.apply_updates(z, updates * free)
            return (z, state), value

        def run(z, state):
            carry = batched_with((z, state), z)  # vmapped over starts: the body traced once
            (z, state), values = jax.lax.scan(iteration, carry, None, length=self.config.chunk)
            return z, state, values[-1]

        return opt, jax.jit(jax.vmap(run))

    def minimise(self, z0: np.ndarray, bars: Replays, frozen_theta: bool = False, use_exits=True, iterations=None,
                 progress=None):
        """L-BFGS from every row of ``z0`` (starts, unknowns); returns the final unknowns and losses."""
        frozen = np.arange(z0.shape[1]) < (len(self.fit) if frozen_theta else 0)
        opt, run = self._minimiser(bars, frozen, use_exits)
        z = jnp.asarray(z0, jnp.float32)
        state = jax.vmap(opt.init)(z)
        iterations = iterations or self.config.iterations
        done, t0 = 0, time.perf_counter()
        while done < iterations:
            z, state, losses = run(z, state)
            done += self.config.chunk
            if progress is not None:
                progress(min(done, iterations), iterations, np.asarray(losses), time.perf_counter() - t0)
        final = jax.vmap(lambda zz: self.loss(zz, bars, use_exits))(z)
        return np.asarray(z, np.float64), np.asarray(final, np.float64)

    # ------------------------------------------------------------------------ Levenberg-Marquardt
    def _lm_functions(self, bars: Replays, use_exits: bool):
        """``(jac(theta, entry), loss(theta, entry))`` on ``bars``, vmapped over starts.  The compiled functions
        take the bars and ``use_exits`` as arguments and are kept on the calibrator, and fewer rows than
        ``n_starts`` are padded to that many: the fit, its uncertainty and the predictions on bars of one shape
        trace and compile them once (each compile of the Jacobian through the replay costs seconds)."""
        if self._compiled is None:
            def one(theta, entry, bars, use_exits):  # every bar, one start: residuals, mask, Jacobian blocks
                res = lambda th, e, b: self.bar_residuals(th, e, b, use_exits)  # noqa: E731
                r, m = jax.vmap(res, in_axes=(None, 0, 0))(theta, entry, bars)
                j_th, j_e = jax.vmap(jax.jacfwd(lambda th, e, b: res(th, e, b)[0], argnums=(0, 1)),
                                     in_axes=(None, 0, 0))(theta, entry, bars)
                return r, m, j_th, j_e

            jac = jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)))
            loss = jax.jit(jax.vmap(lambda th, e, b, u: self.bars_loss(th, e, b, u), in_axes=(0, 0, None, None)))
            self._compiled = jac, loss
        jac, loss = self._compiled
        flag, arrays = jnp.asarray(bool(use_exits)), _arrays_of(bars)
        rows = self.config.n_starts

        def padded(f):  # fewer rows than starts (the uncertainty, a prediction): the fit's shapes, one compile
            def call(theta, entry):
                n = theta.shape[0]
                if n < rows:
                    theta, entry = (jnp.concatenate([x, jnp.repeat(x[-1:], rows - n, 0)]) for x in (theta, entry))
                return jax.tree.map(lambda a: a[:n], f(theta, entry, arrays, flag))
            return call

        return padded(jac), padded(loss)

    def _replay(self, theta, bars: Replays, entry):
        """:func:`~jaxforge.calibrate.replay.replay` at ``theta`` (jitted once per shape of the bars)."""
        if self._compiled_replay is None:
            self._compiled_replay = jax.jit(lambda th, b, e: replay(self.twin, self.with_values(th), b, e))
        return jax.device_get(self._compiled_replay(jnp.asarray(theta, jnp.float32), _arrays_of(bars),
                                                    jnp.asarray(entry, jnp.float32)))

    def levenberg_marquardt(self, z0: np.ndarray, bars: Replays, frozen_theta: bool = False, use_exits: bool = True,
                            iterations=None, progress=None):
        """Levenberg-Marquardt from every row of ``z0`` (the unknowns of :meth:`loss`); ``frozen_theta``: fit
        the bars' entry profiles only.  Returns the final unknowns and losses, as :meth:`minimise`."""
        n_fit = len(self.fit)
        jac_fn, loss_fn = self._lm_functions(bars, use_exits)
        u, entry = self.split(np.asarray(z0, np.float64), bars.n_bars)
        theta = np.asarray(self.theta(jnp.asarray(u, jnp.float32)), np.float64)
        f32 = lambda *x: [jnp.asarray(a, jnp.float32) for a in x]  # noqa: E731
        loss = np.asarray(loss_fn(*f32(theta, entry)), np.float64)
        lam = np.full(len(z0), 1e-3)
        eps = 1e-6 * (self.high - self.low)
        prior = 1.0 / self.config.entry_prior_k**2
        iterations = iterations or self.config.iterations
        t0 = time.perf_counter()
        for it in range(iterations):
            r, m, j_th, j_e = (np.asarray(a, np.float64) for a in jax.device_get(jac_fn(*f32(theta, entry))))
            cand_theta, cand_entry = theta.copy(), entry.copy()
            for s in range(len(z0)):
                w = np.where(m[s] > 0, np.minimum(1.0, self.config.huber / np.maximum(np.abs(r[s]), 1e-12)), 0.0)
                h, g = _normal_equations(w, r[s], j_th[s], j_e[s], entry[s], prior)
                if frozen_theta:
                    h, g = h[n_fit:, n_fit:], g[n_fit:]
                d = np.maximum(np.diag(h), 1e-12)
                step = -np.linalg.solve(h + lam[s] * np.diag(d), g)
                if frozen_theta:
                    step = np.concatenate([np.zeros(n_fit), step])
                cand_theta[s] = np.clip(theta[s] + step[:n_fit], self.low + eps, self.high - eps)
                cand_entry[s] = entry[s] + step[n_fit:].reshape(entry[s].shape)
            new = np.asarray(loss_fn(*f32(cand_theta, cand_entry)), np.float64)
            better = np.isfinite(new) & (new < loss)
            change = np.where(better, (loss - new) / np.maximum(loss, 1e-30), 0.0)
            theta = np.where(better[:, None], cand_theta, theta)
            entry = np.where(better[:, None, None], cand_entry, entry)
            loss = np.where(better, new, loss)
            lam = np.where(better, np.maximum(lam / 3.0, 1e-9), np.minimum(lam * 4.0, 1e8))
            if progress is not None:
                progress(it + 1, iterations, loss, time.perf_counter() - t0)
            if np.all(change < self.config.tolerance) and np.all(better | (lam > 1e4)):
                break
        u = np.stack([self.u_of(t) for t in theta]).astype(np.float64)
        return np.concatenate([u, entry.reshape(len(u), -1) / self.ENTRY_SCALE], axis=1), loss

    def starts(self, n_bars: int) -> np.ndarray:
        """(n_starts, unknowns): the base line (moved 1 % of the range inside a bound it sits on, e.g. a twin
        without axial conduction), then draws in the middle 80 % of every bound."""
        rng = np.random.default_rng(self.config.seed)
        inset = 0.01 * (self.high - self.low)
        u = [self.u_of(np.clip(self.base_values, self.low + inset, self.high - inset))]
        for _ in range(self.config.n_starts - 1):
            u.append(_logit(rng.uniform(0.1, 0.9, len(self.fit))).astype(np.float32))
        nuisance = np.zeros(n_bars * self.n_modes)
        return np.stack([np.concatenate([x, nuisance]) for x in u])

    def calibrate(self, bars: Replays, progress=None) -> "Calibration":
        """The fit: multi-start Levenberg-Marquardt (or L-BFGS), then the uncertainty at the best start."""
        t0 = time.perf_counter()
        solve = self.levenberg_marquardt if self.config.method == "lm" else self.minimise
        z, losses = solve(self.starts(bars.n_bars), bars, progress=progress)
        best = int(np.nanargmin(losses))
        result = self.uncertainty(z[best], bars)
        return dataclasses.replace(result, start_losses=losses, best_start=best, seconds=time.perf_counter() - t0)

    def uncertainty(self, z, bars: Replays) -> "Calibration":
        n_fit, n_bars, k = len(self.fit), bars.n_bars, self.n_modes
        u, entry = self.split(np.asarray(z, np.float64), n_bars)
        theta = np.asarray(self.theta(jnp.asarray(u, jnp.float32)), np.float64)
        jac_fn, _ = self._lm_functions(bars, True)
        f32 = lambda a: jnp.asarray(a, jnp.float32)[None]  # noqa: E731
        r, m, j_th, j_e = (np.asarray(a[0], np.float64) for a in jax.device_get(jac_fn(f32(theta), f32(entry))))
        w = np.where(m > 0, np.minimum(1.0, self.config.huber / np.maximum(np.abs(r), 1e-12)), 0.0)
        n_used = int(np.sum(m))
        s2 = float(np.sum(w * r**2) / max(1, n_used - n_fit - k * n_bars))
        h, _ = _normal_equations(w, r, j_th, j_e, entry, 1.0 / self.config.entry_prior_k**2)
        box = ((self.high - self.low) ** 2) / 12.0
        h[np.arange(n_fit), np.arange(n_fit)] += 1.0 / box
        h_inv = np.linalg.inv(h)
        cov_noise = s2 * h_inv
        # Cluster-robust (sandwich) covariance with the bars as the independent units: readings of one bar
        # share what its entry profile leaves unexplained, so they are not independent; the scatter of the
        # bars' scores says how much the estimate would move with other bars.
        wr = w * r
        scores = np.zeros((n_bars, h.shape[0]))
        scores[:, :n_fit] = np.einsum("brn,br->bn", j_th, wr)
        for b in range(n_bars):
            scores[b, n_fit + b * k:n_fit + (b + 1) * k] = j_e[b].T @ wr[b]
        cov_bars = h_inv @ (scores.T @ scores * (n_bars / max(1, n_bars - 1))) @ h_inv
        # Each standard deviation is the larger of the two (noise as assumed, or the bars' scatter); the
        # correlations stay those of the Gauss-Newton covariance.
        inflate = np.sqrt(np.maximum(1.0, np.diag(cov_bars) / np.maximum(np.diag(cov_noise), 1e-300)))
        cov_fit = (cov_noise * np.outer(inflate, inflate))[:n_fit, :n_fit]
        std = np.sqrt(np.maximum(np.diag(cov_fit), 0.0))
        corr = cov_fit / np.outer(std, std)
        sensitivity = np.sqrt(np.einsum("brn,br->n", j_th**2, w))
        pred = self._replay(theta, bars, entry)
        return Calibration(names=tuple(p.name for p in self.fit), estimate=theta, std=std, base=self.base_values,
                           low=self.low, high=self.high, correlation=corr, s2=s2, n_residuals=n_used,
                           sensitivity=sensitivity, entry=entry, std_noise=np.sqrt(np.diag(cov_noise)[:n_fit]),
                           notes=identifiability_notes(self.fit, theta, std, corr, self.high - self.low),
                           prediction=pred, bars=bars)

    # ---------------------------------------------------------------------------------- validation
    def predict(self, theta, bars: Replays, iterations: int = 30):
        """The twin at ``theta`` on logs it was not fitted to: each bar's entry profile is fitted to that bar's
        own pyrometer readings (never to its exit temperatures), then the exits are predicted.  Returns the
        :class:`~jaxforge.calibrate.replay.Prediction`."""
        z0 = np.concatenate([self.u_of(theta), np.zeros(bars.n_bars * self.n_modes)])[None]
        solve = self.levenberg_marquardt if self.config.method == "lm" else self.minimise
        z, _ = solve(z0, bars, frozen_theta=True, use_exits=False, iterations=iterations)
        _, entry = self.split(z[0], bars.n_bars)
        return self._replay(theta, bars, entry)


def _arrays_of(bars: Replays) -> Replays:
    """The bars without their host-side labels (bar numbers, sources): a jit argument whose structure depends
    only on the shapes."""
    return bars.replace(bar=None, source=None)


def _normal_equations(w, r, j_theta, j_entry, entry, prior):
    """``J^T W J`` and ``J^T W r`` (plus the entry prior) of all unknowns (theta, then each bar's entry modes)
    from the per-bar Jacobian blocks: ``j_theta`` (bars, residuals, n_fit), ``j_entry`` (bars, residuals, modes)."""
    n_bars, _, n_fit = j_theta.shape
    k = j_entry.shape[-1]
    n = n_fit + k * n_bars
    h, g = np.zeros((n, n)), np.zeros(n)
    wr = w * r
    h[:n_fit, :n_fit] = np.einsum("brn,br,brm->nm", j_theta, w, j_theta)
    g[:n_fit] = np.einsum("brn,br->n", j_theta, wr)
    cross = np.einsum("brn,br,brk->bnk", j_theta, w, j_entry)
    own = np.einsum("brk,br,brl->bkl", j_entry, w, j_entry)
    ge = np.einsum("brk,br->bk", j_entry, wr)
    for b in range(n_bars):
        sl = slice(n_fit + b * k, n_fit + (b + 1) * k)
        h[:n_fit, sl], h[sl, :n_fit] = cross[b], cross[b].T
        h[sl, sl] = own[b] + prior * np.eye(k)
        g[sl] = ge[b] + prior * entry[b]
    return h, g


def exit_errors(pred, bars: Replays) -> np.ndarray:
    """Predicted minus logged exit temperature of every piece both have (K)."""
    pred_exit, sheared = np.asarray(pred.exit), np.asarray(pred.sheared)
    m = np.asarray(bars.has_exit) & sheared
    return (pred_exit - np.asarray(bars.exit))[m]


def pyrometer_errors(pred, bars: Replays) -> np.ndarray:
    m = np.asarray(pred.compare)
    return (np.asarray(pred.pyrometer) - np.asarray(bars.reading))[m]


def rms(x) -> float:
    x = np.asarray(x, np.float64)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


#: A parameter whose standard deviation exceeds this fraction of its physical range is not identified: the
#: logs leave it where the prior (the bounds) puts it.
UNIDENTIFIED_FRACTION = 0.2


def identifiability_notes(fit, estimate, std, corr, width, relative_limit=0.05, corr_limit=0.9) -> list:
    """Plain-language notes: parameters the logs do not determine, and pairs that trade off."""
    notes = []
    for i, p in enumerate(fit):
        rel = std[i] / max(abs(estimate[i]), 1e-12)
        if std[i] > UNIDENTIFIED_FRACTION * width[i]:
            notes.append(f"{p.name} is not identified by these logs (its standard deviation {std[i]:.3g} is that of "
                         f"its physical range): no logged reading depends on it enough; keep the base value or log "
                         f"the conditions that excite it")
        elif rel > relative_limit:
            notes.append(f"{p.name} is only weakly identified ({100 * rel:.1f} % standard deviation)")
    for i in range(len(fit)):
        for j in range(i + 1, len(fit)):
            if abs(corr[i, j]) > corr_limit:
                notes.append(f"{fit[i].name} and {fit[j].name} trade off (correlation {corr[i, j]:+.2f}): the logs "
                             f"determine a combination of the two better than either")
    return notes


@dataclasses.dataclass(frozen=True)
class Calibration:
    """The result of a fit (physical units)."""

    names: tuple
    estimate: np.ndarray
    std: np.ndarray
    base: np.ndarray
    low: np.ndarray
    high: np.ndarray
    correlation: np.ndarray
    s2: float  # weighted residual variance per degree of freedom (1: the noise was as assumed)
    n_residuals: int
    sensitivity: np.ndarray
    entry: np.ndarray  # (bars, modes) K, each bar's entry profile (offset from ambient, gradient, cosine modes)
    std_noise: np.ndarray  # the standard deviations from the noise alone (Gauss-Newton), before the bars' scatter
    notes: list
    prediction: object = None
    bars: object = None
    start_losses: np.ndarray = None
    best_start: int = 0
    seconds: float = 0.0

    @property
    def identified(self) -> np.ndarray:
        """Parameters whose standard deviation is within 5 % of their value (what the fit determines)."""
        return self.std <= 0.05 * np.abs(self.estimate)

    @property
    def unidentified(self) -> np.ndarray:
        """Parameters the logs do not determine at all (standard deviation that of their physical range):
        the fitted line file keeps their base values."""
        return self.std > UNIDENTIFIED_FRACTION * (self.high - self.low)

    def summary(self) -> dict:
        return {
            "parameters": {n: {"estimate": float(e), "std": float(s), "base": float(b), "bounds": [float(lo), float(hi)],
                               "identified": bool(ok), "unidentified": bool(no)}
                           for n, e, s, b, lo, hi, ok, no in zip(self.names, self.estimate, self.std, self.base,
                                                                 self.low, self.high, self.identified, self.unidentified)},
            "correlation": {"names": list(self.names), "matrix": np.round(self.correlation, 4).tolist()},
            "notes": list(self.notes), "residual_variance_ratio": self.s2, "residuals": self.n_residuals,
            "start_losses": None if self.start_losses is None else [float(v) for v in self.start_losses],
            "best_start": self.best_start, "seconds": self.seconds,
            "std_from_noise": {n: float(v) for n, v in zip(self.names, self.std_noise)},
            "entry_offset_k": [float(v) for v in self.entry[:, 0]],
            "entry_gradient_k": [float(v) for v in self.entry[:, 1]] if self.entry.shape[1] > 1 else [],
        }
