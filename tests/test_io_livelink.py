"""Tests of dam_live.io.livelink: Live Link Face and plain time CSV files."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np
import pytest

from dam_live.errors import DataError
from dam_live.io.livelink import (
    parse_timecode,
    read_capture_csv,
    read_livelink_csv,
    read_time_csv,
    write_livelink_csv,
)
from dam_live.retarget import ARKIT_NAMES, HEAD_AND_EYE_NAMES

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"


def grid_file(name: str) -> Path:
    path = GRID / name
    if not path.is_file():
        pytest.skip(f"shared data missing: {path}")
    return path


def write(tmp_path: Path, text: str, name: str = "take.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- names -------------------------------------------------------------------


def test_arkit_names_follow_the_live_link_order():
    assert len(ARKIT_NAMES) == 52 == len(set(ARKIT_NAMES))
    assert ARKIT_NAMES[0] == "EyeBlinkLeft"
    assert ARKIT_NAMES[15:18] == ("JawLeft", "JawRight", "JawOpen")
    assert ARKIT_NAMES[21:23] == ("MouthLeft", "MouthRight")
    assert ARKIT_NAMES[51] == "TongueOut"
    assert len(HEAD_AND_EYE_NAMES) == 9


def test_parse_timecode():
    assert parse_timecode("00:00:01:12.000", 25) == pytest.approx(1 + 12 / 25)
    assert parse_timecode("01:02:03:30.500", 60) == pytest.approx(3723 + 30.5 / 60)
    with pytest.raises(DataError, match="bad timecode"):
        parse_timecode("00:00:01:25.000", 25)
    with pytest.raises(DataError, match="bad timecode"):
        parse_timecode("00:00:01.5", 25)


# --- the shared GRID captures -----------------------------------------------------


@pytest.mark.data
def test_reads_a_grid_capture_by_column_name():
    path = grid_file("bbaf3s.csv")
    times, values, channels = read_livelink_csv(path)
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    assert values.shape == (len(body), 51)
    assert channels == tuple(n for n in ARKIT_NAMES if n != "TongueOut")
    # 25 fps, relative to the first row.
    assert times[0] == 0.0
    np.testing.assert_allclose(np.diff(times), 0.04, atol=1e-9)
    # The file has JawRight before JawLeft: values follow the names.
    for name in ("JawLeft", "JawRight", "MouthLeft", "MouthRight", "JawOpen"):
        column = [float(row[header.index(name)]) for row in body]
        np.testing.assert_array_equal(values[:, channels.index(name)], column)


@pytest.mark.data
def test_selects_channels_in_any_spelling_and_order():
    path = grid_file("bbaf3s.csv")
    _, everything, names = read_livelink_csv(path)
    _, chosen, picked = read_livelink_csv(path, channels=["jawOpen", "mouthSmile_L", "JawLeft"])
    assert picked == ("JawOpen", "MouthSmileLeft", "JawLeft")
    for k, name in enumerate(picked):
        np.testing.assert_array_equal(chosen[:, k], everything[:, names.index(name)])


@pytest.mark.data
def test_missing_tongue_out_is_named():
    path = grid_file("bbaf3s.csv")
    with pytest.raises(DataError, match=r"bbaf3s\.csv.*missing columns TongueOut"):
        read_livelink_csv(path, channels=["JawOpen", "tongueOut"])


# --- round trips and timecodes ---------------------------------------------------


def test_round_trip_at_60_fps(tmp_path):
    rng = np.random.default_rng(7)
    times = np.arange(150) / 60.0  # crosses two second boundaries
    values = rng.random((150, 3))
    path = tmp_path / "take.csv"
    write_livelink_csv(path, times, values, ["jawOpen", "MouthClose", "mouthSmile_L"], fps=60)
    read_times, read_values, channels = read_livelink_csv(path)
    assert channels == ("JawOpen", "MouthClose", "MouthSmileLeft")
    np.testing.assert_allclose(read_times, times, atol=1e-9)
    np.testing.assert_allclose(read_values, values, atol=5e-7)
    assert path.read_text().splitlines()[61].startswith("00:00:01:00.000,3,")


def test_sub_frames_and_a_timecode_rate_below_the_sample_rate(tmp_path):
    # 60 samples a second on a 30 fps timecode: the sub-frame halves.
    times = np.arange(130) / 60.0
    values = np.zeros((130, 1))
    path = tmp_path / "take.csv"
    write_livelink_csv(path, times, values, ["JawOpen"], fps=30)
    assert path.read_text().splitlines()[2].startswith("00:00:00:00.500,")
    read_times, _, _ = read_livelink_csv(path)
    np.testing.assert_allclose(read_times, times, atol=1e-9)


def test_times_are_relative_to_the_first_row_and_survive_midnight(tmp_path):
    path = write(
        tmp_path,
        "Timecode,BlendShapeCount,JawOpen\n"
        "23:59:59:58.000,1,0.1\n"
        "23:59:59:59.000,1,0.2\n"
        "00:00:00:00.000,1,0.3\n"
        "00:00:00:01.000,1,0.4\n",
    )
    times, values, _ = read_livelink_csv(path, fps=60)
    np.testing.assert_allclose(times, np.arange(4) / 60.0, atol=1e-9)
    np.testing.assert_array_equal(values[:, 0], [0.1, 0.2, 0.3, 0.4])


def test_rate_inferred_from_a_second_boundary(tmp_path):
    rows = [f"10:00:00:{f:02d}.000,1,0.5" for f in range(20, 25)]
    rows += [f"10:00:01:{f:02d}.000,1,0.5" for f in range(0, 5)]
    path = write(tmp_path, "Timecode,BlendShapeCount,JawOpen\n" + "\n".join(rows) + "\n")
    times, _, _ = read_livelink_csv(path)
    np.testing.assert_allclose(np.diff(times), 1 / 25, atol=1e-9)


def test_rate_guess_without_a_second_boundary_warns(tmp_path, caplog):
    rows = [f"00:00:05:{f:02d}.000,1,0.5" for f in range(0, 40)]
    path = write(tmp_path, "Timecode,BlendShapeCount,JawOpen\n" + "\n".join(rows) + "\n")
    with caplog.at_level(logging.WARNING, logger="dam_live.io.livelink"):
        times, _, _ = read_livelink_csv(path)
    np.testing.assert_allclose(np.diff(times), 1 / 48, atol=1e-9)  # smallest rate above 39
    assert "pass fps=" in caplog.text
    times, _, _ = read_livelink_csv(path, fps=60)
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-9)


def test_quoted_header_and_blank_lines(tmp_path):
    path = write(
        tmp_path,
        '"Timecode","BlendShapeCount","jawOpen"\n\n00:00:00:00.000,1,0.25\n00:00:00:01.000,1,0.5\n\n',
    )
    times, values, channels = read_livelink_csv(path, fps=25)
    assert channels == ("JawOpen",)
    np.testing.assert_array_equal(values[:, 0], [0.25, 0.5])
    np.testing.assert_allclose(times, [0.0, 0.04])


# --- malformed files --------------------------------------------------------------

HEADER = "Timecode,BlendShapeCount,JawOpen,MouthClose\n"


@pytest.mark.parametrize(
    "body, message",
    [
        ("00:00:00:00.000,2,0.1,nan\n", r"line 2, column 'MouthClose': value is 'nan'"),
        ("00:00:00:00.000,2,0.1,\n", r"line 2, column 'MouthClose': not a number: ''"),
        ("00:00:00:00.000,2,0.1,abc\n", r"line 2, column 'MouthClose': not a number"),
        ("00:00:00:00.000,2,inf,0.1\n", r"column 'JawOpen': value is 'inf'"),
        # it trained a model with coefficients near 1e306 before
        ("00:00:00:00.000,2,0.1,0.2\n00:00:00:01.000,2,1e308,0.1\n", r"line 3, column 'JawOpen': '1e308' is not a blend weight"),
        ("00:00:00:00.000,2,0.1,0.2\n0:0:xx:01,2,0.1,0.2\n", r"line 3: bad timecode '0:0:xx:01'"),
        ("00:00:00:00.000,2,0.1,0.2\n00:00:00:01.000,2,0.1\n", r"line 3 has 3 fields, the header has 4"),
        ("00:00:00:01.000,2,0.1,0.2\n00:00:00:01.000,2,0.1,0.2\n", r"line 3: time .* does not come after"),
        ("00:00:00:01.000,2,0.1,0.2\n00:00:00:00.000,2,0.1,0.2\n", r"does not come after"),
        ("", r"no data rows"),
    ],
)
def test_malformed_rows_name_the_file_and_the_place(tmp_path, body, message):
    path = write(tmp_path, HEADER + body, name="bad.csv")
    with pytest.raises(DataError, match=r"bad\.csv: .*" + message):
        read_livelink_csv(path, fps=25)


def test_frame_number_not_below_the_given_rate(tmp_path):
    path = write(tmp_path, HEADER + "00:00:00:30.000,2,0.1,0.2\n")
    with pytest.raises(DataError, match="frame 30, not below the rate of 25 fps"):
        read_livelink_csv(path, fps=25)


def test_missing_and_duplicate_columns(tmp_path):
    path = write(tmp_path, HEADER + "00:00:00:00.000,2,0.1,0.2\n")
    with pytest.raises(DataError, match="missing columns MouthFunnel, JawLeft"):
        read_livelink_csv(path, channels=["mouthFunnel", "JawLeft"], fps=25)
    duplicate = write(tmp_path, "Timecode,JawOpen,jawOpen\n00:00:00:00.000,0.1,0.2\n", "dup.csv")
    with pytest.raises(DataError, match="'JawOpen' appears twice"):
        read_livelink_csv(duplicate, fps=25)


def test_empty_missing_and_wrong_layout_files(tmp_path):
    with pytest.raises(DataError, match="empty file"):
        read_livelink_csv(write(tmp_path, "", "empty.csv"))
    with pytest.raises(DataError, match="no such file"):
        read_livelink_csv(tmp_path / "nope.csv")
    with pytest.raises(DataError, match="not a Live Link Face CSV"):
        read_livelink_csv(write(tmp_path, "time,JawOpen\n0,0.1\n", "plain.csv"))
    with pytest.raises(DataError, match="expected 'time'"):
        read_capture_csv(write(tmp_path, "frame,JawOpen\n0,0.1\n", "frame.csv"))


def test_write_rejects_mismatched_shapes(tmp_path):
    with pytest.raises(DataError, match="do not match"):
        write_livelink_csv(tmp_path / "x.csv", np.arange(3.0), np.zeros((3, 2)), ["JawOpen"], fps=60)
    with pytest.raises(DataError, match="whole number"):
        write_livelink_csv(tmp_path / "x.csv", np.arange(3.0), np.zeros((3, 1)), ["JawOpen"], fps=29.97)


# --- plain time CSV -----------------------------------------------------------------


def test_plain_time_csv(tmp_path):
    path = write(tmp_path, "time,jawOpen,mouthSmile_L,Custom\n0.5,0.1,0.2,3\n0.52,0.3,0.4,5\n")
    times, values, channels = read_time_csv(path)
    assert channels == ("JawOpen", "MouthSmileLeft", "Custom")
    np.testing.assert_array_equal(times, [0.5, 0.52])  # kept as they are
    np.testing.assert_array_equal(values, [[0.1, 0.2, 3], [0.3, 0.4, 5]])
    same = read_capture_csv(path, channels=["MouthSmileLeft"])
    np.testing.assert_array_equal(same[1][:, 0], [0.2, 0.4])


def test_plain_time_csv_in_milliseconds_and_bad_times(tmp_path):
    path = write(tmp_path, "time_ms,JawOpen\n0,0.1\n40,0.2\n")
    times, _, _ = read_time_csv(path)
    np.testing.assert_allclose(times, [0.0, 0.04])
    with pytest.raises(DataError, match=r"line 3, column 'time': value is 'nan'"):
        read_time_csv(write(tmp_path, "time,JawOpen\n0,0.1\nnan,0.2\n", "nan.csv"))
    with pytest.raises(DataError, match="does not come after"):
        read_time_csv(write(tmp_path, "time,JawOpen\n0.1,0.1\n0.1,0.2\n", "same.csv"))


@pytest.mark.data
def test_capture_csv_dispatches_on_the_header():
    path = grid_file("bbaf3s.csv")
    a = read_capture_csv(path)
    b = read_livelink_csv(path)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
