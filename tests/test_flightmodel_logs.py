"""Flight logs: the daemon's writer and reader, resampling to control steps, clear errors on bad logs."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.env import PX4_SIH_DIR
from tests.support.flightmodel import TRUE_PARAMS, synthetic_rows, write_synthetic_log
from flightmodel.logs import COLUMNS, FlightLogError, FlightLogWriter, read_log

HEADER = ",".join(COLUMNS)


def _row(t, phase="random_segments", cmd="1.0,0.0,0.0,0.0", pos="0.0,0.0,-2.0"):
    return f"{t:.3f},{phase},{pos},0.0,0.0,0.0,0.0,{cmd}"


def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def _good_lines(n_rows=200):
    return [HEADER] + [_row(0.02 * i, cmd=f"{1.0 + (i // 10) % 2},0.0,0.0,0.0") for i in range(n_rows)]


def test_writer_round_trip_gives_the_flown_steps(tmp_path):
    path = write_synthetic_log(tmp_path / "flight.csv", n_steps=30, noise_m=0.0)
    text = path.read_text().splitlines()
    assert text[0].startswith("# activemocap flight log, format version 1")
    assert text[1] == HEADER
    steps = read_log(path)
    rows = [r for r in synthetic_rows(TRUE_PARAMS, n_steps=30, noise_m=0.0) if r[5] is not None]
    assert len(steps) == 30 and steps.n_segments == 1
    starts = rows[::10]
    np.testing.assert_allclose(steps.t_s, [r[0] for r in starts], atol=1e-6)
    np.testing.assert_allclose(steps.position_m, np.stack([r[2] for r in starts]), atol=1e-4)
    np.testing.assert_allclose(steps.commanded_velocity_m_s, np.stack([r[5] for r in starts]), atol=1e-4)
    assert set(steps.phase) == {"random_segments"}


def test_writer_refuses_overwrite_and_bad_rows(tmp_path):
    path = tmp_path / "f.csv"
    with FlightLogWriter(path) as log:
        log.append(0.0, np.zeros(3), np.zeros(3), 0.0, None, None, "preflight")
        with pytest.raises(ValueError, match="increasing"):
            log.append(0.0, np.zeros(3), np.zeros(3), 0.0)
        with pytest.raises(ValueError, match="finite"):
            log.append(1.0, [np.nan, 0, 0], np.zeros(3), 0.0)
        with pytest.raises(ValueError, match="phase"):
            log.append(1.0, np.zeros(3), np.zeros(3), 0.0, np.zeros(3), 0.0, "a,b")
    assert len(path.read_text().splitlines()) == 3
    with pytest.raises(FileExistsError):
        FlightLogWriter(path)


def test_truncated_last_line_is_skipped(tmp_path):
    lines = _good_lines()
    path = tmp_path / "cut.csv"
    path.write_text("\n".join(lines) + "\n" + lines[-1][:12])
    assert len(read_log(path)) == len(read_log(_write(tmp_path / "whole.csv", lines)))


def test_unchanged_commands_are_split_into_steps(tmp_path):
    # one command held for 1 s (no value change): five 0.2 s steps
    lines = [HEADER] + [_row(0.02 * i) for i in range(51)]
    steps = read_log(_write(tmp_path / "hold.csv", lines), min_steps=2)
    np.testing.assert_allclose(np.diff(steps.t_s), 0.2, atol=1e-9)
    assert len(steps) == 6 and steps.n_segments == 1


@pytest.mark.parametrize("name,mutate,message", [
    ("missing", lambda L: [L[0].replace(",vd_m_s", "")] + [r.rsplit(",", 1)[0] for r in L[1:]], "missing column.*vd_m_s"),
    ("backwards", lambda L: L[:50] + [_row(0.5)] + L[51:], r"time is not increasing: line 51 has t_s = 0.5"),
    ("nan_state", lambda L: L[:10] + [_row(0.18, pos="nan,0.0,-2.0")] + L[11:], r"line 11: n_m is NaN"),
    ("nan_cmd", lambda L: L[:10] + [_row(0.18, cmd="nan,nan,nan,nan")] + L[11:], r"line 11: cmd_\* columns are NaN in phase 'random_segments'"),
    ("partial_cmd", lambda L: L[:10] + [_row(0.18, cmd="1.0,nan,0.0,0.0")] + L[11:], "some cmd_"),
    ("text", lambda L: L[:10] + [_row(0.18, pos="north,0.0,-2.0")] + L[11:], "column n_m: not a number"),
    ("few", lambda L: L[:30], "too few control steps"),
    ("no_offboard", lambda L: [L[0]] + [_row(0.02 * i, phase="takeoff", cmd="nan,nan,nan,nan") for i in range(100)], "too few control steps"),
    ("empty", lambda L: [], "empty flight log"),
])
def test_bad_logs_name_the_file_and_problem(tmp_path, name, mutate, message):
    path = _write(tmp_path / f"{name}.csv", mutate(_good_lines()))
    with pytest.raises(FlightLogError, match=message) as info:
        read_log(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("phase", ["takeoff", "taking_off", "pilot_takeover"])
def test_nan_commands_allowed_outside_offboard(tmp_path, phase):
    lines = _good_lines()
    lines = [lines[0]] + [_row(-1.0 + 0.02 * i, phase=phase, cmd="nan,nan,nan,nan") for i in range(40)] + lines[1:]
    assert len(read_log(_write(tmp_path / "ok.csv", lines))) > 10


def test_comment_lines_keep_line_numbers(tmp_path):
    lines = _good_lines()
    lines = ["# a comment"] + lines[:10] + [_row(0.18, pos="nan,0.0,-2.0")] + lines[11:]
    with pytest.raises(FlightLogError, match="line 12: n_m is NaN"):
        read_log(_write(tmp_path / "commented.csv", lines))


def test_missing_file(tmp_path):
    with pytest.raises(FlightLogError, match="not found"):
        read_log(tmp_path / "nope.csv")


@pytest.fixture(scope="module")
def px4_random(shared_data_dir):
    """The random_seed1 flight read from its CSV and its ULog (the ULog once per module)."""
    return read_log(PX4_SIH_DIR / "px4_sih_random_seed1.csv"), read_log(PX4_SIH_DIR / "px4_sih_random_seed1.ulg")


@pytest.mark.shared_data
def test_ulog_and_csv_give_the_same_steps(px4_random):
    csv_steps, ulog_steps = px4_random
    t0 = 6.732  # the data README: ULog time = t_s + t0
    assert len(csv_steps) == len(ulog_steps) == 980
    lag = csv_steps.t_s - (ulog_steps.t_s - t0)
    # the CSV dates a change by the first 50 Hz row that carries it: never earlier, mostly within a row
    assert np.all(lag > -1e-6) and np.percentile(lag, 99) <= 0.0201 and lag.max() < 0.1
    np.testing.assert_allclose(csv_steps.commanded_velocity_m_s, ulog_steps.commanded_velocity_m_s, atol=1e-3)
    # same states up to that dating lag (up to 3 m/s vertically times a few tens of ms)
    np.testing.assert_allclose(csv_steps.position_m, ulog_steps.position_m, atol=0.2)
    assert np.median(np.linalg.norm(csv_steps.position_m - ulog_steps.position_m, axis=1)) < 0.03
    main = csv_steps.phase == "random_segments"
    assert main.sum() == 900


def test_corrupt_ulog_and_too_short_for_a_split(tmp_path):
    bad = tmp_path / "junk.ulg"
    bad.write_bytes(b"not a ulog at all" * 10)
    with pytest.raises(FlightLogError, match=r"junk\.ulg"):
        read_log(bad)
    from flightmodel.fit import fit_logs

    short = read_log(write_synthetic_log(tmp_path / "short.csv", n_steps=40))
    with pytest.raises(FlightLogError, match="short.csv: too few control-step segments"):
        fit_logs([short])
