"""bench/profile_trace.py: the thunk ranking names what the program computes."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
profile_trace = pytest.importorskip("profile_trace")


def test_profile_ranks_the_twin_step_thunks_and_names_them():
    out = profile_trace.profile("twin", num_envs=16, steps=3, top=10)
    rows = out["top"]
    assert out["env_steps"] == 48 and len(rows) == min(10, out["thunks"]) and out["thunks"] >= 10
    ms = [r["ms"] for r in rows]
    assert ms == sorted(ms, reverse=True) and ms[0] > 0
    assert 0 < sum(r["share"] for r in rows) <= 1.0 + 1e-9
    # The trace's thunks are found in the optimised HLO: most carry a shape over the 16 environments.
    named = [r for r in rows if r["shape"]]
    assert len(named) >= len(rows) // 2 and any("16" in r["shape"] for r in named)
