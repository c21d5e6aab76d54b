"""Results over training seeds (jaxforge.evaluate.seeds): the bootstrap interval and IQM of known samples,
and the results table's one row per policy kind over its seeds."""

import numpy as np
import pytest

from jaxforge.evaluate.seeds import bootstrap_ci, interquartile_mean, seed_groups, seed_summary, summarise
from jaxforge.evaluate.table import table


def test_the_bootstrap_interval_of_a_known_sample():
    # Two seeds 0 and 1: a resampled mean is 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4, so the 95 % interval
    # is [0, 1]; one value (or equal values) gives the value itself.
    assert bootstrap_ci([0.0, 1.0]) == (0.0, 1.0)
    assert bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)
    # A large sample: the percentile interval approaches mean +- 1.96 sigma / sqrt(n).
    x = np.random.default_rng(1).normal(10.0, 2.0, 400)
    lo, hi = bootstrap_ci(x)
    half = 1.96 * x.std() / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    assert bootstrap_ci(x, confidence=0.5)[1] - bootstrap_ci(x, confidence=0.5)[0] < hi - lo
    # IQM: the middle half (one of eight cut from each end ... two of eight).
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)
    assert interquartile_mean([1.0, 2.0, 9.0]) == pytest.approx(4.0)
    s = summarise([0.99, 1.0, 0.98])
    assert s["n"] == 3 and s["mean"] == pytest.approx(0.99) and s["ci_low"] <= 0.99 <= s["ci_high"]
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci([1.0], confidence=1.5)


def _m(desired, overheated):
    return {"episodes": 1000, "fraction_desired": desired, "fraction_required": 1.0, "pieces_scrapped": 0,
            "episodes_overheated": overheated, "mean_abs_error": 1.0, "worst_abs_error": 5.0, "kwh_per_tonne": 450.0,
            "mean_return": 1.0}


def test_seed_rows_group_the_seeds_and_show_their_interval():
    controllers = {"drl": _m(0.99, 2), "drl_deterministic": _m(1.0, 0), "drl_seed1": _m(0.97, 6),
                   "drl_seed1_deterministic": _m(1.0, 1), "recipe": _m(0.5, 11)}
    assert seed_groups(controllers) == {"drl": [(0, "drl"), (1, "drl_seed1")],
                                        "drl_deterministic": [(0, "drl_deterministic"), (1, "drl_seed1_deterministic")]}
    summary = seed_summary(controllers)
    assert summary["drl"]["num_seeds"] == 2 and summary["drl"]["episodes_overheated"]["seeds"] == [2.0, 6.0]
    assert summary["drl"]["episodes_overheated"]["mean"] == 4.0
    text = table([("run", {"scenarios": {"held-out": {"controllers": controllers, "seeds": summary}}})])
    rows = {line.split("|")[3].strip(): line for line in text.splitlines()[2:]}
    assert set(rows) == {"drl", "drl_deterministic", "recipe"}  # no row from one seed alone
    assert "| 2 |" in rows["drl"] and "98.00 [97.00, 99.00] %" in rows["drl"] and "4.0 [2.0, 6.0]" in rows["drl"]
    assert "| - |" in rows["recipe"] and "50.00 %" in rows["recipe"]
