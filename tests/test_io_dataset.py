"""Tests of dam_live.io.dataset: loading capture + TextGrid pairs."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from dam_live.errors import DataError
from dam_live.events import PhonemeEvent
from dam_live.io.dataset import check_coverage, find_pairs, load_dataset, load_utterance
from dam_live.io.livelink import write_livelink_csv
from dam_live.io.textgrid import write_textgrid
from dam_live.phonemes import PHONEMES, PhonemeMapper

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"

CHANNELS = ("JawOpen", "MouthClose", "MouthFunnel")
PHONES = [(0.0, 0.3, "sil"), (0.3, 0.5, "B"), (0.5, 0.7, "IH1"), (0.7, 0.9, "N"), (0.9, 1.2, "sil")]


def make_pair(
    folder: Path,
    uid: str,
    *,
    frames: int = 30,
    fps: int = 25,
    phones=PHONES,
    channels=CHANNELS,
    values: np.ndarray | None = None,
    xmax: float | None = None,
) -> tuple[Path, Path]:
    """A 1.2 s capture at 25 fps and its TextGrid."""
    folder.mkdir(parents=True, exist_ok=True)
    times = np.arange(frames) / fps
    if values is None:
        values = np.linspace(0, 1, frames * len(channels)).reshape(frames, len(channels))
    csv_path = folder / f"{uid}.csv"
    write_livelink_csv(csv_path, times, values, channels, fps=fps)
    grid_path = folder / f"{uid}.TextGrid"
    end = xmax if xmax is not None else max(p[1] for p in phones)
    write_textgrid(grid_path, {"words": [], "phones": phones}, xmin=0.0, xmax=end)
    return csv_path, grid_path


def grid_folder() -> Path:
    if not (GRID / "dataset.json").is_file():
        pytest.skip(f"shared data missing: {GRID}")
    return GRID


# --- one utterance -----------------------------------------------------------------


def test_load_utterance(tmp_path):
    csv_path, grid_path = make_pair(tmp_path, "take1")
    utterance = load_utterance(csv_path, grid_path)
    assert utterance.uid == "take1"
    assert utterance.channels == CHANNELS
    assert utterance.values.shape == (30, 3)
    np.testing.assert_allclose(utterance.times, np.arange(30) / 25)
    assert utterance.events == (
        PhonemeEvent("sil", 0.0, 0.3),
        PhonemeEvent("B", 0.3, 0.5),
        PhonemeEvent("IH", 0.5, 0.7),
        PhonemeEvent("N", 0.7, 0.9),
        PhonemeEvent("sil", 0.9, 1.2),
    )


def test_plain_time_csv_replaces_the_live_link_csv(tmp_path):
    _, grid_path = make_pair(tmp_path, "take1")
    plain = tmp_path / "plain.csv"
    rows = "\n".join(f"{k / 25:.4f},{k / 30:.4f}" for k in range(30))
    plain.write_text("time,jawOpen\n" + rows + "\n")
    utterance = load_utterance(plain, grid_path)
    assert utterance.channels == ("JawOpen",)
    np.testing.assert_allclose(utterance.values[:, 0], np.arange(30) / 30, atol=1e-4)


def test_phones_outside_the_capture(tmp_path):
    phones = PHONES[:-1] + [(0.9, 2.0, "sil")]
    csv_path, grid_path = make_pair(tmp_path, "long", phones=phones)
    with pytest.raises(DataError, match=r"long\.TextGrid: phone times lie outside the capture "
                                        r"\(phones 0\.000-2\.000 s, capture 0\.000-1\.200 s\)"):
        load_utterance(csv_path, grid_path)
    # Within the tolerance is fine; a wider tolerance accepts it.
    assert load_utterance(csv_path, grid_path, tolerance=0.9).events[-1].end == 2.0


def test_phones_that_do_not_cover_the_capture(tmp_path):
    csv_path, grid_path = make_pair(tmp_path, "short", frames=60)  # 2.4 s of capture
    with pytest.raises(DataError, match="the phones do not cover the capture"):
        load_utterance(csv_path, grid_path)


def test_check_coverage_tolerance():
    times = np.arange(75) / 25  # spans 0-3.0 s
    events = [PhonemeEvent("sil", 0.0, 1.0), PhonemeEvent("AA", 1.0, 3.05)]
    assert check_coverage(events, times) is None
    assert "outside" in check_coverage(events, times, tolerance=0.01)
    assert check_coverage([], times) == "the phone tier is empty"


def test_nan_and_unknown_phoneme_and_truncated_grid(tmp_path):
    values = np.full((30, 3), 0.5)
    values[4, 1] = np.nan
    csv_path, grid_path = make_pair(tmp_path, "nan", values=values)
    with pytest.raises(DataError, match=r"nan\.csv: line 6, column 'MouthClose': value is 'nan'"):
        load_utterance(csv_path, grid_path)

    phones = PHONES[:2] + [(0.5, 0.7, "QQ")] + PHONES[3:]
    csv_path, grid_path = make_pair(tmp_path, "qq", phones=phones)
    with pytest.raises(DataError, match=r"qq\.TextGrid: interval 3 .*unknown phoneme 'QQ'"):
        load_utterance(csv_path, grid_path)
    mapper = PhonemeMapper(on_unknown="fallback")
    assert load_utterance(csv_path, grid_path, mapper=mapper).events[2].phoneme == "sil"
    assert mapper.unknown_total == 1

    csv_path, grid_path = make_pair(tmp_path, "cut")
    grid_path.write_text(grid_path.read_text()[:-120])
    with pytest.raises(DataError, match=r"cut\.TextGrid: truncated"):
        load_utterance(csv_path, grid_path)


# --- folders -----------------------------------------------------------------------


def bad_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "set"
    make_pair(folder, "a_good")
    values = np.full((30, 3), 0.5)
    values[0, 0] = np.nan
    make_pair(folder, "b_nan", values=values)
    make_pair(folder, "c_outside", phones=PHONES[:-1] + [(0.9, 5.0, "sil")])
    make_pair(folder, "d_unknown", phones=[(0.0, 0.6, "sil"), (0.6, 1.2, "ZZ")])
    _, cut = make_pair(folder, "e_truncated")
    cut.write_text(cut.read_text()[:300])
    make_pair(folder, "f_good")
    (folder / "g_lonely.csv").write_text((folder / "a_good.csv").read_text())
    return folder


def test_bad_files_raise_naming_the_file(tmp_path):
    folder = bad_folder(tmp_path)
    with pytest.raises(DataError, match=r"g_lonely\.csv: no g_lonely\.TextGrid"):
        load_dataset(folder)
    (folder / "g_lonely.csv").unlink()
    with pytest.raises(DataError, match=r"b_nan\.csv: line 2, column 'JawOpen': value is 'nan'"):
        load_dataset(folder)


def test_skip_bad_counts_what_was_skipped(tmp_path, caplog):
    folder = bad_folder(tmp_path)
    with caplog.at_level(logging.WARNING, logger="dam_live.io.dataset"):
        utterances, report = load_dataset(folder, skip_bad=True)
    assert [u.uid for u in utterances] == ["a_good", "f_good"]
    assert report.loaded == 2
    assert report.skipped == 5
    assert report.reasons == {
        "unpaired": 1,
        "capture": 1,
        "coverage": 1,
        "phoneme": 1,
        "alignment": 1,
    }
    assert [Path(p).stem for p, _ in report.problems] == [
        "g_lonely", "b_nan", "c_outside", "d_unknown", "e_truncated",
    ]  # fmt: skip
    assert report.summary() == (
        "loaded 2, skipped 5 (alignment: 1, capture: 1, coverage: 1, phoneme: 1, unpaired: 1)"
    )
    assert "skipped" in caplog.text


def test_dataset_json_order_and_missing_ids(tmp_path):
    folder = tmp_path / "set"
    for uid in ("x", "y", "z"):
        make_pair(folder, uid)
    (folder / "dataset.json").write_text(json.dumps({"fps": 25, "utterances": ["z", "x", "w"]}))
    with pytest.raises(DataError, match=r"dataset\.json: lists 'w' but w\.csv and w\.TextGrid"):
        load_dataset(folder)
    utterances, report = load_dataset(folder, skip_bad=True)
    assert [u.uid for u in utterances] == ["z", "x"]  # listed order; y is not listed
    assert report.reasons == {"unpaired": 1}
    (folder / "dataset.json").write_text("{not json")
    with pytest.raises(DataError, match=r"dataset\.json: cannot read"):
        load_dataset(folder)


def test_individual_files_and_duplicates(tmp_path):
    csv_a, grid_a = make_pair(tmp_path, "a")
    csv_b, grid_b = make_pair(tmp_path, "b")
    pairs, unpaired = find_pairs([csv_a, grid_a, grid_b, tmp_path])
    assert pairs == [(csv_a, grid_a), (csv_b, grid_b)]
    assert unpaired == []
    utterances, report = load_dataset([grid_b, csv_a])
    assert [u.uid for u in utterances] == ["b", "a"]
    with pytest.raises(DataError, match="no such file or folder"):
        load_dataset(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(DataError, match=r"notes\.txt: not a \.csv or \.TextGrid"):
        load_dataset(tmp_path / "notes.txt")


def test_channels_follow_the_first_utterance(tmp_path):
    folder = tmp_path / "set"
    make_pair(folder, "a")
    make_pair(folder, "b", channels=("JawOpen", "MouthClose", "MouthPucker"))
    with pytest.raises(DataError, match=r"b\.csv: missing columns MouthFunnel"):
        load_dataset(folder)
    utterances, _ = load_dataset(folder, channels=["mouthClose", "jawOpen"])
    assert all(u.channels == ("MouthClose", "JawOpen") for u in utterances)


def test_limit_and_nothing_loaded(tmp_path):
    folder = tmp_path / "set"
    for uid in "abc":
        make_pair(folder, uid)
    utterances, report = load_dataset(folder, limit=2)
    assert [u.uid for u in utterances] == ["a", "b"] and report.loaded == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no utterance loaded"):
        load_dataset(empty)
    with pytest.raises(DataError, match="limit must be at least 1"):
        load_dataset(folder, limit=0)


# --- the shared GRID set --------------------------------------------------------------


@pytest.mark.data
def test_loads_the_whole_grid_set():
    folder = grid_folder()
    ids = json.loads((folder / "dataset.json").read_text())["utterances"]
    utterances, report = load_dataset(folder)
    assert report.loaded == len(ids) == 789 and report.skipped == 0
    assert [u.uid for u in utterances] == ids
    first = utterances[0]
    assert len(first.channels) == 51 and "JawOpen" in first.channels
    for u in utterances:
        assert u.values.shape == (len(u.times), 51)
        assert np.isfinite(u.values).all()
        assert u.events[0].start == 0.0
        assert u.events[-1].end == pytest.approx(u.times[-1] + 0.04, abs=1e-9)
        assert all(e.phoneme in PHONEMES for e in u.events)


@pytest.mark.data
def test_grid_subset_with_channels_and_progress():
    folder = grid_folder()
    utterances, report = load_dataset(folder, channels=["jawOpen"], limit=3, progress=True)
    assert [u.uid for u in utterances] == ["bbaf3s", "bbaf4p", "bbal6n"]
    assert all(u.channels == ("JawOpen",) for u in utterances)
    assert report.summary() == "loaded 3, skipped 0"
