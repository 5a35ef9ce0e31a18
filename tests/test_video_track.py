"""Face tracking: head-fixed geometry, lip measures, the CSV, ffmpeg I/O and MediaPipe on a real video."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dam_live.cli import main
from dam_live.errors import DataError
from dam_live.io.textgrid import read_phones
from dam_live.io.wav import read_wav
from dam_live.video.track import (
    HEAD_TEMPLATE,
    LIP_LANDMARK_IDS,
    MEASURES,
    STABLE_LANDMARK_IDS,
    extract_audio,
    iter_frames,
    lip_measures,
    probe_video,
    read_track_csv,
    rotation_angles,
    similarity_fit,
    to_head_frame,
    track_frames,
    tracker_available,
    write_track_csv,
)

OPEN_VOWELS = {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "EY"}
BILABIALS = {"P", "B", "M"}


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(roll) Ry(yaw) Rx(pitch), angles in degrees."""
    a, b, c = np.radians([pitch, yaw, roll])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _face(rng) -> np.ndarray:
    """A 468-point face in the head frame: the template's stable points, lips and other points."""
    face = rng.normal(0.0, 0.4, (468, 3))
    face[list(STABLE_LANDMARK_IDS)] = HEAD_TEMPLATE
    face[[33, 263]] = HEAD_TEMPLATE[[STABLE_LANDMARK_IDS.index(33), STABLE_LANDMARK_IDS.index(263)]]
    return face


def _in_image(face: np.ndarray, *, scale: float, rotation: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """What a camera sees: the face turned, scaled to pixels and moved."""
    return scale * face @ rotation.T + shift


def test_similarity_fit_recovers_a_transform(rng):
    points = rng.normal(0.0, 1.0, (30, 3))
    rotation = _rotation(20, -10, 5)
    moved = 2.5 * points @ rotation.T + np.array([1.0, -2.0, 0.5])
    s, r, t = similarity_fit(points, moved)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rotation, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-10)
    _, mirror, _ = similarity_fit(points, points * np.array([-1, 1, 1]))
    assert np.linalg.det(mirror) == pytest.approx(1.0)  # never a reflection
    with pytest.raises(DataError, match="P>=3"):
        similarity_fit(points[:2], moved[:2])


def test_head_pose_is_removed(rng):
    face = _face(rng)
    rotation = _rotation(25, -12, 8)
    seen = _in_image(face, scale=65.0, rotation=rotation, shift=np.array([180.0, -140.0, 3.0]))
    fixed, scale, image_to_head, fit_rms = to_head_frame(seen)
    np.testing.assert_allclose(fixed, face, atol=1e-9)
    assert scale == pytest.approx(1 / 65.0)
    assert fit_rms < 1e-9
    yaw, pitch, roll = rotation_angles(image_to_head)
    assert (yaw, pitch, roll) == (pytest.approx(25), pytest.approx(-12), pytest.approx(8))


def test_track_frames_marks_failures_and_normalises(rng):
    face = _face(rng)
    good = _in_image(face, scale=80.0, rotation=_rotation(5, 3, -2), shift=np.array([100.0, -90.0, 0.0]))
    glitch = good.copy()
    glitch[list(STABLE_LANDMARK_IDS[:6])] += rng.normal(0.0, 40.0, (6, 3))  # a bad fit
    result = track_frames([good, None, glitch, good], fps=25.0)
    np.testing.assert_array_equal(result.tracked, [True, False, False, True])
    assert result.failures == {"no_face": 1, "bad_fit": 1}
    np.testing.assert_allclose(result.times, [0.0, 0.04, 0.08, 0.12])
    assert np.all(np.isnan(result.lips[1])) and np.all(np.isnan(result.lips[2]))
    iod = np.linalg.norm(HEAD_TEMPLATE[14] - HEAD_TEMPLATE[17])
    np.testing.assert_allclose(result.lips[0], face[list(LIP_LANDMARK_IDS)] / iod, atol=1e-9)
    assert result.pose[0, 3] == pytest.approx(80.0 * iod)  # face size in pixels
    assert np.all(np.isnan(result.measures()["lip_open"][[1, 2]]))


def test_lip_measures():
    lips = np.zeros((40, 3))
    where = {lm: i for i, lm in enumerate(LIP_LANDMARK_IDS)}
    for upper, lower in ((82, 87), (13, 14), (312, 317)):
        lips[where[upper], 1], lips[where[lower], 1] = 0.05, -0.05
    lips[where[0], 1], lips[where[17], 1] = 0.2, -0.3
    lips[where[61], 0], lips[where[291], 0] = -0.3, 0.3
    lips[where[61], 1] = lips[where[291], 1] = 0.0
    lips[where[0], 2] = lips[where[17], 2] = 0.4
    m = lip_measures(lips)
    assert set(m) == set(MEASURES)
    assert m["lip_open"] == pytest.approx(0.1)
    assert m["lip_open_outer"] == pytest.approx(math.hypot(0.5, 0.0))
    assert m["lip_width"] == pytest.approx(0.6)
    assert m["lip_protrusion"] == pytest.approx(0.2)
    assert m["corner_lift"] == pytest.approx(0.05)
    assert lip_measures(np.stack([lips, lips]))["lip_open"].shape == (2,)
    with pytest.raises(DataError, match=r"expected \(\.\.\., 40, 3\) lip landmarks"):
        lip_measures(np.zeros((39, 3)))


def test_csv_round_trip_keeps_failed_frames_empty(tmp_path, rng):
    face = _face(rng)
    seen = _in_image(face, scale=60.0, rotation=np.eye(3), shift=np.zeros(3))
    result = track_frames([seen, None, seen], fps=30.0)
    path = tmp_path / "t.track.csv"
    write_track_csv(path, result)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:3] == ["time", "tracked", "lip_open"] and "lip0_x" in header and "head_yaw" in header
    failed = lines[2].split(",")
    assert failed[1] == "0" and all(cell == "" for cell in failed[2:])
    times, lips = read_track_csv(path)
    np.testing.assert_allclose(times, [0.0, 1 / 30, 2 / 30], atol=1e-6)
    assert np.all(np.isnan(lips[1]))
    np.testing.assert_allclose(lips[0], result.lips[0], atol=1e-5)


def test_read_track_csv_errors(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("time,JawOpen\n0,0.1\n")
    with pytest.raises(DataError, match="not a dam-live track CSV"):
        read_track_csv(path)
    with pytest.raises(DataError, match="cannot read"):
        read_track_csv(tmp_path / "missing.csv")


def test_probe_rejects_what_is_not_a_video(tmp_path):
    with pytest.raises(DataError, match="no such video"):
        probe_video(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DataError):
        probe_video(junk)


@pytest.mark.data
def test_ffmpeg_frames_and_audio_of_a_shared_video(grid_dir, tmp_path):
    video = grid_dir / "video" / "bbaf3s.mpg"
    info = probe_video(video)
    assert (info.width, info.height, info.fps, info.has_audio) == (360, 288, 25.0, True)
    frames = iter_frames(video, info)
    first = next(frames)
    assert first.shape == (288, 360, 3) and first.dtype == np.uint8 and first.std() > 10
    frames.close()  # stopping early ends ffmpeg
    wav = extract_audio(video, tmp_path / "a.wav", info=info)
    ours, rate = read_wav(wav)
    shared, _ = read_wav(grid_dir / "bbaf3s.wav")
    assert rate == 16000 and abs(len(ours) - len(shared)) < 160
    n = min(len(ours), len(shared))
    assert np.corrcoef(ours[:n], shared[:n])[0, 1] > 0.99  # the same audio, in sync


needs_tracker = pytest.mark.skipif(
    not tracker_available(),
    reason="MediaPipe face mesh not installed (pip install 'dam_live[track]' or .ci/setup-track)",
)


@needs_tracker
@pytest.mark.data
def test_tracker_on_a_real_video(grid_dir, tmp_path, capsys):
    video = grid_dir / "video" / "bbal8p.mpg"  # "bin blue at l eight please"
    out, wav = tmp_path / "bbal8p.track.csv", tmp_path / "bbal8p.wav"
    assert main(["track", str(video), "--out", str(out), "--audio", str(wav), "--no-progress"]) == 0
    assert "75 of 75 frames tracked" in capsys.readouterr().err
    times, lips = read_track_csv(out)
    assert len(times) == 75 and np.all(np.isfinite(lips))
    opening = lip_measures(lips)["lip_open"]

    def at_centres(phonemes):
        events = [e for e in read_phones(grid_dir / "bbal8p.TextGrid") if e.phoneme in phonemes]
        return np.array([opening[min(round((e.start + e.end) / 2 * 25), 74)] for e in events])

    vowels, closures = at_centres(OPEN_VOWELS), at_centres(BILABIALS)
    assert len(vowels) >= 2 and len(closures) >= 2
    assert np.median(vowels) > 4 * np.median(closures)
    assert closures.max() < 0.03  # lips shut on p/b/m (inter-ocular distances)
    # The head-fixed frame is that of the shared landmarks: the same lips, tracked again.
    from dam_live.video.keyshapes import load_lip_landmarks

    _, shared = load_lip_landmarks(grid_dir / "lip_landmarks.npz").utterance("bbal8p")
    assert np.median(np.linalg.norm(lips - shared, axis=2)) < 0.04
    shared_open = lip_measures(shared)["lip_open"]
    assert np.corrcoef(opening, shared_open)[0, 1] > 0.9
