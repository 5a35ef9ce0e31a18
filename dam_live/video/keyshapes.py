"""Key lip shapes: K real frames from which every frame is well reconstructed.

The seed paper's first step: "identify the representative key-lip-shapes
from a training video that are important for blend-shapes", for an artist
to model key faces from. Here a key shape is always an **exemplar**, a
frame that was really tracked (never an average), and the K exemplars are
chosen to minimise the cross-mapping error of :mod:`.crossmap`: the mean
squared distance of every frame to its best convex blend of the keys.
That is endmember extraction with real samples (as in hyperspectral
unmixing): the keys sit at the extremes of the lip-shape cloud (closed and
pressed, wide open, spread, rounded), which blends of interior cluster
centres (k-medoids) could never reach.

Search (:func:`select_keyshapes`), on a seeded random subsample of frames
(default 2000: consecutive frames are nearly identical, and a subsample
keeps the search to seconds):

1. Start from the frame nearest the mean shape (the rest pose, near enough).
2. Forward: add the frame with the largest guaranteed error decrease, the
   Frank-Wolfe bound ``sum_i max_a (2 a e_i.(c - x_i) - a^2 |c - x_i|^2)``
   over the frames i (e_i the residual, x_i the reconstruction, a in [0, 1]),
   computed for every candidate at once; re-solve all blends.
3. Swap: for each key in turn, remove it, find the best replacement by the
   same bound and keep the swap when the exact error falls; repeat until
   no swap helps (at most ``swap_passes`` rounds).

Candidates exclude the 0.5 % of frames farthest from the median shape (the
tracking glitches a farthest-point search would otherwise pick first).

Choosing K (:func:`choose_k`): the held-out reconstruction error falls
steeply with K, then slowly, once the keys start to model the tracker's
jitter rather than the lips. K is the smallest value whose held-out RMS
error is at most ``noise_factor`` (default 2) times the tracking noise,
estimated from the frames themselves (:func:`tracking_noise`: the RMS
second difference of consecutive frames over sqrt(6), which is the noise's
standard deviation for white noise and an upper bound with real motion).
On the shared GRID landmarks that is K = 7 (noise 0.0024 inter-ocular
distances; 93 % of the variance explained).

Labels: each key gets the phonemes in which it is most active, the mean
of its cross-mapped weight over the frames of each phoneme (phonemes with
at least ``min_phoneme_frames`` frames), from the TextGrids of the
utterances.

File format (JSON, ``"format": "dam_live.keyshapes"``, version 1)::

    {"format": "dam_live.keyshapes", "version": 1,
     "frame": "head-fixed, x right, y up, z towards the camera, inter-ocular distances",
     "landmark_ids": [0, 13, ...40],
     "keys": [{"name": "Key1", "uid": "bbaf3s", "frame": 12, "time": 0.48,
               "phoneme": "sil", "usage": 0.31,
               "top_phonemes": [["sil", 0.62], ["M", 0.40], ["B", 0.38]],
               "lips": [[x, y, z], ...40]}, ...],
     "curve": [{"k": 1, "rms": 0.011, "unexplained": 0.6}, ...],
     "reconstruction": {"rms": ..., "unexplained": ..., "frames": N},
     "settings": {...}}
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError
from ..io.textgrid import read_phones
from .crossmap import crossmap, reconstruct, reconstruction_error, signal_names, solve_simplex
from .track import INNER_LIP, LIP_LANDMARK_IDS, OUTER_LIP, read_track_csv

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "LipFrames",
    "load_lip_landmarks",
    "load_tracked",
    "frame_phonemes",
    "select_keyshapes",
    "reconstruction_curve",
    "choose_k",
    "tracking_noise",
    "KeyShapes",
    "find_keyshapes",
    "label_keys",
    "load_keyshapes",
    "draw_sheet",
]

logger = logging.getLogger(__name__)

FORMAT_NAME = "dam_live.keyshapes"
FORMAT_VERSION = 1
_FRAME_TEXT = "head-fixed, x right, y up, z towards the camera, inter-ocular distances"
_N_LIPS = len(LIP_LANDMARK_IDS)


# --- frames ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LipFrames:
    """Lip shapes of the frames of several utterances.

    Attributes
    ----------
    lips : np.ndarray [shape=(N, 40, 3), float64]
        Head-fixed lip landmarks (inter-ocular distances); NaN rows for
        frames that were not tracked.
    times : np.ndarray [shape=(N,), seconds from the start of each utterance]
    uids : tuple of str, one per utterance
    offsets : np.ndarray [shape=(U + 1,), int]
        Utterance u is ``lips[offsets[u]:offsets[u + 1]]``.
    """

    lips: np.ndarray
    times: np.ndarray
    uids: tuple[str, ...]
    offsets: np.ndarray

    def __post_init__(self) -> None:
        if self.lips.ndim != 3 or self.lips.shape[1:] != (_N_LIPS, 3):
            raise DataError(f"lips: expected shape (N, {_N_LIPS}, 3), got {self.lips.shape}")
        if len(self.offsets) != len(self.uids) + 1 or self.offsets[0] != 0 or self.offsets[-1] != len(self.lips):
            raise DataError("offsets do not match the utterances and frames")
        if np.any(np.diff(self.offsets) < 0) or self.times.shape != (len(self.lips),):
            raise DataError("offsets must not decrease, and there must be one time per frame")

    @property
    def n_frames(self) -> int:
        return len(self.lips)

    def valid(self) -> np.ndarray:
        """bool [shape=(N,)]: frames with all landmarks finite."""
        return np.all(np.isfinite(self.lips), axis=(1, 2))

    def frame_utterance(self) -> np.ndarray:
        """int [shape=(N,)]: the utterance index of every frame."""
        return np.repeat(np.arange(len(self.uids)), np.diff(self.offsets))

    def frame_index(self) -> np.ndarray:
        """int [shape=(N,)]: every frame's index within its utterance."""
        return np.arange(self.n_frames) - np.repeat(self.offsets[:-1], np.diff(self.offsets))

    def utterance(self, uid: str) -> tuple[np.ndarray, np.ndarray]:
        """(times, lips) of one utterance."""
        u = self.uids.index(uid)
        part = slice(self.offsets[u], self.offsets[u + 1])
        return self.times[part], self.lips[part]

    def subset(self, uids: Iterable[str]) -> LipFrames:
        """The utterances *uids* (in this object's order)."""
        wanted = set(uids)
        keep = [u for u, uid in enumerate(self.uids) if uid in wanted]
        parts = [slice(self.offsets[u], self.offsets[u + 1]) for u in keep]
        lengths = [p.stop - p.start for p in parts]
        return LipFrames(
            lips=np.concatenate([self.lips[p] for p in parts]) if parts else self.lips[:0],
            times=np.concatenate([self.times[p] for p in parts]) if parts else self.times[:0],
            uids=tuple(self.uids[u] for u in keep),
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        )


def load_lip_landmarks(path: str | os.PathLike, *, fps: float | None = None) -> LipFrames:
    """Read a lip landmark archive such as ``grid-s1/lip_landmarks.npz``.

    Arrays ``uid`` (U,), ``frame_offsets`` (U+1,), ``lip_landmark_ids``
    (40,) and ``lips`` (N, 40, 3). Frame i of an utterance is at i / fps;
    *fps* defaults to the ``"fps"`` of a ``dataset.json`` beside the file.

    Raises
    ------
    DataError
        Missing file or arrays, other landmark ids, no frame rate.
    """
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise DataError(f"{path}: cannot read the landmark archive: {error}") from None
    with archive:
        missing = [k for k in ("uid", "frame_offsets", "lip_landmark_ids", "lips") if k not in archive.files]
        if missing:
            raise DataError(f"{path}: missing array(s) {', '.join(missing)}")
        ids = tuple(int(i) for i in archive["lip_landmark_ids"])
        if ids != LIP_LANDMARK_IDS:
            raise DataError(f"{path}: lip_landmark_ids differ from the 40 MediaPipe lip landmarks dam_live uses")
        lips = np.asarray(archive["lips"], dtype=np.float64)
        offsets = np.asarray(archive["frame_offsets"], dtype=np.int64)
        uids = tuple(str(u) for u in archive["uid"])
    if fps is None:
        meta = path.parent / "dataset.json"
        try:
            fps = float(json.loads(meta.read_text(encoding="utf-8"))["fps"])
        except (OSError, ValueError, KeyError, TypeError):
            raise DataError(f"{path}: no frame rate: pass fps= (no readable 'fps' in {meta})") from None
    if not fps > 0:
        raise DataError(f"{path}: fps must be > 0, got {fps!r}")
    frames = LipFrames(lips=lips, times=np.zeros(len(lips)), uids=uids, offsets=offsets)
    return LipFrames(lips=lips, times=frames.frame_index() / fps, uids=uids, offsets=offsets)


def _track_uid(path: Path) -> str:
    name = path.name
    for suffix in (".track.csv", ".csv"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def load_tracked(paths: Iterable[str | os.PathLike]) -> LipFrames:
    """Read track CSVs (from ``dam-live track``); the uid is the name without ``.track.csv``.

    Folders are searched for ``*.track.csv``.
    """
    files: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            files.extend(sorted(path.glob("*.track.csv")))
        else:
            files.append(path)
    if not files:
        raise DataError("no track CSV files given (folders are searched for *.track.csv)")
    uids, times, lips = [], [], []
    for path in files:
        t, l = read_track_csv(path)
        uid = _track_uid(path)
        if uid in uids:
            raise DataError(f"{path}: utterance id {uid!r} given twice")
        uids.append(uid)
        times.append(t)
        lips.append(l)
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in times])]).astype(np.int64)
    return LipFrames(np.concatenate(lips), np.concatenate(times), tuple(uids), offsets)


def frame_phonemes(frames: LipFrames, folders: Sequence[str | os.PathLike]) -> list[str | None]:
    """The phoneme at every frame's time, from ``<uid>.TextGrid`` files.

    Parameters
    ----------
    frames : LipFrames
    folders : sequence of path-like
        Searched in order for each utterance's TextGrid.

    Returns
    -------
    list of (str or None), one per frame; None where the utterance has no
    TextGrid or the frame lies outside its phones.
    """
    labels: list[str | None] = [None] * frames.n_frames
    missing = 0
    for u, uid in enumerate(frames.uids):
        grid = next((Path(f) / f"{uid}.TextGrid" for f in folders if (Path(f) / f"{uid}.TextGrid").is_file()), None)
        if grid is None:
            missing += 1
            continue
        events = read_phones(grid)
        starts = np.array([e.start for e in events])
        ends = np.array([e.end for e in events])
        for i in range(frames.offsets[u], frames.offsets[u + 1]):
            j = int(np.searchsorted(starts, frames.times[i], side="right")) - 1
            if 0 <= j < len(events) and frames.times[i] < ends[j]:
                labels[i] = events[j].phoneme
    if missing:
        logger.info("%d of %d utterances have no TextGrid: their frames are unlabelled", missing, len(frames.uids))
    return labels


# --- the search ---------------------------------------------------------------------------


def _gains(frames: np.ndarray, recon: np.ndarray, candidates: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Frank-Wolfe lower bound of the total squared-error decrease per candidate."""
    residual = frames - recon
    e_dot_x = np.einsum("ij,ij->i", residual, recon)[:, None]
    x_norm = np.einsum("ij,ij->i", recon, recon)[:, None]
    total = np.empty(len(candidates))
    for start in range(0, len(candidates), chunk):
        cand = frames[candidates[start : start + chunk]]
        p = residual @ cand.T - e_dot_x
        q = np.einsum("ij,ij->i", cand, cand)[None, :] - 2.0 * recon @ cand.T + x_norm
        np.maximum(q, 1e-18, out=q)
        alpha = np.clip(p / q, 0.0, 1.0)
        total[start : start + chunk] = (alpha * (2.0 * p - alpha * q)).sum(0)
    return total


@dataclass
class _Search:
    frames: np.ndarray  # (n, D)
    pool: np.ndarray  # candidate indices
    iterations: int
    max_candidates: int
    rng: np.random.Generator

    def solve(self, keys: list[int], initial: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        weights, squared = solve_simplex(self.frames[keys], self.frames, iterations=self.iterations, initial=initial)
        return weights, float(squared.mean())

    def candidates(self, recon: np.ndarray) -> np.ndarray:
        """The pool, or when it is large its worst-reconstructed half plus a random half."""
        if len(self.pool) <= self.max_candidates:
            return self.pool
        residual = ((self.frames[self.pool] - recon[self.pool]) ** 2).sum(1)
        half = self.max_candidates // 2
        worst = self.pool[np.argsort(-residual, kind="stable")[:half]]
        others = np.setdiff1d(self.pool, worst)
        return np.concatenate([worst, self.rng.choice(others, self.max_candidates - half, replace=False)])

    def best_addition(self, keys: list[int], weights: np.ndarray) -> int:
        recon = weights @ self.frames[keys]
        candidates = self.candidates(recon)
        gains = _gains(self.frames, recon, candidates)
        gains[np.isin(candidates, keys)] = -np.inf
        return int(candidates[int(np.argmax(gains))])


def _candidate_pool(frames: np.ndarray, percentile: float) -> np.ndarray:
    distance = ((frames - np.median(frames, axis=0)) ** 2).sum(1)
    return np.flatnonzero(distance <= np.percentile(distance, percentile))


def select_keyshapes(
    frames: np.ndarray,
    k: int,
    *,
    swap_passes: int = 3,
    candidate_percentile: float = 99.5,
    iterations: int = 60,
    start: Sequence[int] | None = None,
    max_candidates: int = 600,
    seed: int = 0,
) -> tuple[list[int], float]:
    """Indices of *k* exemplar frames that reconstruct *frames* best (greedy + swap).

    Parameters
    ----------
    frames : np.ndarray [shape=(n, D)], finite
        Flattened lip shapes (a subsample: the cost grows with n squared).
    k : int, 1 <= k <= n
    swap_passes : int, default 3
        Rounds of one-for-one swaps after the forward search (0: greedy only).
    candidate_percentile : float, default 99.5
        Only frames within this percentile of distance to the median shape
        can become keys.
    iterations : int, default 60
        Solver iterations per evaluation.
    start : sequence of int, optional
        Keys to start from (a greedy prefix); the forward search extends them.
    max_candidates : int, default 600
        Candidates scored per step: the whole pool when smaller, else the
        worst-reconstructed half of this many plus a seeded random half.
    seed : int, default 0

    Returns
    -------
    indices : list of int, the keys in the order they were chosen
    cost : float, mean squared reconstruction error per frame (sum over D)
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 2 or not np.all(np.isfinite(frames)):
        raise DataError("frames: expected a finite (n, D) array")
    if not 1 <= k <= len(frames):
        raise ConfigError(f"k must be between 1 and the number of frames ({len(frames)}), got {k}")
    search = _Search(
        frames, _candidate_pool(frames, candidate_percentile), iterations, max_candidates, np.random.default_rng(seed)
    )
    if len(search.pool) < k:
        search.pool = np.arange(len(frames))
    keys = list(start) if start else [int(np.argmin(((frames - frames.mean(0)) ** 2).sum(1)))]
    keys = keys[:k]
    weights, cost = search.solve(keys)
    while len(keys) < k:
        keys.append(search.best_addition(keys, weights))
        weights, cost = search.solve(keys, np.hstack([weights, np.zeros((len(frames), 1))]))
    for _ in range(swap_passes if k > 1 else 0):
        improved = False
        for j in range(k):
            rest = keys[:j] + keys[j + 1 :]
            rest_weights, _ = search.solve(rest, np.delete(weights, j, axis=1))
            candidate = search.best_addition(rest, rest_weights)
            if candidate == keys[j]:
                continue
            trial = rest[:j] + [candidate] + rest[j:]
            trial_weights, trial_cost = search.solve(trial, np.insert(rest_weights, j, 0.0, axis=1))
            if trial_cost < cost * (1.0 - 1e-6):
                keys, weights, cost, improved = trial, trial_weights, trial_cost, True
        if not improved:
            break
    return keys, cost


def _principal_scores(frames: np.ndarray, *, keep: float) -> np.ndarray:
    """*frames* in the principal components holding *keep* of their variance."""
    centred = frames - frames.mean(0)
    _, values, axes = np.linalg.svd(centred, full_matrices=False)
    share = np.cumsum(values**2) / max(float((values**2).sum()), 1e-300)
    count = int(np.searchsorted(share, keep) + 1)
    return centred @ axes[:count].T


def _split_sample(
    valid: np.ndarray, subsample: int, evaluation: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint seeded subsamples of valid frames: one to search on, one to score on."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(np.flatnonzero(valid))
    search = np.sort(order[:subsample])
    rest = order[subsample:]
    score = np.sort(rest[:evaluation]) if len(rest) else search
    return search, score


def reconstruction_curve(
    frames: np.ndarray,
    ks: Sequence[int],
    *,
    evaluation: np.ndarray | None = None,
    swap_passes: int = 2,
    candidate_percentile: float = 99.5,
    iterations: int = 60,
    keep_variance: float = 0.999,
    target_rms: float | None = None,
    beyond: int = 2,
) -> list[dict[str, Any]]:
    """Reconstruction error against K.

    Parameters
    ----------
    frames : np.ndarray [shape=(n, D)]
        The search subsample.
    ks : sequence of int, increasing
    evaluation : np.ndarray [shape=(m, D)], optional
        Frames to score on (held out from the search); default *frames*.
    keep_variance : float, default 0.999
        The search runs on the principal components that hold this share
        of the frames' variance (distances change by at most the rest);
        the scores use all D numbers.
    target_rms : float, optional
        Stop *beyond* values of K after the first whose rms reaches it.
    beyond : int, default 2

    Returns
    -------
    list of dict
        ``{"k", "rms", "unexplained", "indices"}`` per K; rms in
        inter-ocular distances over landmarks and axes, indices into
        *frames*.
    """
    frames = np.asarray(frames, dtype=np.float64)
    scored = frames if evaluation is None else np.asarray(evaluation, dtype=np.float64)
    spread = float(((scored - scored.mean(0)) ** 2).sum(1).mean())
    reduced = _principal_scores(frames, keep=keep_variance)
    curve = []
    previous: list[int] = []
    for k in sorted(set(int(k) for k in ks)):
        keys, _ = select_keyshapes(
            reduced, k, swap_passes=swap_passes, candidate_percentile=candidate_percentile,
            iterations=iterations, start=previous,
        )  # fmt: skip
        previous = keys
        _, squared = solve_simplex(frames[keys], scored, iterations=2 * iterations)
        error = float(squared.mean())
        curve.append(
            {
                "k": k,
                "rms": math.sqrt(error / frames.shape[1]),
                "unexplained": error / spread if spread > 0 else math.nan,
                "indices": [int(i) for i in keys],
            }
        )
        reached = [c for c in curve if target_rms is not None and c["rms"] <= target_rms]
        if reached and k >= reached[0]["k"] + beyond:
            break
    return curve


def tracking_noise(frames: LipFrames) -> float:
    """An upper bound of the landmark noise, inter-ocular distances.

    ``sqrt(mean(d2**2) / 6)`` over the second differences d2 of every three
    consecutive tracked frames of an utterance: for white noise of standard
    deviation s, d2 has variance 6 s**2; real motion only adds to it.
    Returns NaN when no utterance has three consecutive tracked frames.
    """
    valid = frames.valid()
    flat = frames.lips.reshape(frames.n_frames, -1)
    total, count = 0.0, 0
    for u in range(len(frames.uids)):
        a, b = int(frames.offsets[u]), int(frames.offsets[u + 1])
        if b - a < 3:
            continue
        x, ok = flat[a:b], valid[a:b]
        both = ok[2:] & ok[1:-1] & ok[:-2]
        d2 = (x[2:] - 2.0 * x[1:-1] + x[:-2])[both]
        total += float((d2**2).sum())
        count += d2.size
    return math.sqrt(total / count / 6.0) if count else math.nan


def choose_k(curve: Sequence[Mapping[str, Any]], target_rms: float) -> int:
    """The smallest K of *curve* whose ``rms`` is at most *target_rms* (else the largest K).

    Parameters
    ----------
    curve : sequence of dict with ``"k"`` and ``"rms"``, K increasing
    target_rms : float, inter-ocular distances
    """
    if not curve:
        raise ConfigError("choose_k: empty curve")
    for entry in curve:
        if entry["rms"] <= target_rms:
            return int(entry["k"])
    logger.warning(
        "no K up to %d reaches the target error %.5f: taking K = %d", curve[-1]["k"], target_rms, curve[-1]["k"]
    )
    return int(curve[-1]["k"])


# --- the result ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class KeyShapes:
    """K key lip shapes, each a real frame.

    Attributes
    ----------
    names : tuple of str, ``Key1..KeyK`` (the signal channel names)
    lips : np.ndarray [shape=(K, 40, 3)], head-fixed, inter-ocular distances
    sources : tuple of dict, per key ``{"uid", "frame", "time", "phoneme"}``
    top_phonemes : tuple of list, per key ``[(phoneme, mean weight), ...]``
    usage : np.ndarray [shape=(K,)], mean cross-mapped weight over all frames
    curve : list of dict, the K sweep (``k``, ``rms``, ``unexplained``)
    reconstruction : dict, the error of all frames with these keys
    settings : dict, how they were found
    """

    names: tuple[str, ...]
    lips: np.ndarray
    sources: tuple[dict, ...]
    top_phonemes: tuple[list, ...] = ()
    usage: np.ndarray | None = None
    curve: list = field(default_factory=list)
    reconstruction: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    @property
    def k(self) -> int:
        return len(self.names)

    def to_dict(self) -> dict[str, Any]:
        keys = []
        for i, name in enumerate(self.names):
            entry = {"name": name, **self.sources[i]}
            if self.usage is not None:
                entry["usage"] = round(float(self.usage[i]), 5)
            if self.top_phonemes:
                entry["top_phonemes"] = [[p, round(float(w), 4)] for p, w in self.top_phonemes[i]]
            entry["lips"] = np.round(self.lips[i], 6).tolist()
            keys.append(entry)
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "frame": _FRAME_TEXT,
            "landmark_ids": list(LIP_LANDMARK_IDS),
            "keys": keys,
            "curve": [{k: v for k, v in c.items() if k != "indices"} for c in self.curve],
            "reconstruction": self.reconstruction,
            "settings": self.settings,
        }

    def save(self, path: str | os.PathLike) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")


def load_keyshapes(path: str | os.PathLike) -> KeyShapes:
    """Read a key-shape file written by :meth:`KeyShapes.save`.

    Raises
    ------
    DataError
        Unreadable file, another format or version, malformed keys.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise DataError(f"{path}: cannot read: {error.strerror or error}") from None
    except json.JSONDecodeError as error:
        raise DataError(f"{path}: not valid JSON (line {error.lineno}: {error.msg})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise DataError(f"{path}: not a dam_live key-shape file (format {FORMAT_NAME!r})")
    if data.get("version") != FORMAT_VERSION:
        raise DataError(f"{path}: version {data.get('version')!r}; this dam_live reads version {FORMAT_VERSION}")
    if tuple(data.get("landmark_ids", ())) != LIP_LANDMARK_IDS:
        raise DataError(f"{path}: landmark_ids differ from the 40 MediaPipe lip landmarks")
    keys = data.get("keys")
    if not isinstance(keys, list) or not keys:
        raise DataError(f"{path}: keys: expected a non-empty list")
    shapes, names_list = [], []
    for number, entry in enumerate(keys, start=1):
        where = f"{path}: keys[{number}]"
        if not isinstance(entry, dict) or "lips" not in entry or "name" not in entry:
            raise DataError(f"{where}: expected an object with 'name' and 'lips'")
        try:
            shape = np.array(entry["lips"], dtype=np.float64)
        except (TypeError, ValueError):
            shape = np.zeros(0)
        if shape.shape != (_N_LIPS, 3) or not np.all(np.isfinite(shape)):
            raise DataError(f"{where}: lips: expected {_N_LIPS} finite [x, y, z] landmarks")
        shapes.append(shape)
        names_list.append(str(entry["name"]))
    lips, names = np.array(shapes), tuple(names_list)
    if len(set(names)) != len(names):
        raise DataError(f"{path}: keys: names must be unique")
    source_keys = ("uid", "frame", "time", "phoneme")
    sources = tuple({s: k.get(s) for s in source_keys} for k in keys)
    top = tuple([tuple(p) for p in k.get("top_phonemes", [])] for k in keys)
    usage = np.array([k.get("usage", math.nan) for k in keys], dtype=np.float64)
    return KeyShapes(
        names=names,
        lips=lips,
        sources=sources,
        top_phonemes=top,
        usage=usage,
        curve=list(data.get("curve", [])),
        reconstruction=dict(data.get("reconstruction", {})),
        settings=dict(data.get("settings", {})),
    )


def label_keys(
    weights: np.ndarray, phonemes: Sequence[str | None], *, top: int = 3, min_phoneme_frames: int = 20
) -> tuple[list[list[tuple[str, float]]], dict[str, list[float]]]:
    """The phonemes each key is most active in.

    Parameters
    ----------
    weights : np.ndarray [shape=(N, K)], cross-mapped weights (NaN rows ignored)
    phonemes : sequence of (str or None), one per frame
    top : int, default 3
    min_phoneme_frames : int, default 20
        Phonemes with fewer labelled frames are not ranked.

    Returns
    -------
    top_phonemes : list (per key) of [(phoneme, mean weight)], best first
    table : dict phoneme -> mean weight per key
    """
    weights = np.asarray(weights, dtype=np.float64)
    by_phoneme: dict[str, list[int]] = defaultdict(list)
    for i, label in enumerate(phonemes):
        if label is not None and np.all(np.isfinite(weights[i])):
            by_phoneme[label].append(i)
    table = {
        p: weights[rows].mean(0).tolist() for p, rows in sorted(by_phoneme.items()) if len(rows) >= min_phoneme_frames
    }
    ranked = []
    for k in range(weights.shape[1]):
        order = sorted(table.items(), key=lambda item: -item[1][k])[:top]
        ranked.append([(p, float(w[k])) for p, w in order])
    return ranked, table


def find_keyshapes(
    frames: LipFrames,
    *,
    k: int | str = "auto",
    k_values: Sequence[int] = tuple(range(1, 17)),
    phonemes: Sequence[str | None] | None = None,
    subsample: int = 2000,
    evaluation: int = 8000,
    seed: int = 0,
    swap_passes: int = 2,
    noise_factor: float = 2.0,
    candidate_percentile: float = 99.5,
    progress: bool = False,
) -> tuple[KeyShapes, np.ndarray]:
    """Find K key shapes in *frames* and cross-map every frame onto them.

    Parameters
    ----------
    frames : LipFrames
    k : int or "auto", default "auto"
        The number of keys, or "auto": the smallest K of *k_values* whose
        held-out error is at most ``noise_factor * tracking_noise(frames)``
        (the sweep stops two values beyond it). With an int the curve
        covers *k_values* up to k (for the report).
    k_values : sequence of int, default 1..16
    phonemes : sequence of (str or None), optional
        Per-frame phoneme labels (:func:`frame_phonemes`) for the labels.
    subsample, evaluation : int, default 2000 and 8000
        Frames searched on, and other frames scoring the curve.
    seed : int, default 0
    swap_passes, candidate_percentile : see :func:`select_keyshapes`
    noise_factor : float, default 2
    progress : bool
        Log each K of the sweep at INFO level.

    Returns
    -------
    keyshapes : KeyShapes
    weights : np.ndarray [shape=(N, K)], the exact cross-mapping of every frame
    """
    valid = frames.valid()
    if valid.sum() < 2:
        raise DataError("fewer than two tracked frames: nothing to choose key shapes from")
    if isinstance(k, str) and k != "auto":
        raise ConfigError(f"k must be a number or 'auto', got {k!r}")
    if not isinstance(k, str) and k < 1:
        raise ConfigError(f"k must be at least 1, got {k}")
    flat = frames.lips.reshape(frames.n_frames, -1)
    search_rows, score_rows = _split_sample(valid, subsample, evaluation, seed)
    ks = sorted(set(int(v) for v in k_values if v <= len(search_rows)))
    if not isinstance(k, str):
        ks = sorted(set([v for v in ks if v <= k] + [int(k)]))
    if not ks or (not isinstance(k, str) and k > len(search_rows)):
        raise ConfigError(f"k must be at most the number of frames searched ({len(search_rows)})")
    noise = tracking_noise(frames)
    target = noise_factor * noise if math.isfinite(noise) else 0.0
    curve = reconstruction_curve(
        flat[search_rows], ks, evaluation=flat[score_rows], swap_passes=swap_passes,
        candidate_percentile=candidate_percentile, target_rms=target if k == "auto" else None,
    )  # fmt: skip
    for entry in curve:
        if progress:
            logger.info("K=%d: held-out rms %.5f, unexplained %.3f", entry["k"], entry["rms"], entry["unexplained"])
    chosen = choose_k(curve, target) if k == "auto" else int(k)
    entry = next(c for c in curve if c["k"] == chosen)
    rows = search_rows[entry["indices"]]
    keys = frames.lips[rows]
    mapped = crossmap(frames.lips, keys)
    error = reconstruction_error(frames.lips, reconstruct(mapped.weights, keys))  # NaN rows skipped
    utterance, index = frames.frame_utterance(), frames.frame_index()
    sources = tuple(
        {
            "uid": frames.uids[utterance[r]],
            "frame": int(index[r]),
            "time": round(float(frames.times[r]), 6),
            "phoneme": phonemes[r] if phonemes is not None else None,
        }
        for r in rows
    )
    top: tuple = ()
    if phonemes is not None:
        ranked, _ = label_keys(mapped.weights, phonemes)
        top = tuple(ranked)
    usage = np.nanmean(mapped.weights, axis=0)
    settings = {
        "k": chosen,
        "k_rule": "auto" if k == "auto" else "given",
        "noise_factor": noise_factor,
        "tracking_noise": round(noise, 6) if math.isfinite(noise) else None,
        "target_rms": round(target, 6),
        "subsample": len(search_rows),
        "evaluation_frames": len(score_rows),
        "seed": seed,
        "swap_passes": swap_passes,
        "candidate_percentile": candidate_percentile,
        "utterances": len(frames.uids),
        "frames": int(frames.n_frames),
        "tracked_frames": int(valid.sum()),
    }
    result = KeyShapes(
        names=signal_names(chosen),
        lips=keys,
        sources=sources,
        top_phonemes=top,
        usage=usage,
        curve=curve,
        reconstruction=error,
        settings=settings,
    )
    return result, mapped.weights


# --- the sheet -------------------------------------------------------------------------------


def draw_sheet(
    keyshapes: KeyShapes,
    path: str | os.PathLike,
    *,
    reference: np.ndarray | None = None,
    columns: int = 4,
    title: str | None = None,
) -> Path:
    """Draw the key shapes as a PNG sheet an artist can model key faces from.

    Each panel shows the key's lip contours from the front (x, y: outer lip
    thick, inner lip thin) and, to its right, the lip profile from the side
    (z, y: corner to the outer and inner midline of each lip; camera to the
    right), over a reference shape in grey (default: the key shapes'
    mean), with the key's name, the phonemes it is most active in and the
    frame it was taken from.

    Parameters
    ----------
    keyshapes : KeyShapes
    path : path-like, the PNG to write
    reference : np.ndarray [shape=(40, 3)], optional
    columns : int, default 4
    title : str, optional
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = {lm: i for i, lm in enumerate(LIP_LANDMARK_IDS)}
    outer = [pos[i] for i in OUTER_LIP] + [pos[OUTER_LIP[0]]]
    inner = [pos[i] for i in INNER_LIP] + [pos[INNER_LIP[0]]]
    lips = keyshapes.lips
    reference = lips.mean(0) if reference is None else np.asarray(reference, dtype=np.float64)
    k = keyshapes.k
    columns = max(1, min(columns, k))
    rows = math.ceil(k / columns)
    everything = np.concatenate([lips, reference[None]])
    x_mid = (everything[..., 0].max() + everything[..., 0].min()) / 2
    y_mid = (everything[..., 1].max() + everything[..., 1].min()) / 2
    z_mid = (everything[..., 2].max() + everything[..., 2].min()) / 2
    half = 0.55 * max(np.ptp(everything[..., 0]), np.ptp(everything[..., 1]))
    z_half = 0.55 * max(np.ptp(everything[..., 2]), 0.3 * half)
    figure = plt.figure(figsize=(4.2 * columns, 2.9 * rows + (0.5 if title else 0)), dpi=110)
    grid = figure.add_gridspec(rows, 2 * columns, width_ratios=[3, 1] * columns, wspace=0.05, hspace=0.35)
    for i in range(k):
        r, c = divmod(i, columns)
        front = figure.add_subplot(grid[r, 2 * c])
        side = figure.add_subplot(grid[r, 2 * c + 1], sharey=front)
        front.plot(reference[outer, 0], reference[outer, 1], color="0.8", lw=1.2)
        front.plot(reference[inner, 0], reference[inner, 1], color="0.85", lw=0.8)
        front.plot(lips[i, outer, 0], lips[i, outer, 1], color="#b0303a", lw=2.2)
        front.plot(lips[i, inner, 0], lips[i, inner, 1], color="#5a1a20", lw=1.2)
        for shape, colour, width in ((reference, "0.8", 1.2), (lips[i], "#b0303a", 2.0)):
            corner = (shape[pos[61]] + shape[pos[291]]) / 2
            for a, b in ((0, 13), (17, 14)):  # upper lip, lower lip: outer and inner midline points
                profile = np.array([corner, shape[pos[a]], shape[pos[b]], corner])
                side.plot(profile[:, 2], profile[:, 1], color=colour, lw=width)
        for ax in (front, side):
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_aspect("equal", adjustable="box")
        front.set_xlim(x_mid - half, x_mid + half)
        front.set_ylim(y_mid - half * 0.8, y_mid + half * 0.8)
        side.set_xlim(z_mid - z_half, z_mid + z_half)
        side.set_xlabel("side", fontsize=7)
        labels = ""
        if keyshapes.top_phonemes and keyshapes.top_phonemes[i]:
            labels = "  " + " ".join(p for p, _ in keyshapes.top_phonemes[i])
        front.set_title(f"{keyshapes.names[i]}{labels}", fontsize=11, loc="left", fontweight="bold")
        source = keyshapes.sources[i]
        where = f"{source.get('uid')} frame {source.get('frame')} ({source.get('time', 0):.2f} s"
        where += f", {source['phoneme']})" if source.get("phoneme") else ")"
        if keyshapes.usage is not None and math.isfinite(float(keyshapes.usage[i])):
            where += f"  use {100 * float(keyshapes.usage[i]):.0f}%"
        front.set_xlabel(where, fontsize=7)
    if title:
        figure.suptitle(title, fontsize=12)
    path = Path(path)
    figure.savefig(path, bbox_inches="tight")
    plt.close(figure)
    return path
