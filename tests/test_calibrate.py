"""Calibration from logs: a known answer recovered, uncertainty that shrinks with data, the CLI end to end."""

import json

import numpy as np
import pytest

from jaxforge.calibrate import (CalibrationConfig, Calibrator, PlantRun, exit_errors, parse_fit, replays_from_logs,
                                rms, write_log)
from jaxforge.calibrate.cli import main
from jaxforge.twin import default_line, load_line
from jaxforge.twin.description import with_param_values
from jaxforge.twin.linelog import one_bar_at_a_time, read_log

BASE = default_line()
SEGMENTS = 20
FIT = "efficiency_above_curie[3],efficiency_above_curie[4],liner_emissivity,diameter"
EFF = [z.efficiency_above_curie for z in BASE.zones]
TRUTH = np.asarray([EFF[2] * 0.94, EFF[3] * 1.04, 0.14, 0.1315])
PLANT = with_param_values(BASE, {"efficiency_above_curie": EFF[:2] + [TRUTH[0], TRUTH[1], EFF[4]],
                                 "liner_emissivity": TRUTH[2], "diameter": TRUTH[3]}, "plant")


def _bars(path, **run):
    write_log(PLANT, path, PlantRun(n_segments=SEGMENTS, **run))
    return replays_from_logs([read_log(path, BASE)], BASE.line_speed, BASE.control_period, SEGMENTS)


def test_noise_free_log_gives_the_parameters_back(tmp_path):
    bars = _bars(tmp_path / "log.csv", n_bars=3, noise=0.0, dropout=0.0, profile_ripple=(0.0, 0.0), seed=1)
    cal = Calibrator(BASE, parse_fit(FIT, BASE), CalibrationConfig(n_starts=2, pyrometer_noise=0.1, exit_noise=0.1,
                                                                   entry_modes=2), n_segments=SEGMENTS)
    result = cal.calibrate(bars)
    np.testing.assert_allclose(result.estimate, TRUTH, rtol=1e-3)
    assert np.all(np.abs(result.base - TRUTH) / TRUTH > 0.01)  # it had somewhere to go
    assert rms(exit_errors(result.prediction, bars)) < 0.05


def test_uncertainty_shrinks_with_more_bars_and_covers_the_truth(tmp_path):
    bars = _bars(tmp_path / "log.csv", n_bars=8, noise=3.0, seed=2)
    cal = Calibrator(BASE, parse_fit(FIT, BASE), CalibrationConfig(n_starts=1), n_segments=SEGMENTS)
    few, many = cal.calibrate(bars.select(range(2))), cal.calibrate(bars)
    assert np.all(many.std < few.std)
    assert np.all(np.abs(many.estimate - TRUTH) < 3 * many.std)
    assert np.all(np.abs(many.estimate - TRUTH) / TRUTH < 0.05)


def test_parse_fit_names_and_refuses():
    names = [p.name for p in parse_fit("k_hot,emissivity_coil", BASE)]
    assert names == [f"efficiency_above_curie[{k}]" for k in range(1, 6)] + ["liner_emissivity"]
    for bad, message in (("k_warm", "not a parameter that can be fitted"), ("efficiency_above_curie[9]", "1..5"),
                         ("diameter,diameter", "twice"), ("emissivity[2]", "only efficiency_above_curie")):
        with pytest.raises(ValueError, match=message):
            parse_fit(bad, BASE)
    # a twin without axial conduction sits on that bound: allowed, and the first start is just inside it
    assert BASE.axial_conductivity == 0.0
    cal = Calibrator(BASE, parse_fit("axial_conductivity", BASE), CalibrationConfig(n_starts=2), n_segments=SEGMENTS)
    starts = cal.starts(n_bars=1)
    assert np.all(np.isfinite(starts)) and 0.0 < float(cal.theta(starts[0, :1])[0]) < 1.0


def test_cli_end_to_end_on_a_tiny_log(tmp_path, capsys, monkeypatch):
    # The diameter is made to look unidentified: the fitted file must keep its base value, the rest the estimate.
    from jaxforge.calibrate.fit import Calibration
    monkeypatch.setattr(Calibration, "unidentified", property(lambda self: np.asarray(self.names) == "diameter"))
    write_log(PLANT, tmp_path / "fit.csv", PlantRun(n_segments=SEGMENTS, n_bars=3, seed=3))
    write_log(PLANT, tmp_path / "val.csv", PlantRun(n_segments=SEGMENTS, n_bars=2, seed=4))
    out = tmp_path / "fitted.toml"
    assert main([str(tmp_path / "fit.csv"), "--fit", FIT, "--out", str(out), "--validate", str(tmp_path / "val.csv"),
                 "--starts", "2"]) == 0
    printed = capsys.readouterr().out
    assert "iteration" in printed and "held-out (2 bars)" in printed
    fitted = load_line(out)
    assert fitted.name == "default-fitted" and fitted.layout == BASE.layout
    report = json.loads(out.with_suffix(".report.json").read_text())
    assert set(report["parameters"]) == {p.name for p in parse_fit(FIT, BASE)}
    assert abs(fitted.liner_emissivity - report["parameters"]["liner_emissivity"]["estimate"]) < 1e-9
    assert fitted.diameter == BASE.diameter == report["written"]["diameter"]
    assert abs(report["parameters"]["diameter"]["estimate"] - BASE.diameter) > 1e-4
    assert "diameter: not identified, the fitted line keeps the base value" in printed
    v = report["validation"]["exit_rms_k"]
    assert v["fitted"] < 2.0 < v["base"]
    assert out.with_suffix(".report.png").stat().st_size > 10_000
    # A bad log fails before anything compiles, naming the row and column.
    bad = tmp_path / "bad.csv"
    text = (tmp_path / "fit.csv").read_text().splitlines()
    cells = text[3].split(",")
    cells[5] = "abc"
    bad.write_text("\n".join(text[:3] + [",".join(cells)] + text[4:]) + "\n")
    assert main([str(bad), "--out", str(tmp_path / "x.toml")]) == 2
    assert "row 4, column 'zone_power_2_w': must be a number" in capsys.readouterr().err


def test_from_time_keeps_only_the_bars_that_entered_since(tmp_path):
    path = tmp_path / "log.csv"
    write_log(PLANT, path, PlantRun(n_segments=SEGMENTS, n_bars=3, seed=5))
    log = read_log(path, BASE)
    firsts = [float(log.time[log.rows_of(b)[0]]) for b in log.bars]
    every = replays_from_logs([log], BASE.line_speed, BASE.control_period, SEGMENTS)
    later = replays_from_logs([log], BASE.line_speed, BASE.control_period, SEGMENTS, from_time_s=firsts[1])
    assert (every.n_bars, later.n_bars) == (3, 2)
    np.testing.assert_array_equal(np.asarray(later.power), np.asarray(every.select([1, 2]).power)[:, :later.power.shape[1]])
    with pytest.raises(ValueError, match="--from-time"):
        replays_from_logs([log], BASE.line_speed, BASE.control_period, SEGMENTS, from_time_s=firsts[-1] + 1.0)


def test_a_log_of_continuous_production_is_refused(tmp_path, capsys):
    """A hot reading behind the logged bar's tail is another bar in the heater: the calibration replays one bar at a
    time and says so, naming the row and the column, instead of fitting nonsense."""
    write_log(PLANT, tmp_path / "fit.csv", PlantRun(n_segments=SEGMENTS, n_bars=1, seed=3))
    text = (tmp_path / "fit.csv").read_text().splitlines()
    header = text[0].split(",")
    # A row with the bar's head past 17 m: pyrometers 1-4 (zone 1, from 5.95 m) are behind its tail.
    k = next(i for i, line in enumerate(text[1:], 1) if float(line.split(",")[header.index("head_position_m")]) > 17)
    def with_readings(n):  # pyrometers 1..n read a bar in row k
        cells = text[k].split(",")
        for j in range(1, n + 1):
            cells[header.index(f"pyrometer_{j}_c")] = "640.0"
        path = tmp_path / f"readings{n}.csv"
        path.write_text("\n".join(text[:k] + [",".join(cells)] + text[k + 1:]) + "\n")
        return path

    # Two hot readings behind the tail may be stuck pyrometers still showing the bar that passed: not refused here
    # (the Huber loss of the fit takes them); three are other bars.
    assert one_bar_at_a_time(read_log(with_readings(2), BASE), BASE) is None
    assert main([str(with_readings(3)), "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert f"row {k + 1}, column 'pyrometer_1_c'" in err and "continuous production" in err

