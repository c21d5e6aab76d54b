"""Results over training seeds: every seed's figure, their mean with a 95 % bootstrap confidence interval,
and the interquartile mean (IQM).

Why: a run's figures depend on its training seed (the README once had a seed with no overheated episode
and one with nine), so a table row from one seed is a draw, not a result.  Following Agarwal et al.,
"Deep RL at the edge of the statistical precipice" (NeurIPS 2021, the rliable library), the spread over
seeds is given as a percentile bootstrap interval of the mean over seeds (the seeds resampled with
replacement; with one scenario at a time the stratified bootstrap is the plain one), and the IQM (the mean
of the middle 50 % of the seeds, robust to one outlying seed) beside the mean.  Episodes within a seed are
not resampled: each seed's figure already averages 1000 episodes, and the seed is the unit that varies.

:func:`summarise` works on numbers; :func:`seed_summary` groups the per-seed controllers of eval.json
(``drl``, ``drl_seed1``, ... and their ``_deterministic`` twins) into one entry per policy kind.
"""

from __future__ import annotations

import re

import numpy as np

#: eval.json metrics summarised over seeds.
SEED_METRICS = ("fraction_desired", "fraction_required", "pieces_scrapped", "episodes_overheated", "mean_abs_error",
                "worst_abs_error", "kwh_per_tonne", "mean_return")
BOOTSTRAP_SAMPLES = 10_000
CONFIDENCE = 0.95


def interquartile_mean(values) -> float:
    """The mean of the middle 50 %: ``floor(n / 4)`` values cut from each end of the sorted sample (scipy's
    ``trim_mean(x, 0.25)``); the plain mean for fewer than four values."""
    x = np.sort(np.asarray(values, np.float64).ravel())
    if x.size == 0:
        raise ValueError("interquartile_mean needs at least one value")
    cut = x.size // 4
    return float(np.mean(x[cut:x.size - cut]))


def bootstrap_ci(values, confidence: float = CONFIDENCE, samples: int = BOOTSTRAP_SAMPLES,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``: the values resampled with replacement
    ``samples`` times (numpy's generator seeded by ``seed``: the same interval every time), the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the resampled means."""
    x = np.asarray(values, np.float64).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    idx = np.random.default_rng(seed).integers(0, x.size, size=(samples, x.size))
    stats = np.mean(x[idx], axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def summarise(values, confidence: float = CONFIDENCE) -> dict:
    """``{"seeds": [...], "n": N, "mean", "ci_low", "ci_high", "iqm", "min", "max"}`` of per-seed values."""
    x = [float(v) for v in np.asarray(values, np.float64).ravel()]
    lo, hi = bootstrap_ci(x, confidence)
    return {"seeds": x, "n": len(x), "mean": float(np.mean(x)), "ci_low": lo, "ci_high": hi,
            "iqm": interquartile_mean(x), "min": min(x), "max": max(x), "confidence": confidence}


_SEED_NAME = re.compile(r"^drl((?:_config\d+)?)(?:_seed(\d+))?((?:_deterministic)?(?:_on_estimate)?)$")


def seed_groups(names) -> dict:
    """``{kind: [(seed, name), ...]}`` of the per-seed policy controllers among ``names``: ``drl`` is seed 0
    of kind ``drl``, ``drl_seed3_deterministic`` seed 3 of ``drl_deterministic``; a sweep's configuration is
    part of the kind (``drl_config2_seed1`` is seed 1 of ``drl_config2``); other names are left out."""
    groups: dict = {}
    for name in names:
        m = _SEED_NAME.match(name)
        if m:
            seed = int(m.group(2) or 0)
            groups.setdefault("drl" + m.group(1) + m.group(3), []).append((seed, name))
    return {k: sorted(v) for k, v in groups.items()}


def seed_summary(controllers: dict, metrics=SEED_METRICS) -> dict:
    """Per policy kind (``drl``, ``drl_deterministic``, ...): the seeds evaluated and each metric's
    :func:`summarise` over them, from one scenario's ``{"controller name": metrics}`` of eval.json."""
    out = {}
    for kind, members in seed_groups(controllers).items():
        entry = {"seeds": [s for s, _ in members], "num_seeds": len(members)}
        for key in metrics:
            if all(key in controllers[n] for _, n in members):
                entry[key] = summarise([controllers[n][key] for _, n in members])
        out[kind] = entry
    return out
