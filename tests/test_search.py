"""Warm-hold pattern search: known best by construction, batch == loop, infeasible grids, the CLI."""

import json

import jax
import numpy as np
import pytest

from jaxforge.search import GridSpec, WarmHoldSearch, main, parse_grid, run, stroke_durations

TINY = dict(base=(60.0,), delta=(4.0,), n_turns=(8,), zone2_hold_power=(0.5,), stop_heads=(27.0,))  # bar under zones 3-4


def test_strokes_follow_the_paper_shape():
    np.testing.assert_allclose(stroke_durations(60.0, 4.0, 8)[:8], [64, 60, 60, 64, 64, 60, 60, 64])
    assert np.all(stroke_durations(60.0, 4.0, 4)[4:] == 0)


def test_tiny_grid_finds_the_only_feasible_pattern_and_scores_it_like_the_paper_row():
    # Four patterns: too fast (the bar leaves the line), too much power (overheats), both, and the paper's.
    grid = GridSpec(hold_speed=(0.04, 0.5), hold_power=(0.1, 0.4), **TINY)
    result, patterns, scores = run(grid, n_segments=20)
    assert result["grid_size"] == 4 and result["feasible"] == 1
    best = result["best"]
    assert best["hold_speed"] == 0.04 and best["hold_power_mw"] == 0.1
    assert best["hold_turns"] == [64, 60, 60, 64, 64, 60, 60, 64]
    assert best["score"] == pytest.approx(result["paper"]["score"], abs=1e-3)
    assert scores["leaves_line"][patterns["hold_speed"] == 0.5].all()
    assert scores["overheats"][(patterns["hold_speed"] == 0.04) & (patterns["hold_power"] == 0.4)].all()
    assert 0 < best["hold_mean_temperature"] < 1100 and best["unevenness"] > 0


def test_the_jitted_batch_equals_a_python_loop_over_the_same_patterns():
    grid = GridSpec(base=(50.0, 64.0), delta=(0.0, 6.0), n_turns=(4, 8), hold_speed=(0.03,),
                    hold_power=(0.05, 0.15), zone2_hold_power=(0.5,), stop_heads=(20.0, 25.0))
    search = WarmHoldSearch(grid, n_segments=20, batch_size=3)  # batches that do not divide the grid
    patterns = search.patterns()
    batch = search.score_all(patterns)
    one = jax.jit(search.score_one)
    for i in range(patterns["base"].shape[0]):
        r = one(patterns["hold_turns"][i].astype(np.float32), np.float32(patterns["hold_speed"][i]),
                np.float32(patterns["hold_power"][i]), np.float32(patterns["zone2_hold_power"][i]))
        for key in ("score", "unevenness", "exit_error", "peak_temperature", "hold_mean_temperature"):
            assert float(r[key]) == pytest.approx(float(batch[key][i]), abs=1e-3), key
        assert bool(r["feasible"]) == bool(batch["feasible"][i])


def test_an_infeasible_grid_is_reported_instead_of_a_best(capsys, tmp_path):
    out = tmp_path / "pattern.json"
    code = main(["--grid", "base=60;delta=4;n_turns=8;hold_speed=0.04;hold_power=0.4;zone2_hold_power=0.5;"
                 "stop_heads=27", "--segments", "20", "--json", "--out", str(out)])
    data = json.loads(capsys.readouterr().out)
    assert code == 1 and data["best"] is None and data["feasible"] == 0
    assert data["infeasible_reasons"]["overheats"] == 1
    assert not out.exists()
    code = main(["--grid", "base=60;delta=4;n_turns=8;hold_speed=0.04;hold_power=0.4;zone2_hold_power=0.5;"
                 "stop_heads=27", "--segments", "20"])
    assert code == 1 and "no feasible pattern" in capsys.readouterr().out


def test_cli_writes_the_best_pattern_for_training(capsys, tmp_path):
    out = tmp_path / "pattern.json"
    code = main(["--grid", "base=56,64;delta=4;n_turns=8;hold_speed=0.04;hold_power=0.05,0.1;"
                 "zone2_hold_power=0.5;stop_heads=27", "--segments", "20", "--json", "--out", str(out),
                 "--plot", str(tmp_path / "landscape.png")])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["grid_size"] == 4 and data["seconds"] > 0
    for key in ("best", "paper", "grid_size", "seconds"):
        assert key in data
    saved = json.loads(out.read_text())
    assert saved["hold_turns"] == data["best"]["hold_turns"]
    assert (tmp_path / "landscape.png").stat().st_size > 5000
    from jaxforge.experiment import Experiment, build_env

    env, params = build_env(Experiment().replace(env=dict(mode="warm-hold", hold_pattern=str(out)),
                                                 line=dict(segments=20)))
    np.testing.assert_allclose(np.asarray(params.line.hold_turns), saved["hold_turns"])
    assert float(params.hold_power[1]) == pytest.approx(saved["zone2_hold_power_mw"] * 1e6)


def test_bad_grid_specs_name_the_axis():
    with pytest.raises(ValueError, match="unknown axis"):
        parse_grid("colour=3")
    with pytest.raises(ValueError, match="hold_power"):
        parse_grid("hold_power=0.9")
    with pytest.raises(ValueError, match="n_turns"):
        parse_grid("n_turns=0")
    with pytest.raises(ValueError, match="numbers"):
        parse_grid("base=a,b")
    assert parse_grid("base=40:48:4").base == (40.0, 44.0, 48.0)
    assert main(["--grid", "stop_heads=40"]) == 2
    for bad in ("stop_durations=30,0", "stop_durations=-5", "stop_durations=20000"):
        with pytest.raises(ValueError, match=r"stop_durations must be stop lengths in \(0, 14400\] s"):
            parse_grid(bad)
    assert parse_grid("stop_durations=30,1800").stop_durations == (30.0, 1800.0)


# --------------------------------------------------------------------------------------- stops of any length
STOP = dict(base=(60.0,), delta=(4.0,), n_turns=(8,), stop_heads=(27.0,), hold_speed=(0.04,), hold_power=(0.1,),
            zone2_hold_power=(0.0, 0.5))


def test_one_stop_of_the_patterns_length_scores_as_the_single_hold():
    """The repeating pattern (LineConfig.hold_repeat) over one stop as long as its cycle is the paper's hold."""
    _, _, single = run(GridSpec(**STOP), n_segments=10)
    _, _, stop = run(GridSpec(stop_durations=(540.0,), **STOP), n_segments=10)
    assert set(single["score"]) != {single["score"][0]}  # the two zone-2 powers score differently: it has teeth
    for key in ("score", "unevenness", "exit_error", "peak_temperature", "hold_mean_temperature"):
        np.testing.assert_allclose(stop[key], single[key], rtol=1e-5, atol=1e-3, err_msg=key)
    np.testing.assert_array_equal(stop["feasible"], single["feasible"])


def test_a_range_of_stop_lengths_is_scored_stop_by_stop_and_changes_the_best_pattern():
    """A 30 s stop alone: zone 2 off in the hold is best; half an hour at 0.1 MW in zones 3-5 cools the bar and
    zone 2's 0.5 MW pays off: over the range 30 s-30 min the search picks it.  The figures per stop length are
    those of the stop alone, the score their mean; the long stop runs the strokes again and again."""
    short, _, s_short = run(GridSpec(stop_durations=(30.0,), **STOP), n_segments=10)
    both, _, s_both = run(GridSpec(stop_durations=(30.0, 1800.0), **STOP), n_segments=10)
    assert short["best"]["zone2_hold_power_mw"] == 0.0 and both["best"]["zone2_hold_power_mw"] == 0.5
    by_stop = s_both["exit_error_by_stop"]
    assert by_stop.shape == (2, 2) and both["best"]["exit_error_by_stop"] == pytest.approx(list(by_stop[1]))
    np.testing.assert_allclose(by_stop[:, 0], s_short["exit_error"], atol=1e-3)  # the 30 s stop as alone
    assert np.all(by_stop[:, 1] > 3 * by_stop[:, 0])  # half an hour in the hold: far colder at the restart
    np.testing.assert_allclose(s_both["exit_error"], by_stop.mean(axis=1), rtol=1e-5)
    assert both["stop_durations"] == [30.0, 1800.0] and s_both["feasible"].all()  # the bar never left the line


def test_a_device_count_beyond_the_visible_devices_fails_before_any_compile(capsys, count_compiles):
    n = len(jax.devices())
    with count_compiles() as bad:
        assert main(["--devices", str(n + 1)]) == 2
        with pytest.raises(ValueError, match="devices must be"):
            WarmHoldSearch(GridSpec(**TINY), n_segments=12, devices=-1)
    assert f"devices must be 0 (all) or 1..{n}" in capsys.readouterr().err
    assert bad.traced == [] and bad.compiled == []
    # The listener does see compilation: the same search with a valid device count compiles the twin's
    # simulation of its stop states in __init__.
    with count_compiles() as good:
        WarmHoldSearch(GridSpec(**TINY), n_segments=12, devices=n)
    assert "jit(simulate)" in good.compiled, good.compiled
