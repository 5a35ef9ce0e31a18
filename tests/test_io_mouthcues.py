"""Mouth-shape cues (Rhubarb / Papagayo export): the mapping on the default
model's frames, the short-cue rules, the errors, and the files byte for byte.

The words are spoken with the timings ``text_to_events`` gives them with the
default model (its mean durations, 0.2 s of silence before and 0.5 s after),
copied here so the tests load neither the CMU dictionary nor numba; the
frames come from the NumPy reference evaluator, which ``tests/test_kernels.py``
holds equal to ``synthesize``.
"""

from __future__ import annotations

import io
import json
from itertools import pairwise

import numpy as np
import pytest

from dam_live.errors import DataError
from dam_live.events import PhonemeEvent
from dam_live.io.mouthcues import (
    CUE_FORMATS,
    MOUTH_SHAPES,
    PRESTON_BLAIR,
    REQUIRED_CHANNELS,
    cue_format_for,
    mouth_cues,
    mouth_features,
    write_cues,
    write_papagayo_dat,
    write_rhubarb_json,
    write_rhubarb_tsv,
)
from dam_live.model import load_default_model
from dam_live.reference import evaluate_reference
from dam_live.timeline import instances_from_events

FPS = 100.0

#: ``text_to_events(word, load_default_model())``, rounded to 0.1 ms.
WORDS = {
    "baby": [("sil", 0.0, 0.2), ("B", 0.2, 0.2772), ("EY", 0.2772, 0.3724), ("B", 0.3724, 0.4496),
             ("IY", 0.4496, 0.5373), ("sil", 0.5373, 1.0373)],
    "father": [("sil", 0.0, 0.2), ("F", 0.2, 0.3079), ("AA", 0.3079, 0.4551), ("DH", 0.4551, 0.4986),
               ("ER", 0.4986, 0.5528), ("sil", 0.5528, 1.0528)],
    "food": [("sil", 0.0, 0.2), ("F", 0.2, 0.3079), ("UW", 0.3079, 0.4153), ("D", 0.4153, 0.4866),
             ("sil", 0.4866, 0.9866)],
    "five": [("sil", 0.0, 0.2), ("F", 0.2, 0.3079), ("AY", 0.3079, 0.4016), ("V", 0.4016, 0.4591),
             ("sil", 0.4591, 0.9591)],
    "way": [("sil", 0.0, 0.2), ("W", 0.2, 0.2791), ("EY", 0.2791, 0.3743), ("sil", 0.3743, 0.8743)],
}  # fmt: skip

#: Rhubarb's README example ("Hi"), as cues and as the files Rhubarb writes.
HI = [(0.0, 0.05, "X"), (0.05, 0.27, "D"), (0.27, 0.31, "C"), (0.31, 0.43, "B"), (0.43, 0.47, "X")]
HI_TSV = "0.00\tX\n0.05\tD\n0.27\tC\n0.31\tB\n0.43\tX\n0.47\tX\n"
HI_JSON = """{
  "metadata": {
    "soundFile": "C:\\\\Users\\\\Daniel\\\\Desktop\\\\av\\\\hi\\\\hi.wav",
    "duration": 0.47
  },
  "mouthCues": [
    { "start": 0.00, "end": 0.05, "value": "X" },
    { "start": 0.05, "end": 0.27, "value": "D" },
    { "start": 0.27, "end": 0.31, "value": "C" },
    { "start": 0.31, "end": 0.43, "value": "B" },
    { "start": 0.43, "end": 0.47, "value": "X" }
  ]
}
"""


@pytest.fixture(scope="module")
def model():
    return load_default_model()


@pytest.fixture(scope="module")
def spoken(model):
    """word -> (times, values, channels, segments): the default model's frames at 100 fps."""
    out = {}
    for word, segments in WORDS.items():
        events = [PhonemeEvent(p, s, e) for p, s, e in segments]
        count = int(np.floor(segments[-1][2] * FPS + 1e-9)) + 1
        times = np.arange(count) / FPS
        values = evaluate_reference(model, instances_from_events(model, events), times)
        out[word] = (times, values, model.channels, segments)
    return out


def span(segments, phoneme, nth=0):
    return [(s, e) for p, s, e in segments if p == phoneme][nth]


def shares(cues, start, end):
    """shape -> fraction of [start, end) it covers."""
    found = {}
    for s, e, shape in cues:
        overlap = min(e, end) - max(s, start)
        if overlap > 0:
            found[shape] = found.get(shape, 0.0) + overlap / (end - start)
    return found


def synthetic(rows, *, names=REQUIRED_CHANNELS):
    """Frames at 100 fps from ``[(count, {channel: weight}), ...]``; other channels 0."""
    values = []
    for count, weights in rows:
        frame = np.zeros(len(names))
        for name, weight in weights.items():
            frame[names.index(name)] = weight
        values += [frame] * count
    values = np.array(values)
    return np.arange(len(values)) / FPS, values, list(names)


REST, OPEN, WIDE, CLOSED = {}, {"JawOpen": 0.2}, {"JawOpen": 0.4}, {"JawOpen": 0.12, "MouthClose": 0.1}


# -- the table -----------------------------------------------------------------------------------
def test_the_nine_shapes_and_their_preston_blair_names():
    assert list(MOUTH_SHAPES) == list("ABCDEFGHX")
    assert set(PRESTON_BLAIR) == set(MOUTH_SHAPES)
    papagayo = {"AI", "E", "etc", "FV", "L", "MBP", "O", "U", "WQ", "rest"}
    assert set(PRESTON_BLAIR.values()) <= papagayo
    assert PRESTON_BLAIR["A"] == "MBP" and PRESTON_BLAIR["X"] == "rest" and PRESTON_BLAIR["G"] == "FV"


@pytest.mark.parametrize(
    "weights, shape",
    [
        (REST, "X"),
        ({"MouthRollLower": 0.4, "JawOpen": 0.1}, "G"),
        ({"MouthPucker": 0.4, "JawOpen": 0.1}, "F"),
        (CLOSED, "A"),
        ({"MouthFunnel": 0.1, "JawOpen": 0.12}, "E"),
        ({"JawOpen": 0.1}, "B"),
        ({"JawOpen": 0.18, "MouthSmileLeft": 0.3, "MouthSmileRight": 0.3}, "B"),
        (OPEN, "C"),
        (WIDE, "D"),
    ],
)
def test_each_row_of_the_decision_table(weights, shape):
    times, values, names = synthetic([(10, REST), (20, weights), (10, REST)])
    cues = mouth_cues(times, values, names)
    assert shares(cues, 0.1, 0.3) == {shape: pytest.approx(1.0)}
    assert cues[0].shape == cues[-1].shape == "X"


def test_features_read_any_spelling_and_ignore_other_channels():
    names = ["jawOpen", "mouthClose", "eyeBlink_L", *[n[0].lower() + n[1:] for n in REQUIRED_CHANNELS[2:]]]
    values = np.zeros((1, len(names)))
    values[0, :3] = [0.5, 0.2, np.nan]  # NaN in a channel the mapping does not use is fine
    features = mouth_features(values, names)
    np.testing.assert_allclose(features, [[0.3, 0.0, 0.0, 0.0]])


# -- the default model's words -------------------------------------------------------------------
def test_baby_closes_the_lips_for_its_first_b(spoken):
    times, values, channels, segments = spoken["baby"]
    cues = mouth_cues(times, values, channels)
    assert shares(cues, *span(segments, "B"))["A"] >= 0.6
    # The second B (between EY and IY) never closes the lips with the default
    # model: openness dips to 0.037 for three frames only, which min_cue
    # absorbs; what the animator gets there is B (teeth together).
    assert shares(cues, *span(segments, "B", 1)) == {"B": pytest.approx(1.0)}
    per_frame = mouth_cues(times, values, channels, min_cue=0)
    assert "A" in shares(per_frame, *span(segments, "B", 1))


def test_father_opens_the_mouth_on_aa(spoken):
    times, values, channels, segments = spoken["father"]
    # Frame by frame: which short cue the merging lengthens depends on the
    # neighbours' lengths (the trailing ER and silence), not on the vowel.
    # The default model's F closes the lips (A, below) and carries into the
    # vowel's first frames; the jaw peaks at 0.20 on AA (C for 14 % of its frames).
    per_frame = shares(mouth_cues(times, values, channels, min_cue=0), *span(segments, "AA"))
    assert per_frame.get("C", 0) + per_frame.get("D", 0) > 0.1
    found = shares(mouth_cues(times, values, channels), *span(segments, "AA"))
    assert found.get("C", 0) + found.get("D", 0) > 0.1  # and the merged cues open it too
    # The default model's AA peaks at openness 0.17 (the GRID captures' AA at
    # 0.29): C, not D. A gain opens it up.
    assert "D" not in found
    louder = shares(mouth_cues(times, values, channels, gain=2, min_cue=0), *span(segments, "AA"))
    assert louder.get("D", 0) > 0.1


def test_food_uw_is_not_rounded_by_the_default_model_but_way_w_is(spoken):
    times, values, channels, segments = spoken["food"]
    # The default model hardly rounds UW (MouthPucker stays under 0.04, where
    # F needs 0.15), so food's UW comes out B (after the F's closed lips, A,
    # over its first fifth), never F; F is reached on W, below.
    uw = shares(mouth_cues(times, values, channels), *span(segments, "UW"))
    assert "F" not in uw and uw["B"] > 0.75 and set(uw) <= {"A", "B"}
    times, values, channels, segments = spoken["way"]
    assert shares(mouth_cues(times, values, channels), *span(segments, "W"))["F"] >= 0.8


def test_five_f_is_a_closed_mouth_not_g(spoken):
    times, values, channels, segments = spoken["five"]
    cues = mouth_cues(times, values, channels)
    # G needs the lower lip rolled in (MouthRollLower); the default model
    # (learnt from MediaPipe, which hardly tracks it) keeps it at 0.01, so
    # its F closes the lips instead: A. No frame of any word reaches G.
    assert shares(cues, *span(segments, "F"))["A"] >= 0.6
    for word in spoken:
        times, values, channels, _ = spoken[word]
        assert "G" not in {c.shape for c in mouth_cues(times, values, channels, min_cue=0)}


def test_silence_before_and_after_a_word_is_x(spoken):
    times, values, channels, segments = spoken["father"]
    cues = mouth_cues(times, values, channels)
    assert cues[0].shape == "X" and cues[0].end >= 0.2  # the lead-in, up to the F
    assert cues[-1].shape == "X" and cues[-1].start < segments[-1][1] + 0.2
    # The model opens the mouth a little in the lead-in silence (openness
    # ~0.1): without hold_ends that is B, not X, as the face shows it.
    held_off = mouth_cues(times, values, channels, hold_ends=False)
    assert held_off[0].shape == "B" and held_off[-1].shape == "X"
    # An explicit rest pose (the model's) is X as well.
    assert mouth_cues(times[-10:], values[-10:], channels, rest=load_default_model().rest_pose, hold_ends=False) == [
        (times[-10], pytest.approx(times[-1] + 0.01), "X")
    ]


@pytest.mark.parametrize("word", list(WORDS))
def test_cues_cover_the_span_in_order_without_gaps(spoken, word):
    times, values, channels, _ = spoken[word]
    for min_cue in (0.0, 0.07, 0.2):
        cues = mouth_cues(times, values, channels, min_cue=min_cue)
        assert cues[0].start == times[0]
        assert cues[-1].end == pytest.approx(times[-1] + 1 / FPS)
        for before, after in pairwise(cues):
            assert before.end == after.start
            assert before.shape != after.shape
        assert all(c.end > c.start and c.shape in MOUTH_SHAPES for c in cues)
        assert all(c.end - c.start >= min_cue - 1e-9 for c in cues)


def test_deterministic_and_independent_of_channel_order_and_spelling(spoken):
    times, values, channels, _ = spoken["baby"]
    cues = mouth_cues(times, values, channels)
    assert mouth_cues(times, values.copy(), list(channels)) == cues
    order = np.random.default_rng(7).permutation(len(channels))
    spelled = [channels[i][0].lower() + channels[i][1:] for i in order]  # jawOpen, mouthClose ...
    assert mouth_cues(times, values[:, order], spelled) == cues


# -- short cues ----------------------------------------------------------------------------------
def test_min_cue_removes_one_frame_flicker():
    times, values, names = synthetic([(20, OPEN), (1, WIDE), (20, OPEN), (1, CLOSED), (1, OPEN), (20, WIDE)])
    assert [c.shape for c in mouth_cues(times, values, names, min_cue=0, hold_ends=False)] == list("CDCACD")
    cues = mouth_cues(times, values, names, hold_ends=False)
    assert [c.shape for c in cues] == ["C", "D"]
    assert cues[1].start == pytest.approx(0.43)  # the blips went into their longer neighbours


def test_a_brief_closure_is_lengthened_not_dropped():
    # 5 frames of A (0.05 s: more than half of min_cue) between open shapes.
    times, values, names = synthetic([(20, OPEN), (5, CLOSED), (20, WIDE)])
    cues = mouth_cues(times, values, names, hold_ends=False)
    assert [c.shape for c in cues] == ["C", "A", "D"]
    assert cues[1].end - cues[1].start == pytest.approx(0.07)
    assert cues[1].end == pytest.approx(0.25)  # frames came from the longer (later, on a tie the earlier) side
    # ... but neighbours that cannot spare the frames absorb it (the longer;
    # on a tie the earlier).
    times, values, names = synthetic([(8, OPEN), (5, CLOSED), (8, WIDE)])
    assert mouth_cues(times, values, names, hold_ends=False) == [(0.0, 0.13, "C"), (0.13, pytest.approx(0.21), "D")]


def test_a_face_holding_still_at_either_end_is_idle():
    times, values, names = synthetic([(10, OPEN), (20, WIDE), (10, CLOSED), (20, OPEN)])
    assert [c.shape for c in mouth_cues(times, values, names)] == ["X", "D", "A", "X"]
    assert [c.shape for c in mouth_cues(times, values, names, hold_ends=False)] == ["C", "D", "A", "C"]


def test_random_frames_keep_the_invariants(rng):
    names = list(REQUIRED_CHANNELS)
    for fps, count in ((24.0, 50), (100.0, 400), (60.0, 1)):
        values = rng.uniform(0, 0.5, (count, len(names))) * rng.uniform(0, 1, (count, 1))
        times = 3.0 + np.arange(count) / fps
        cues = mouth_cues(times, values, names, step=1 / fps)
        assert cues[0].start == times[0] and cues[-1].end == pytest.approx(times[-1] + 1 / fps)
        assert all(a.end == b.start and a.shape != b.shape for a, b in pairwise(cues))
        assert len(cues) == 1 or min(c.end - c.start for c in cues) >= 0.07 - 1e-9


def test_one_frame():
    times, values, names = synthetic([(1, WIDE)])
    assert mouth_cues(times, values, names, step=0.04, hold_ends=False) == [(0.0, 0.04, "D")]
    assert mouth_cues(times, values, names, step=0.04) == [(0.0, 0.04, "X")]  # a face that never moves is idle
    with pytest.raises(DataError, match="step="):
        mouth_cues(times, values, names)


# -- errors --------------------------------------------------------------------------------------
def test_nan_weights_are_refused_with_the_frame():
    times, values, names = synthetic([(10, OPEN)])
    values[4, names.index("MouthPucker")] = np.nan
    with pytest.raises(DataError, match=r"NaN.*frame 4 \(MouthPucker\)"):
        mouth_cues(times, values, names)


def test_missing_channels_are_named():
    names = [n for n in REQUIRED_CHANNELS if n not in ("MouthPucker", "MouthFunnel")]
    with pytest.raises(DataError, match="missing channel.*MouthPucker, MouthFunnel;"):
        mouth_cues(np.arange(3) / FPS, np.zeros((3, len(names))), names)
    with pytest.raises(DataError, match="JawOpen given twice"):
        mouth_features(np.zeros((1, 12)), ["jawOpen", *REQUIRED_CHANNELS])


@pytest.mark.parametrize(
    "times, message",
    [
        (np.array([]), "no frames"),
        (np.array([0.0, 0.01, 0.03, 0.04]), "not uniform"),
        (np.array([0.0, 0.01, 0.01, 0.02]), "must increase"),
        (np.array([0.0, np.nan, 0.02, 0.03]), "not finite"),
    ],
)
def test_bad_times_are_refused(times, message):
    values = np.zeros((len(times), len(REQUIRED_CHANNELS)))
    with pytest.raises(DataError, match=message):
        mouth_cues(times, values, REQUIRED_CHANNELS)


@pytest.mark.parametrize(
    "options, message",
    [({"min_cue": -1}, "min_cue"), ({"rest_band": float("nan")}, "rest_band"), ({"gain": True}, "gain"),
     ({"step": 0.02}, "does not match"), ({"rest": np.zeros(3)}, "rest must be")],
)  # fmt: skip
def test_bad_options_are_refused(options, message):
    times, values, names = synthetic([(4, OPEN)])
    with pytest.raises(DataError, match=message):
        mouth_cues(times, values, names, **options)
    with pytest.raises(DataError, match="does not match"):
        mouth_cues(times, values[:3], names)


# -- files ---------------------------------------------------------------------------------------
def written(writer, cues, **options) -> str:
    buffer = io.StringIO()
    writer(buffer, cues, **options)
    return buffer.getvalue()


def test_tsv_as_rhubarb_writes_it(tmp_path):
    assert written(write_rhubarb_tsv, HI) == HI_TSV
    path = tmp_path / "hi.tsv"
    write_rhubarb_tsv(path, HI)
    assert path.read_bytes() == HI_TSV.encode()  # \n line ends on every platform
    # times rounded to 0.01 s (30 fps boundaries); the last line is the end, X
    cues = [(0.0, 1 / 30, "X"), (1 / 30, 5 / 30, "A"), (5 / 30, 0.5, "C")]
    assert written(write_rhubarb_tsv, cues) == "0.00\tX\n0.03\tA\n0.17\tC\n0.50\tX\n"
    assert written(write_rhubarb_tsv, []) == "0.00\tX\n"


def test_json_as_rhubarb_writes_it():
    text = written(write_rhubarb_json, HI, sound_file="C:\\Users\\Daniel\\Desktop\\av\\hi\\hi.wav")
    assert text == HI_JSON
    data = json.loads(text)
    assert data["metadata"] == {"soundFile": "C:\\Users\\Daniel\\Desktop\\av\\hi\\hi.wav", "duration": 0.47}
    assert [(c["start"], c["end"], c["value"]) for c in data["mouthCues"]] == HI
    empty = json.loads(written(write_rhubarb_json, []))
    assert empty["mouthCues"] == [{"start": 0.0, "end": 0.0, "value": "X"}] and empty["metadata"]["duration"] == 0


def test_moho_switch_file_as_rhubarb_writes_it():
    assert written(write_papagayo_dat, HI) == "MohoSwitch1\n1 rest\n2 AI\n7 E\n8 etc\n11 rest\n12 rest\n"
    letters = written(write_papagayo_dat, HI, fps=30, preston_blair=False)
    assert letters == "MohoSwitch1\n1 X\n2 D\n9 C\n10 B\n13 X\n15 X\n"
    # two cues starting in one frame: the later one is shown; the end line
    # moves one frame on when it meets the last cue's frame
    crowded = [(0.0, 0.01, "X"), (0.01, 0.03, "A"), (0.03, 0.05, "F")]
    assert written(write_papagayo_dat, crowded) == "MohoSwitch1\n1 U\n2 rest\n"
    with pytest.raises(DataError, match="fps"):
        written(write_papagayo_dat, HI, fps=0)


def test_a_word_round_trips_through_every_format(spoken, tmp_path):
    times, values, channels, _ = spoken["baby"]
    cues = mouth_cues(times, values, channels)
    tsv = [line.split("\t") for line in written(write_rhubarb_tsv, cues).splitlines()]
    assert [(float(t), s) for t, s in tsv] == [(round(c.start, 2), c.shape) for c in cues] + [(1.04, "X")]
    data = json.loads(written(write_rhubarb_json, cues, sound_file="baby.wav"))
    assert [c["value"] for c in data["mouthCues"]] == [c.shape for c in cues]
    assert data["metadata"]["duration"] == 1.04
    lines = written(write_papagayo_dat, cues, fps=24).splitlines()
    assert lines[0] == "MohoSwitch1"
    frames = [int(line.split()[0]) for line in lines[1:]]
    assert frames[0] == 1 and frames == sorted(set(frames))
    assert [line.split()[1] for line in lines[1:-1]] == [PRESTON_BLAIR[c.shape] for c in cues]
    assert lines[-1] == f"{1 + int(24 * 1.04)} rest"


@pytest.mark.parametrize(
    "cues, message",
    [
        ([(0.0, 0.1, "X"), (0.2, 0.3, "A")], "contiguous"),
        ([(0.0, 0.1, "X"), (0.05, 0.3, "A")], "contiguous"),
        ([(0.0, 0.1, "Q")], "unknown mouth shape"),
        ([(-0.1, 0.1, "X")], ">= 0"),
        ([(0.0, 0.1)], "expected"),
    ],
)
def test_writers_refuse_bad_cues(cues, message):
    for writer in (write_rhubarb_tsv, write_rhubarb_json, write_papagayo_dat):
        with pytest.raises(DataError, match=message):
            written(writer, cues)


def test_format_by_name_or_extension(tmp_path):
    assert set(CUE_FORMATS) == {"rhubarb-tsv", "rhubarb-json", "papagayo"}
    assert cue_format_for("a.TSV") == "rhubarb-tsv" and cue_format_for(tmp_path / "a.dat") == "papagayo"
    with pytest.raises(DataError, match="fmt='rhubarb-json'"):
        cue_format_for("a.json")  # .json is frames (JSON Lines) in dam_live
    with pytest.raises(DataError, match="extension"):
        cue_format_for("a.txt")
    write_cues(tmp_path / "a.dat", HI, fps=30)
    assert (tmp_path / "a.dat").read_text().startswith("MohoSwitch1\n1 rest\n2 AI\n9 E\n")
    write_cues(tmp_path / "a.json", HI, fmt="rhubarb-json", sound_file="hi.wav")
    assert json.loads((tmp_path / "a.json").read_text())["metadata"]["soundFile"] == "hi.wav"
    buffer = io.StringIO()
    write_cues(buffer, HI, fmt="rhubarb-tsv")
    assert buffer.getvalue() == HI_TSV
    with pytest.raises(DataError, match="pass fmt="):
        write_cues(io.StringIO(), HI)
    with pytest.raises(DataError, match="unknown cue format"):
        write_cues(io.StringIO(), HI, fmt="xml")
