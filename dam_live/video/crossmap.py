"""Cross-mapping: each frame's lip shape as a non-negative blend of key shapes.

A frame's lips y (the 40 landmarks flattened to D = 120 numbers) and K key
shapes s_1..s_K give K control signals w, the solution of::

    minimise  || sum_k w_k s_k - y ||^2 + a^2 (sum_k w_k - 1)^2   subject to  w >= 0

(:func:`crossmap`, scipy's ``nnls`` on the system stacked with the row
``a * 1``; a = ``affine_weight``, default 100, makes the sum 1 to within
about 1e-4 on tracked lips). The weights are a convex blend: with all of them on one key
the frame *is* that key, and a rig whose key faces are blend shapes made
from the same neutral gets back exactly the blend of its key faces,
whichever key face the artist took as the neutral — the signals stay in
[0, 1] as DAM training expects. ``affine_weight=0`` gives plain NNLS.

:func:`solve_simplex` solves the same problem with the sum exactly 1 for
many frames at once (accelerated projected gradient): the key-shape
search uses it to score thousands of candidate sets quickly; it agrees
with :func:`crossmap` to about 1e-4 of the residual.

The reconstruction error (:func:`reconstruction_error`) is the RMS over
frames, landmarks and axes of the difference, in inter-ocular distances,
and the share of the frames' variance (about their mean shape) left
unexplained.

Outputs
-------
- :func:`write_signals_csv`: a plain ``time, Key1, ..., KeyK`` CSV per
  utterance, the capture format ``dam-live train`` reads; failed frames
  (NaN lips) are left out, not invented.
- :func:`mapping_dict` / :func:`write_mapping`: which rig pose each key
  face is, in the format of :func:`dam_live.retarget.load_mapping`:
  ``{"targets": {"RigShape": {"Key3": 1.0}}}`` for a rig with one blend
  shape per key face, or ``{"targets": {"JawOpen": {"Key1": 0.05, "Key2":
  0.41, ...}}}`` when each key face is a pose of ARKit weights.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..io.livelink import read_capture_csv

__all__ = [
    "DEFAULT_AFFINE_WEIGHT",
    "CrossMap",
    "crossmap",
    "solve_simplex",
    "project_simplex",
    "reconstruct",
    "reconstruction_error",
    "signal_names",
    "write_signals_csv",
    "mapping_dict",
    "write_mapping",
    "arkit_poses",
    "MOUTH_PREFIXES",
]

#: ARKit shapes that speech moves (the "mouth" channel group of training).
MOUTH_PREFIXES = ("Jaw", "Mouth", "Cheek", "Tongue")

#: Weight of the sum-to-one row (see the module docstring).
DEFAULT_AFFINE_WEIGHT = 100.0


def _flat(shapes: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(shapes, dtype=np.float64)
    if array.ndim == 3:
        array = array.reshape(array.shape[0], -1)
    if array.ndim != 2 or array.shape[1] == 0:
        raise DataError(f"{name}: expected (N, 40, 3) lip shapes or (N, D) rows, got shape {array.shape}")
    return array


def signal_names(k: int) -> tuple[str, ...]:
    """Channel names of K key-shape signals: ``("Key1", ..., "KeyK")``."""
    return tuple(f"Key{i + 1}" for i in range(k))


@dataclass(frozen=True, eq=False)
class CrossMap:
    """Cross-mapped frames.

    Attributes
    ----------
    weights : np.ndarray [shape=(N, K), >= 0], NaN rows for frames with NaN lips
    residual : np.ndarray [shape=(N,)], RMS per frame over landmarks and axes
        (inter-ocular distances), NaN for those frames
    """

    weights: np.ndarray
    residual: np.ndarray


def crossmap(
    lips: np.ndarray, keys: np.ndarray, *, affine_weight: float = DEFAULT_AFFINE_WEIGHT
) -> CrossMap:
    """Each frame as a non-negative (near-convex) blend of the key shapes.

    Parameters
    ----------
    lips : np.ndarray [shape=(N, 40, 3) or (N, D)]
        Frames; rows with NaN give NaN weights.
    keys : np.ndarray [shape=(K, 40, 3) or (K, D)]
    affine_weight : float, default 100
        Weight of the sum-to-one row; 0 for plain NNLS.

    Returns
    -------
    CrossMap
    """
    from scipy.optimize import nnls

    frames, basis = _flat(lips, "lips"), _flat(keys, "keys")
    if frames.shape[1] != basis.shape[1]:
        raise DataError(f"lips have {frames.shape[1]} numbers per frame, the keys {basis.shape[1]}")
    if not np.all(np.isfinite(basis)):
        raise DataError("keys: contain NaN or infinite values")
    if not (math.isfinite(affine_weight) and affine_weight >= 0):
        raise ConfigError(f"affine_weight must be >= 0, got {affine_weight!r}")
    K, D = basis.shape
    system = np.vstack([basis.T, np.full((1, K), affine_weight)]) if affine_weight else basis.T
    weights = np.full((len(frames), K), np.nan)
    residual = np.full(len(frames), np.nan)
    good = np.all(np.isfinite(frames), axis=1)
    target = np.empty(system.shape[0])
    for i in np.flatnonzero(good):
        target[:D] = frames[i]
        if affine_weight:
            target[D] = affine_weight
        w, _ = nnls(system, target, maxiter=50 * K)
        weights[i] = w
        residual[i] = math.sqrt(float(((w @ basis - frames[i]) ** 2).mean()))
    return CrossMap(weights, residual)


def project_simplex(values: np.ndarray) -> np.ndarray:
    """Euclidean projection of each row onto the probability simplex.

    Parameters
    ----------
    values : np.ndarray [shape=(n, K)]

    Returns
    -------
    np.ndarray [shape=(n, K)], rows >= 0 summing to 1
    """
    values = np.asarray(values, dtype=np.float64)
    n, k = values.shape
    ordered = -np.sort(-values, axis=1)
    cumulative = np.cumsum(ordered, axis=1) - 1.0
    ranks = np.arange(1, k + 1)
    positive = ordered - cumulative / ranks > 0
    last = k - 1 - np.argmax(positive[:, ::-1], axis=1)  # last index where positive holds
    theta = cumulative[np.arange(n), last] / (last + 1)
    return np.maximum(values - theta[:, None], 0.0)


def solve_simplex(
    keys: np.ndarray,
    frames: np.ndarray,
    *,
    iterations: int = 200,
    initial: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Convex-blend weights of many frames at once (accelerated projected gradient).

    Parameters
    ----------
    keys : np.ndarray [shape=(K, D)]
    frames : np.ndarray [shape=(n, D)], finite
    iterations : int, default 200
    initial : np.ndarray [shape=(n, K)], optional
        A warm start (projected onto the simplex first).

    Returns
    -------
    weights : np.ndarray [shape=(n, K)], rows on the simplex
    squared_residual : np.ndarray [shape=(n,)], ``||w S - y||^2`` per frame
    """
    keys = np.asarray(keys, dtype=np.float64)
    frames = np.asarray(frames, dtype=np.float64)
    k = len(keys)
    # With weights summing to one, w S - y = w (S - m) - (y - m) for any m:
    # taking out the keys' mean removes the large shape all keys share, which
    # would otherwise make the problem badly conditioned (slow convergence).
    centre = keys.mean(0)
    keys, frames = keys - centre, frames - centre
    gram = keys @ keys.T
    cross = frames @ keys.T
    norms = np.einsum("ij,ij->i", frames, frames)
    step = 1.0 / max(float(np.linalg.eigvalsh(gram)[-1]), 1e-12)
    weights = np.full((len(frames), k), 1.0 / k) if initial is None else project_simplex(initial)
    if k > 1:
        momentum, t = weights.copy(), 1.0
        for _ in range(iterations):
            new = project_simplex(momentum - step * (momentum @ gram - cross))
            # Adaptive restart (O'Donoghue and Candes 2015), per frame: drop
            # the momentum of rows where it points uphill.
            uphill = np.einsum("ij,ij->i", momentum - new, new - weights) > 0
            t_next = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
            momentum = new + ((t - 1.0) / t_next) * (new - weights)
            momentum[uphill] = new[uphill]
            weights, t = new, t_next
    squared = norms - 2.0 * np.einsum("ij,ij->i", weights, cross) + np.einsum("ij,jk,ik->i", weights, gram, weights)
    return weights, np.maximum(squared, 0.0)


def reconstruct(weights: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Blended shapes [shape=(N, 40, 3)] (or (N, D) for flat keys) from weights [shape=(N, K)]."""
    keys = np.asarray(keys, dtype=np.float64)
    flat = np.asarray(weights, dtype=np.float64) @ keys.reshape(len(keys), -1)
    return flat.reshape((len(flat), *keys.shape[1:]))


def reconstruction_error(lips: np.ndarray, reconstructed: np.ndarray) -> dict[str, float]:
    """How well *reconstructed* matches *lips*, over frames without NaN.

    Returns
    -------
    dict
        ``rms`` (inter-ocular distances, over frames, landmarks and axes),
        ``unexplained`` (residual sum of squares / sum of squares about the
        frames' mean shape), ``frames`` (how many were scored).
    """
    a, b = _flat(lips, "lips"), _flat(reconstructed, "reconstructed")
    good = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    a, b = a[good], b[good]
    if len(a) == 0:
        return {"rms": math.nan, "unexplained": math.nan, "frames": 0}
    residual = float(((a - b) ** 2).sum())
    spread = float(((a - a.mean(0)) ** 2).sum())
    return {
        "rms": math.sqrt(residual / a.size),
        "unexplained": residual / spread if spread > 0 else math.nan,
        "frames": len(a),
    }


def write_signals_csv(
    path: str | os.PathLike, times: np.ndarray, weights: np.ndarray, names: Sequence[str]
) -> int:
    """Write key-shape signals as a plain ``time, Key1, ...`` capture CSV.

    Rows with NaN weights (frames not tracked) are left out.

    Returns
    -------
    int
        Rows written.
    """
    times = np.asarray(times, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or times.shape != (len(weights),) or weights.shape[1] != len(names):
        raise DataError(
            f"{path}: times {times.shape}, weights {weights.shape} and {len(names)} names do not match"
        )
    good = np.all(np.isfinite(weights), axis=1) & np.isfinite(times)
    lines = [",".join(["time", *names])]
    for t, row in zip(times[good], weights[good]):
        lines.append(",".join([f"{t:.6f}", *(f"{v:.6f}" for v in row)]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return int(good.sum())


def mapping_dict(
    names: Sequence[str],
    *,
    rig_shapes: Sequence[str] | None = None,
    arkit_poses: Mapping[str, Mapping[str, float]] | None = None,
    minimum: float = 0.01,
    description: str = "",
) -> dict:
    """A retarget mapping (the format of :func:`dam_live.retarget.load_mapping`).

    Parameters
    ----------
    names : sequence of str
        The key-shape signal names (the model's channels), e.g. ``Key1..KeyK``.
    rig_shapes : sequence of str, optional
        The rig's blend shape for each key face, in order: target
        ``rig_shapes[k]`` = signal ``names[k]``. Default: the signal names.
    arkit_poses : mapping, optional
        Signal name -> ``{ARKit shape: weight}``, the pose each key face is;
        gives one target per ARKit shape, a weighted sum of the signals.
        Exclusive with *rig_shapes*.
    minimum : float, default 0.01
        ARKit weights below this are left out.
    description : str
    """
    if rig_shapes is not None and arkit_poses is not None:
        raise ConfigError("give rig_shapes or arkit_poses, not both")
    if arkit_poses is not None:
        targets: dict[str, dict[str, float]] = {}
        for name in names:
            for shape, value in (arkit_poses.get(name) or {}).items():
                if abs(value) >= minimum:
                    targets.setdefault(shape, {})[name] = round(float(value), 4)
        if not targets:
            raise ConfigError("arkit_poses: no weight reaches the minimum; nothing to map")
        kind = "each key face is a pose of ARKit weights"
    else:
        shapes = list(rig_shapes) if rig_shapes is not None else list(names)
        if len(shapes) != len(names):
            raise ConfigError(f"{len(names)} key faces but {len(shapes)} rig shape names")
        if len(set(shapes)) != len(shapes) or not all(shapes):
            raise ConfigError("rig shape names must be unique and non-empty")
        targets = {shape: {name: 1.0} for shape, name in zip(shapes, names)}
        kind = "each key face is one blend shape of the rig"
    return {
        "name": "key faces",
        "description": description or f"dam_live key-shape signals to rig: {kind}",
        "targets": targets,
        "clamp": [0.0, 1.0],
    }


def write_mapping(path: str | os.PathLike, mapping: Mapping) -> None:
    """Write a mapping dict as JSON."""
    Path(path).write_text(json.dumps(mapping, indent=1) + "\n", encoding="utf-8")


def arkit_poses(
    names: Sequence[str],
    sources: Sequence[Mapping],
    folders: Sequence[str | os.PathLike],
    *,
    prefixes: Sequence[str] = MOUTH_PREFIXES,
) -> dict[str, dict[str, float]]:
    """The ARKit weights of each key face, read from captures of its source frame.

    For a key taken from frame *f* of utterance *uid*, the capture
    ``<uid>.csv`` (Live Link Face or plain time CSV, first found in
    *folders*) gives the weights of its row nearest the key's time — on
    the shared GRID set these are MediaPipe's blend-shape scores of the
    very video frame the key lips came from.

    Parameters
    ----------
    names : sequence of str, the key-shape signal names
    sources : sequence of mapping, per key ``{"uid", "time"}`` (KeyShapes.sources)
    folders : sequence of path-like
    prefixes : sequence of str, default MOUTH_PREFIXES
        Only shapes whose names start with one of these are kept.

    Raises
    ------
    DataError
        A key's capture is missing, or more than half a frame away in time.
    """
    poses: dict[str, dict[str, float]] = {}
    for name, source in zip(names, sources):
        uid, when = source.get("uid"), source.get("time")
        path = next((Path(f) / f"{uid}.csv" for f in folders if (Path(f) / f"{uid}.csv").is_file()), None)
        if path is None or when is None:
            raise DataError(f"{name}: no capture {uid}.csv in {', '.join(map(str, folders))} for its ARKit pose")
        times, values, channels = read_capture_csv(path)
        row = int(np.argmin(np.abs(times - float(when))))
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
        if abs(times[row] - float(when)) > 0.5 * step + 1e-6:
            raise DataError(f"{path}: no frame at {when} s for {name} (nearest {times[row]:.3f} s)")
        poses[name] = {
            c: float(v) for c, v in zip(channels, values[row]) if any(c.startswith(p) for p in prefixes)
        }
    return poses
