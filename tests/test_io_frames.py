import io
import json

import numpy as np
import pytest

from dam_live.errors import DataError
from dam_live.io.frames import frame_format_for, read_frames_csv, write_frames


def test_csv_round_trip(tmp_path, rng):
    times = np.arange(10) / 60
    values = rng.uniform(0, 1, (10, 3))
    path = tmp_path / "f.csv"
    write_frames(path, times, values, ["JawOpen", "MouthClose", "MouthFunnel"])
    t, v, channels = read_frames_csv(path)
    assert channels == ("JawOpen", "MouthClose", "MouthFunnel")
    np.testing.assert_allclose(t, times, atol=1e-6)
    np.testing.assert_allclose(v, values, atol=1e-6)
    assert path.read_text().splitlines()[0] == "time,JawOpen,MouthClose,MouthFunnel"


def test_jsonl_output():
    buffer = io.StringIO()
    write_frames(buffer, np.array([0.0, 0.5]), np.array([[0.25], [0.5]]), ["JawOpen"], fmt="jsonl")
    lines = [json.loads(line) for line in buffer.getvalue().splitlines()]
    assert lines == [{"time": 0.0, "weights": {"JawOpen": 0.25}}, {"time": 0.5, "weights": {"JawOpen": 0.5}}]


def test_format_by_extension():
    assert frame_format_for("a.CSV") == "csv"
    assert frame_format_for("a.jsonl") == "jsonl"
    with pytest.raises(DataError, match="extension"):
        frame_format_for("a.txt")


@pytest.mark.parametrize(
    "text, message",
    [
        ("frame,JawOpen\n0,1\n", "expected 'time'"),
        ("time,JawOpen\n0,x\n", "line 2, column 'JawOpen': not a number"),
        ("time,JawOpen\n0,nan\n", "value is 'nan'"),
        ("time,JawOpen\n0.1,1\n0.0,1\n", "increase"),
        ("time,JawOpen\n", "no data rows"),
        ("time,JawOpen\n0,1,2\n", "3 fields, the header has 2"),
    ],
)
def test_bad_csv(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        read_frames_csv(path)
