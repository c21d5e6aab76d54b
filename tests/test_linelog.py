"""The line's log format: written by LogWriter, read back equal; bad logs refused naming file, row and column."""

import csv

import numpy as np
import pytest

from jaxforge.twin import default_line
from jaxforge.twin.linelog import LogFileError, LogWriter, cycle_fields, pieces_path, read_log

LINE = default_line()


def _write(path, rows=4, bars=(0, 1), pieces=True):
    w = LogWriter(path, LINE, extra_fields=("latency_ms",))
    t = 0.0
    for b in bars:
        for k in range(rows):
            reading = np.full(LINE.n_pyrometers, 500.0 + k)
            reading[3] = np.nan
            w.row(t, b, "normal", 1.0 + 0.2 * k, LINE.recipe_power, reading, latency_ms="3.1")
            t += 5.0
        if pieces:
            w.pieces(b, np.linspace(1050.0, 1070.0, 40))  # segment order: tail first
    return w


def test_written_log_reads_back(tmp_path):
    _write(tmp_path / "run.csv")
    log = read_log(tmp_path / "run.csv", LINE)
    assert log.bars == [0, 1] and log.time.shape == (8,)
    np.testing.assert_allclose(log.power[0], LINE.recipe_power)
    assert np.isnan(log.pyrometer[0, 3]) and log.pyrometer[2, 0] == 502.0
    np.testing.assert_allclose(log.pieces[1], np.linspace(1050.0, 1070.0, 40), atol=1e-3)
    with open(pieces_path(tmp_path / "run.csv")) as fh:
        first = list(csv.reader(fh))[1]
    assert first == ["0", "0", "1070.000"]  # cutting order: the head end first
    assert list(log.periods(log.rows_of(0))) == [1, 1, 1, 1]


def test_writer_continues_an_existing_log_and_refuses_another(tmp_path):
    _write(tmp_path / "run.csv", bars=(0,))
    _write(tmp_path / "run.csv", bars=(1,))  # a restarted controller: the rows before are kept
    with open(tmp_path / "run.csv") as fh:
        assert len(list(csv.reader(fh))) == 1 + 8
    with pytest.raises(LogFileError, match="other columns"):
        LogWriter(tmp_path / "run.csv", LINE)


def _edit(tmp_path, row, column, value):
    _write(tmp_path / "run.csv")
    with open(tmp_path / "run.csv") as fh:
        rows = list(csv.reader(fh))
    rows[row - 1][rows[0].index(column)] = value
    with open(tmp_path / "run.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return tmp_path / "run.csv"


@pytest.mark.parametrize("row,column,value,message", [
    (3, "zone_power_3_w", "nan", "row 3, column 'zone_power_3_w': must be a finite number"),
    (4, "zone_power_2_w", "9e9", "row 4, column 'zone_power_2_w': must be in \\[0, 5e\\+06\\] W"),
    (5, "time_s", "1.0", "row 5, column 'time_s': must increase"),
    (5, "time_s", "17.5", "row 5, column 'time_s': must be a whole number of control periods"),
    (3, "head_position_m", "1200", "row 3, column 'head_position_m'.*off by a factor of 1000"),
    (2, "pyrometer_1_c", "1343000", "row 2, column 'pyrometer_1_c'.*off by a factor of 1000"),
    (2, "mode", "holding", "row 2, column 'mode': must be one of"),
    (7, "bar", "0", "row 7, column 'bar': must not decrease"),
])
def test_bad_rows_are_refused_naming_row_and_column(tmp_path, row, column, value, message):
    with pytest.raises(LogFileError, match=message):
        read_log(_edit(tmp_path, row, column, value), LINE)


def test_missing_columns_kw_powers_and_bad_pieces_are_refused(tmp_path):
    path = tmp_path / "run.csv"
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerow([f for f in cycle_fields(LINE) if f != "pyrometer_7_c"])
    with pytest.raises(LogFileError, match=r"row 1: missing column\(s\) \['pyrometer_7_c'\]"):
        read_log(path, LINE)
    path.unlink()
    w = LogWriter(path, LINE)
    for k in range(3):  # zone powers logged in kW: inside [0, P_max] but never above P_max / 1000
        w.row(5.0 * k, 0, "normal", 1.0, LINE.recipe_power / 1000, np.full(LINE.n_pyrometers, 500.0))
    with pytest.raises(LogFileError, match="column 'zone_power_1_w': never exceeds .* looks like kW"):
        read_log(path, LINE)
    _write(tmp_path / "ok.csv")
    with open(pieces_path(tmp_path / "ok.csv"), "a", newline="") as fh:
        csv.writer(fh).writerow([7, 0, "1060"])
    with pytest.raises(LogFileError, match=r"ok.pieces.csv, row 82, column 'bar': must be a bar of the cycle log"):
        read_log(tmp_path / "ok.csv", LINE)
