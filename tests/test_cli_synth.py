import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from dam_live.cli import main
from dam_live.model import load_default_model


def test_text_to_csv_on_stdout(capsys):
    assert main(["synth", "--text", "hello world", "--fps", "30"]) == 0
    rows = list(csv.reader(io.StringIO(capsys.readouterr().out)))
    model = load_default_model()
    assert rows[0] == ["time", *model.channels]
    values = np.array(rows[1:], dtype=float)
    assert values.shape[1] == 1 + model.n_channels
    np.testing.assert_allclose(np.diff(values[:, 0]), 1 / 30, atol=2e-6)
    jaw = values[:, 1 + model.channels.index("JawOpen")]
    # Speaks: the jaw opens well beyond where it starts (in the leading silence).
    assert jaw.max() > 0.2 and jaw[0] < jaw.max() - 0.1


def test_phonemes_file_to_jsonl(tmp_path):
    src = tmp_path / "p.jsonl"
    src.write_text('{"phoneme": "AA", "start": 0.1, "end": 0.3}\n')
    out = tmp_path / "f.jsonl"
    assert main(["synth", "--phonemes", str(src), "--out", str(out)]) == 0
    frames = [json.loads(line) for line in out.read_text().splitlines()]
    rest = frames[0]["weights"]["JawOpen"]  # before the vowel's window opens: the rest pose
    assert len(frames) == 19 and frames[12]["weights"]["JawOpen"] > rest + 0.2  # the jaw opens on the vowel


def test_bad_input_is_an_error_not_a_traceback(tmp_path, capsys):
    src = tmp_path / "p.jsonl"
    src.write_text('{"phoneme": "QQ", "start": 0.1, "end": 0.3}\n')
    assert main(["synth", "--phonemes", str(src)]) == 1
    assert "unknown phoneme 'QQ'" in capsys.readouterr().err
    assert main(["synth", "--phonemes", str(src), "--lenient"]) == 0
    assert "read as silence" in capsys.readouterr().err


@pytest.mark.parametrize(
    "record, message",
    [
        ('{"phoneme": "AA", "start": 0.1, "end": 1e12}', "past --max-seconds 3600"),  # 437 TiB before
        ('{"phoneme": "AA", "start": 0.1, "end": 1e5}', "past --max-seconds 3600"),  # 6 million rows before
        ('{"phoneme": "AA", "start": -2.0, "end": -1.0}', "starts at -2.0 s"),  # 0 frames before
    ],
)
def test_absurd_times_are_refused_before_the_output_is_touched(tmp_path, capsys, record, message):
    src = tmp_path / "p.jsonl"
    src.write_text(record + "\n")
    out = tmp_path / "frames.csv"
    out.write_text("earlier output\n")
    assert main(["synth", "--phonemes", str(src), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert message in err and str(src) in err
    assert out.read_text() == "earlier output\n"  # not overwritten


def test_bad_rates_and_out_paths_are_refused(tmp_path, capsys):
    assert main(["synth", "--text", "hi", "--fps", "0"]) == 1  # it silently became 60 in serve before
    assert "--fps must be in (0, 1000]" in capsys.readouterr().err
    assert main(["synth", "--text", "hi", "--out", str(tmp_path / "missing" / "x.csv")]) == 1
    assert "does not exist" in capsys.readouterr().err
    src = tmp_path / "long.jsonl"
    src.write_text('{"phoneme": "AA", "start": 0.0, "end": 4000.0}\n')
    assert main(["synth", "--phonemes", str(src), "--max-seconds", "5000", "--out", str(tmp_path / "x.csv"),
                 "--fps", "1"]) == 0  # raised on purpose


@pytest.mark.slow  # a subprocess
def test_python_dash_m_and_stdin():
    result = subprocess.run(
        [sys.executable, "-m", "dam_live", "synth", "--phonemes", "-", "--fps", "10"],
        input='{"phoneme": "M", "start": 0.0, "end": 0.2}\n',
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0].startswith("time,")
    assert len(result.stdout.splitlines()) == 1 + 3


def test_help_explains_inputs(capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    assert "JSON Lines" in capsys.readouterr().out


# --- audio in, mouth cues out -------------------------------------------------


@pytest.mark.data
def test_audio_alone_with_text_and_with_the_flap(grid_dir, tmp_path, capsys):
    wav = grid_dir / "bbaf3s.wav"
    outputs = {}
    for name, extra in (("recognized", []), ("aligned", ["--text", "bin blue at f three soon"]), ("flap", ["--flap"])):
        out = tmp_path / f"{name}.csv"
        assert main(["synth", "--audio", str(wav), *extra, "--fps", "25", "--out", str(out)]) == 0
        rows = list(csv.reader(out.open()))
        header, values = rows[0], np.array(rows[1:], dtype=float)
        outputs[name] = values[:, header.index("JawOpen")]
        assert values.shape[0] == 75  # 2.98 s at 25 fps
    recorded = np.array(list(csv.reader((grid_dir / "bbaf3s.csv").open()))[1:])
    header = next(csv.reader((grid_dir / "bbaf3s.csv").open()))
    jaw = recorded[:, header.index("JawOpen")].astype(float)
    n = min(jaw.size, 75)
    for name, series in outputs.items():
        # Every input follows the recorded jaw (it opens where the speaker's does).
        assert np.corrcoef(series[:n], jaw[:n])[0, 1] > 0.3, name


@pytest.mark.data
def test_audio_to_rhubarb_and_papagayo_files(grid_dir, tmp_path):
    wav = grid_dir / "bbaf3s.wav"
    tsv, dat, js = tmp_path / "take.tsv", tmp_path / "take.dat", tmp_path / "take.json"
    assert main(["synth", "--audio", str(wav), "--out", str(tsv)]) == 0
    lines = [line.split("\t") for line in tsv.read_text().splitlines()]
    assert lines[0] == ["0.00", "X"] and lines[-1][1] == "X"
    assert {shape for _, shape in lines} - {"X"} and {shape for _, shape in lines} <= set("ABCDEFGHX")
    assert main(["synth", "--audio", str(wav), "--out", str(dat), "--fps", "24"]) == 0
    text = dat.read_text().splitlines()
    assert text[0] == "MohoSwitch1" and text[1] == "1 rest"
    assert main(["synth", "--audio", str(wav), "--format", "rhubarb-json", "--out", str(js)]) == 0
    cues = json.loads(js.read_text())
    assert cues["metadata"]["soundFile"] == str(wav) and cues["metadata"]["duration"] == pytest.approx(2.98, abs=0.01)
    assert [c["value"] for c in cues["mouthCues"]] == [shape for _, shape in lines[:-1]]


def test_audio_input_errors(tmp_path, capsys):
    assert main(["synth", "--audio", str(tmp_path / "missing.wav")]) != 0
    assert "no such file" in capsys.readouterr().err
    assert main(["synth", "--flap", "--text", "hi"]) != 0
    assert "--flap needs --audio" in capsys.readouterr().err
    assert main(["synth", "--text", "hi", "--out", str(tmp_path / "x.mp4")]) != 0
    assert "unknown output extension" in capsys.readouterr().err
    import struct
    import wave

    samples = np.zeros(16000, "<f4")
    samples[100] = np.nan  # a float WAV gone wrong
    fmt = struct.pack("<HHIIHH", 3, 1, 16000, 64000, 4, 32)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", 64000) + samples.tobytes()
    nan = tmp_path / "nan.wav"
    nan.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
    assert main(["synth", "--audio", str(nan), "--flap"]) != 0
    assert "1 NaN or infinite sample" in capsys.readouterr().err
    silent = tmp_path / "silent.wav"
    with wave.open(str(silent), "wb") as handle:
        handle.setnchannels(1)
        handle.setsampwidth(2)
        handle.setframerate(16000)
        handle.writeframes(b"\x00\x00" * 16000)
    assert main(["synth", "--audio", str(silent), "--flap", "--out", str(tmp_path / "silent.csv")]) == 0
    rows = list(csv.reader((tmp_path / "silent.csv").open()))
    model = load_default_model()
    jaw = np.array(rows[1:], dtype=float)[:, 1 + model.channels.index("JawOpen")]
    assert np.allclose(jaw, model.rest_pose[model.channels.index("JawOpen")])  # silence: the rest pose
