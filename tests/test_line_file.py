"""The line description file: the default is the one source of its numbers, bad files fail before any
compile naming the file and the key, and everything that is layout follows from the file."""

from pathlib import Path

import numpy as np
import pytest

from jaxforge.twin import (DEFAULT_LINE_FILE, MW, PAPER_HOLD_DURATION, PAPER_HOLD_TURNS, LineConfig, LineFileError,
                           default_line, default_params, line_config, line_params, load_line)
from jaxforge.twin.spec import SPEC

FOUR_ZONES = Path(__file__).parent / "data" / "lines" / "four_zones.toml"


def test_the_default_line_file_is_the_source_of_the_twin_defaults():
    line = default_line()
    assert line.source == str(DEFAULT_LINE_FILE)
    assert (line.n_zones, line.coils_per_zone, line.n_pyrometers) == (5, 4, 20)
    assert line.controlled_zones == (2, 3, 4) and line.fixed_zones == (0, 1)
    np.testing.assert_allclose(line.recipe_power, [2 * MW, 4.2 * MW, 0.2 * MW, 0.2 * MW, 0.2 * MW])
    assert line.hold_turns == PAPER_HOLD_TURNS and line.hold_duration == PAPER_HOLD_DURATION
    assert line.spec == SPEC  # the windows of the paper, from the file
    params = default_params(LineConfig())
    values = line.param_values()
    for name in ("bar_length", "diameter", "line_speed", "control_period", "efficiency_above_curie",
                 "zone_max_power", "coil_start", "coil_end", "pyrometer_position"):
        np.testing.assert_array_equal(np.asarray(getattr(params, name)), np.asarray(values[name], np.float32))
    # The calibrated layout: 20 coils, the last one ending 0.2 m before the 30 m shear.
    assert float(params.coil_end[-1]) == pytest.approx(29.8) and float(params.coil_start[0]) >= 0
    # The pyrometer after each controlled zone is the one after its last coil.
    assert line.pyrometer_after_zone() == (11, 15, 19)


def test_a_four_zone_three_coil_line_with_two_controlled_zones_derives_its_layout():
    line = load_line(FOUR_ZONES)
    assert (line.n_zones, line.coils_per_zone, line.n_pyrometers) == (4, 3, 12)
    assert line.controlled_zones == (2, 3) and line.fixed_zones == (0, 1)
    assert line.pyrometer_after_zone() == (8, 11)
    cfg = line_config(line, n_segments=10)
    assert (cfg.n_zones, cfg.coils_per_zone) == (4, 3)
    params = line_params(line, cfg)
    assert params.coil_start.shape == (12,) and params.pyrometer_position.shape == (12,)
    assert np.all(np.diff(np.asarray(params.coil_start)) > 0)
    with pytest.raises(ValueError, match="line_config"):
        line_params(line, LineConfig(n_segments=10))  # a 5 x 4 config does not fit this line


def _write(tmp_path, text, name="line.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(old, new):
    return DEFAULT_LINE_FILE.read_text().replace(old, new, 1)


@pytest.mark.parametrize("old,new,key,allowed", [
    ("length_m = 30.0", "length_m = 30.0\nlenght_m = 3", "lenght_m", "unknown key"),
    ("max_power_mw = 2.0", "max_power_mw = -2.0", "zones[0].max_power_mw", "in (0, 100]"),
    ("coils = 4", "coils = 3", "zones[1].coils", "equal to zones[0].coils"),
    ("emissivity = 0.8", "emissivity = 1.8", "bar.emissivity", "in [0, 1]"),
    ("diameter_m = 0.13", "diameter_m = \"0.13\"", "bar.diameter_m", "in (0, 1]"),
    ("desired_c = [1060.0, 1080.0]", "desired_c = [1080.0, 1060.0]", "limits.desired_c", "[low, high]"),
    ("production_power_mw = 4.2", "production_power_mw = 6.0", "zones[1].production_power_mw", "<= max_power_mw"),
    ('placement = "after_each_coil"', "positions_m = [10.0, 5.0]", "pyrometers.positions_m", "sorted"),
    ("duration_s = 540.0", "duration_s = 100.0", "warm_hold.strokes_s", "<= warm_hold.duration_s"),
])
def test_a_bad_line_file_names_the_file_the_key_and_what_is_allowed(tmp_path, count_compiles, old, new, key, allowed):
    path = _write(tmp_path, _edit(old, new))
    with count_compiles() as seen, pytest.raises(LineFileError) as err:
        load_line(path)
    message = str(err.value)
    assert str(path) in message and key in message and allowed in message, message
    assert seen.compiled == [] and seen.traced == []


def test_missing_tables_no_controlled_zone_and_broken_toml_are_refused(tmp_path):
    text = DEFAULT_LINE_FILE.read_text()
    with pytest.raises(LineFileError, match=r"\[limits\] table is missing"):
        load_line(_write(tmp_path, text[:text.index("[limits]")]))
    with pytest.raises(LineFileError, match="at least one zone"):
        load_line(_write(tmp_path, text.replace("controlled = true", "controlled = false")))
    with pytest.raises(LineFileError, match="not valid TOML"):
        load_line(_write(tmp_path, text + "\n[[zones\n"))
    with pytest.raises(LineFileError, match="does not exist"):
        load_line(tmp_path / "nowhere.toml")


def test_explicit_pyrometer_positions_set_the_observation_and_the_loop_pyrometers(tmp_path):
    from jaxforge.env import EnvConfig, HeatingEnv

    text = _edit('placement = "after_each_coil"', "positions_m = [8.0, 20.0, 24.0, 26.5, 29.9]")
    line = load_line(_write(tmp_path, text))
    assert line.n_pyrometers == 5 and line.pyrometer_after_zone() == (3, 4, 4)
    env = HeatingEnv(EnvConfig(line=line_config(line, n_segments=10), observation="pyrometer", plant=line))
    assert env.observation_size() == 2 * 5 + 5
    params = env.default_params()
    np.testing.assert_allclose(params.line.pyrometer_position, [8.0, 20.0, 24.0, 26.5, 29.9], rtol=1e-6)
