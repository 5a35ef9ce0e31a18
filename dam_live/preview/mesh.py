"""A procedural cartoon head whose mouth moves with ARKit blend-shape weights.

Pure NumPy, no GL: :func:`build_face_mesh` returns a :class:`FaceMesh`
(rest positions and normals, per-vertex materials, triangles) plus one
morph target (position and normal deltas) per supported ARKit channel
(:data:`MORPH_CHANNELS`). The renderer uploads the deltas to a texture and
blends them in the vertex shader; :meth:`FaceMesh.blend` does the same sum
on the CPU (used to find the mouth on screen, and in tests).

Geometry (head units: the head is about 2 tall; +x is the viewer's right,
which is the face's own *left*, as in ARKit; +y up; +z towards the viewer):

* The skin, the lips and the mouth cavity are **one grid** in mouth-centred
  coordinates ``(lam, theta)``: ``theta`` goes round the mouth (0 = the
  face's left corner, pi/2 = top), ``lam >= 0`` is the distance from the
  lip seam over the skin (rings grow from a slit to circles and end in a
  pole at the back of the head), ``lam < 0`` the depth from the seam into
  the mouth (inner lip, then the dark cavity, ending in a pole). At rest the
  upper and lower seam vertices coincide, so a closed mouth is watertight.
* Teeth (two arches), tongue, eyes, lids, brows, nose, ears, hair, neck
  and shoulders are separate pieces.

Materials are ids in ``material`` (see ``MATERIAL_*``); ``params`` carry
what the fragment shader needs for crisp borders (lip mask, cavity depth,
tooth coordinate, iris angle).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import RenderError
from ..retarget import normalise_channel_name

__all__ = [
    "MORPH_CHANNELS",
    "MATERIAL_FACE",
    "MATERIAL_TEETH",
    "MATERIAL_TONGUE",
    "MATERIAL_EYE",
    "MATERIAL_LID",
    "MATERIAL_BROW",
    "MATERIAL_HAIR",
    "MATERIAL_SKIN",
    "MATERIAL_SHIRT",
    "FaceMesh",
    "MouthFrame",
    "build_face_mesh",
    "weights_to_morph_vector",
]

#: ARKit channels that have a morph target, in morph-index order.
MORPH_CHANNELS: tuple[str, ...] = (
    "JawOpen",
    "MouthClose",
    "MouthFunnel",
    "MouthPucker",
    "MouthSmileLeft",
    "MouthSmileRight",
    "MouthStretchLeft",
    "MouthStretchRight",
    "MouthRollLower",
    "MouthRollUpper",
    "MouthPressLeft",
    "MouthPressRight",
    "MouthLowerDownLeft",
    "MouthLowerDownRight",
    "MouthUpperUpLeft",
    "MouthUpperUpRight",
    "MouthShrugLower",
    "MouthShrugUpper",
    "MouthFrownLeft",
    "MouthFrownRight",
    "MouthDimpleLeft",
    "MouthDimpleRight",
    "MouthLeft",
    "MouthRight",
    "JawForward",
    "JawLeft",
    "JawRight",
    "CheekPuff",
    "TongueOut",
    "BrowInnerUp",
    "BrowDownLeft",
    "BrowDownRight",
    "BrowOuterUpLeft",
    "BrowOuterUpRight",
)

MATERIAL_FACE = 0  # skin + lips + mouth cavity grid (params: lip mask, cavity depth)
MATERIAL_TEETH = 1  # params: tooth coordinate, depth along the arch (0 front .. 1 back)
MATERIAL_TONGUE = 2  # params: (unused, depth 0 tip .. 1 root)
MATERIAL_EYE = 3  # params: cos(angle from gaze), unused
MATERIAL_LID = 4  # params: distance to the lid edge (0 at the edge), unused
MATERIAL_BROW = 5
MATERIAL_HAIR = 6
MATERIAL_SKIN = 7  # separate skin pieces (nose, ears, neck)
MATERIAL_SHIRT = 8

# --- proportions (head units) -------------------------------------------------
_HEAD_CENTER = np.array([0.0, 0.0, 0.0])
_HEAD_AXES = np.array([0.80, 1.04, 0.90])
_MOUTH_DIRECTION = np.array([0.0, -0.47, 0.88])
_MOUTH_HALF_WIDTH = 0.27  # arc units along the face
_N_THETA = 120  # columns round the mouth; even, so the seam is symmetric
_HINGE = np.array([0.0, -0.14, -0.22])  # jaw rotation axis (parallel to x)
_JAW_OPEN_ANGLE = math.radians(16.0)

# Skin rings: distance from the lip seam (dense on the lips, coarse behind).
_SKIN_LAMBDAS = np.array(
    [0.0, 0.004, 0.009, 0.015, 0.022, 0.03, 0.039, 0.049, 0.06, 0.072, 0.085, 0.099,
     0.114, 0.13, 0.148, 0.168, 0.19, 0.215, 0.245, 0.28, 0.32, 0.365, 0.415, 0.47,
     0.53, 0.6, 0.68, 0.77, 0.87, 0.98, 1.1, 1.24, 1.4, 1.58, 1.78, 2.0, 2.24, 2.5,
     2.75]
)
# Mouth cavity profile, going in from the seam: (depth, width factor, upper
# half-height, lower half-height, offset along the mouth normal). The first
# rows are the inner lip; the rest is the dark cavity closing in a pole.
_CAVITY = np.array(
    [
        # -lam   A      Bu     Bl     Z
        [0.000, 1.000, 0.000, 0.000, 0.000],
        [0.010, 0.990, 0.008, 0.008, -0.010],
        [0.022, 0.975, 0.018, 0.018, -0.020],
        [0.036, 0.960, 0.030, 0.030, -0.030],
        [0.052, 0.950, 0.044, 0.046, -0.040],
        [0.072, 0.960, 0.062, 0.066, -0.055],
        [0.100, 1.000, 0.085, 0.095, -0.075],
        [0.140, 1.040, 0.110, 0.125, -0.105],
        [0.200, 1.060, 0.135, 0.150, -0.160],
        [0.280, 1.040, 0.150, 0.165, -0.240],
        [0.370, 0.950, 0.150, 0.160, -0.330],
        [0.460, 0.780, 0.130, 0.135, -0.420],
        [0.540, 0.520, 0.090, 0.095, -0.490],
        [0.600, 0.250, 0.045, 0.050, -0.530],
        [0.630, 0.000, 0.000, 0.000, -0.545],
    ]
)
_INNER_LAMBDAS = -_CAVITY[1:, 0]


@dataclass(frozen=True)
class MouthFrame:
    """Where the mouth sits: an orthonormal frame on the face surface.

    Attributes
    ----------
    origin : np.ndarray [shape=(3,)]
        Centre of the lip seam (head units).
    right, up, forward : np.ndarray [shape=(3,)]
        Unit axes: along the mouth (towards the face's left), up, and out of
        the face.
    half_width : float
        Half the mouth width at rest (head units).
    """

    origin: np.ndarray
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    half_width: float

    def local(self, points: np.ndarray) -> np.ndarray:
        """Coordinates of *points* [shape=(..., 3)] in this frame."""
        rel = np.asarray(points, dtype=np.float64) - self.origin
        return np.stack([rel @ self.right, rel @ self.up, rel @ self.forward], axis=-1)

    def world(self, local: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`local`."""
        local = np.asarray(local, dtype=np.float64)
        return (
            self.origin
            + local[..., 0:1] * self.right
            + local[..., 1:2] * self.up
            + local[..., 2:3] * self.forward
        )


@dataclass(frozen=True)
class FaceMesh:
    """Triangle mesh of the head with its morph targets.

    Attributes
    ----------
    positions : np.ndarray [shape=(V, 3), float32]
        Rest positions in head units.
    normals : np.ndarray [shape=(V, 3), float32]
        Rest unit normals.
    material : np.ndarray [shape=(V,), float32]
        Material id per vertex (``MATERIAL_*``).
    params : np.ndarray [shape=(V, 2), float32]
        Material parameters (see the module docstring).
    indices : np.ndarray [shape=(F, 3), uint32]
        Triangles.
    morph_names : tuple of str
        The channel of each morph target (= :data:`MORPH_CHANNELS`).
    morph_positions : np.ndarray [shape=(K, V, 3), float32]
        Position delta of each morph target at weight 1.
    morph_normals : np.ndarray [shape=(K, V, 3), float32]
        Normal delta of each morph target at weight 1 (blend, then normalise).
    morph_vertex_count : int
        Vertices ``[0, morph_vertex_count)`` can move; the rest never do, so
        the shader skips them.
    mouth : MouthFrame
        The mouth's frame.
    seam : np.ndarray [shape=(S, 2), int]
        Lip-seam vertex pairs ``(upper, lower)``; the two coincide at rest.
    parts : dict of str to slice
        Vertex range of each piece (``"face"``, ``"upper_teeth"``, ...).
    """

    positions: np.ndarray
    normals: np.ndarray
    material: np.ndarray
    params: np.ndarray
    indices: np.ndarray
    morph_names: tuple[str, ...]
    morph_positions: np.ndarray
    morph_normals: np.ndarray
    morph_vertex_count: int
    mouth: MouthFrame
    seam: np.ndarray
    parts: dict = field(default_factory=dict)

    @property
    def vertex_count(self) -> int:
        return int(self.positions.shape[0])

    def blend(self, morph_weights: np.ndarray) -> np.ndarray:
        """Blended positions on the CPU, the same sum the vertex shader does.

        Parameters
        ----------
        morph_weights : np.ndarray [shape=(K,)]
            One weight per morph target (see :func:`weights_to_morph_vector`).

        Returns
        -------
        np.ndarray [shape=(V, 3), float32]
        """
        w = np.asarray(morph_weights, dtype=np.float32)
        if w.shape != (len(self.morph_names),):
            raise RenderError(f"expected {len(self.morph_names)} morph weights, got shape {w.shape}")
        return self.positions + np.tensordot(w, self.morph_positions, axes=1)


def weights_to_morph_vector(
    values: "np.ndarray | list[float] | tuple[float, ...]",
    channels: "tuple[str, ...] | list[str]",
    *,
    index: "dict[str, int] | None" = None,
) -> np.ndarray:
    """Map one frame of channel weights onto the morph targets.

    Channels without a morph target are ignored. Non-finite values become 0,
    values are clipped to [0, 1], and ``MouthClose`` is limited to
    ``JawOpen``: in ARKit MouthClose closes lips that the open jaw parted, so
    beyond JawOpen it would push the lower lip through the upper one.

    Parameters
    ----------
    values : array-like [shape=(C,)]
        Weights of one frame.
    channels : sequence of str [length C]
        ARKit names of *values* (PascalCase; camelCase and ``_L``/``_R``
        suffixes are accepted).
    index : dict, optional
        Precomputed ``channel -> morph index`` (from :func:`morph_index`).

    Returns
    -------
    np.ndarray [shape=(K,), float32]
    """
    if index is None:
        index = morph_index(channels)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    out = np.zeros(len(MORPH_CHANNELS), dtype=np.float32)
    for column, k in index.items():
        v = values[column]
        out[k] = min(max(v, 0.0), 1.0) if math.isfinite(v) else 0.0
    jaw, close = MORPH_CHANNELS.index("JawOpen"), MORPH_CHANNELS.index("MouthClose")
    out[close] = min(out[close], out[jaw])
    return out


def morph_index(channels: "tuple[str, ...] | list[str]") -> dict[int, int]:
    """``column -> morph index`` for the *channels* that have a morph target."""
    lookup = {name: k for k, name in enumerate(MORPH_CHANNELS)}
    found: dict[int, int] = {}
    for column, name in enumerate(channels):
        k = lookup.get(normalise_channel_name(name))
        if k is not None and k not in found.values():
            found[column] = k
    return found


# --- small numeric helpers ------------------------------------------------------


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((np.asarray(x, dtype=np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


def _rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _grid_triangles(rows: int, cols: int, *, wrap: bool, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of a (rows x cols) vertex grid, row-major."""
    r = np.arange(rows - 1)[:, None]
    c = np.arange(cols if wrap else cols - 1)[None, :]
    c1 = (c + 1) % cols if wrap else c + 1
    a = r * cols + c
    b = r * cols + c1
    d = (r + 1) * cols + c
    e = (r + 1) * cols + c1
    tris = np.concatenate(
        [np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)]
    )
    return tris + offset


def _outward(positions: np.ndarray, triangles: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """*triangles* wound so that normals agree with the *outward* vectors [V, 3]."""
    normals = vertex_normals(positions, triangles)
    if np.sum(normals * outward) < 0.0:
        return triangles[:, [0, 2, 1]]
    return triangles


def vertex_normals(positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [shape=(V, 3)] of a triangle mesh."""
    p = np.asarray(positions, dtype=np.float64)
    tri = p[indices]
    face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(p)
    for corner in range(3):
        np.add.at(acc, indices[:, corner], face)
    return _unit(acc)


# --- the head surface --------------------------------------------------------------


def _head_radius(directions: np.ndarray) -> np.ndarray:
    """Distance from the head centre to the skin along unit *directions*."""
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    low = np.clip(-(y + 0.05) / 0.95, 0.0, 1.0)
    ax = _HEAD_AXES[0] * (1.0 - 0.21 * low**1.4)  # narrower jaw and chin
    az = _HEAD_AXES[2] * (1.0 - 0.10 * np.clip(y, 0.0, 1.0))
    ay = np.where(y < 0.0, 1.09, _HEAD_AXES[1])  # a longer, more upright lower face
    r = 1.0 / np.sqrt((x / ax) ** 2 + (y / ay) ** 2 + (z / az) ** 2)
    mouth = _unit(_MOUTH_DIRECTION)
    muzzle = np.exp(-(1.0 - d @ mouth) / 0.05)  # the mouth area stands out a little
    chin = np.exp(-(1.0 - d @ _unit(np.array([0.0, -0.80, 0.60]))) / 0.015)
    brow = np.exp(-(1.0 - d @ _unit(np.array([0.0, 0.25, 0.97]))) / 0.03)
    cheek = sum(
        np.exp(-(1.0 - d @ _unit(np.array([sx * 0.55, -0.15, 0.82]))) / 0.03) for sx in (-1, 1)
    )
    return r * (1.0 + 0.07 * muzzle + 0.05 * chin + 0.015 * brow + 0.02 * cheek)


def _head_point(directions: np.ndarray) -> np.ndarray:
    d = _unit(directions)
    return _HEAD_CENTER + _head_radius(d)[..., None] * d


def _head_normal(directions: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Numerical outward normal of the head surface at *directions* [..., 3]."""
    shape = np.shape(directions)
    d = _unit(np.reshape(directions, (-1, 3)))
    helper = np.where(np.abs(d[:, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = _unit(np.cross(d, helper))
    t2 = np.cross(d, t1)
    p1 = _head_point(d + eps * t1) - _head_point(d - eps * t1)
    p2 = _head_point(d + eps * t2) - _head_point(d - eps * t2)
    n = _unit(np.cross(p1, p2))
    n = np.where(np.sum(n * d, axis=-1, keepdims=True) < 0, -n, n)
    return n.reshape(shape)


class _FaceGrid:
    """The skin + lips + cavity grid as a function of ``(lam, theta)``."""

    def __init__(self) -> None:
        axis = _unit(_MOUTH_DIRECTION)
        surface = _head_point(axis)
        # the lips and the cavity face a little more forward than the skin there,
        # so that a camera at eye level sees the teeth in an open mouth
        normal = _unit(_head_normal(axis) + np.array([0.0, 0.12, 0.0]))
        right = _unit(np.array([1.0, 0.0, 0.0]) - normal[0] * normal)
        up = np.cross(normal, right)
        self.axis = axis
        self.arc_radius = float(np.linalg.norm(surface - _HEAD_CENTER))
        self.axis_right = _unit(np.array([1.0, 0.0, 0.0]) - axis[0] * axis)
        self.axis_up = np.cross(axis, self.axis_right)
        self.right, self.up, self.forward = right, up, normal
        self.max_lambda = float(_SKIN_LAMBDAS[-1])
        seam_centre = self.skin(np.array([0.0]), np.array([math.pi / 2]))[0]
        self.frame = MouthFrame(seam_centre, right, up, normal, _MOUTH_HALF_WIDTH)

    # Lip outline: distance from the seam to the vermilion border.
    @staticmethod
    def lip_border(theta: np.ndarray) -> np.ndarray:
        s, x = np.sin(theta), np.cos(theta)
        base = np.clip(1.0 - x * x, 0.0, 1.0)
        upper = 0.074 * base**0.40 * (
            1.0 + 0.16 * np.exp(-(((np.abs(x) - 0.20) / 0.12) ** 2)) - 0.14 * np.exp(-((x / 0.08) ** 2))
        )
        lower = 0.092 * base**0.45
        return np.where(s >= 0.0, upper, lower)

    def lip_offset(self, lam: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Outward relief of the lips (along the mouth normal)."""
        lam = np.maximum(lam, 0.0)
        s = np.sin(theta)
        border = np.maximum(self.lip_border(theta), 0.02)
        u = lam / border
        bump = (u / 0.5) ** 2 * np.exp(2.0 * (1.0 - u / 0.5))
        height = np.where(s >= 0.0, 0.040, 0.050) * _smoothstep(0.0, 0.35, np.abs(s))
        seam = 0.012 * np.abs(s) * np.exp(-lam / 0.012)
        return seam + height * bump

    def skin(self, lam: np.ndarray, theta: np.ndarray) -> np.ndarray:
        lam = np.clip(lam, 0.0, self.max_lambda)
        grow = _smoothstep(0.3, 2.2, lam)
        x = ((1.0 - grow) * _MOUTH_HALF_WIDTH + lam) * np.cos(theta)
        # corners a little up (a friendlier resting mouth), fading away from the lips
        y = lam * np.sin(theta) + 0.022 * np.cos(theta) ** 2 * (1.0 - _smoothstep(0.0, 0.45, lam))
        rho = np.hypot(x, y)
        phi = np.minimum(rho / self.arc_radius * (math.pi * self.arc_radius / self.max_lambda), math.pi)
        psi = np.arctan2(y, x)
        direction = (
            np.cos(phi)[..., None] * self.axis
            + np.sin(phi)[..., None]
            * (np.cos(psi)[..., None] * self.axis_right + np.sin(psi)[..., None] * self.axis_up)
        )
        point = _head_point(direction)
        fade = 1.0 - _smoothstep(0.25, 0.6, lam)
        return point + (self.lip_offset(lam, theta) * fade)[..., None] * self.forward

    def cavity(self, lam: np.ndarray, theta: np.ndarray) -> np.ndarray:
        depth = np.clip(-lam, 0.0, _CAVITY[-1, 0])
        width = np.interp(depth, _CAVITY[:, 0], _CAVITY[:, 1])
        b_up = np.interp(depth, _CAVITY[:, 0], _CAVITY[:, 2])
        b_lo = np.interp(depth, _CAVITY[:, 0], _CAVITY[:, 3])
        z = np.interp(depth, _CAVITY[:, 0], _CAVITY[:, 4])
        s, c = np.sin(theta), np.cos(theta)
        seam = self.skin(np.zeros_like(depth), theta)
        dx = (width - 1.0) * _MOUTH_HALF_WIDTH * c
        dy = np.where(s >= 0.0, b_up, b_lo) * s
        return seam + dx[..., None] * self.right + dy[..., None] * self.up + z[..., None] * self.forward

    def point(self, lam: np.ndarray, theta: np.ndarray) -> np.ndarray:
        lam = np.asarray(lam, dtype=np.float64)
        theta = np.broadcast_to(np.asarray(theta, dtype=np.float64), lam.shape)
        return np.where((lam >= 0.0)[..., None], self.skin(lam, theta), self.cavity(lam, theta))


# --- mesh assembly ----------------------------------------------------------------


class _Builder:
    """Collects pieces (vertices, triangles, materials) and their morph deltas."""

    def __init__(self) -> None:
        self.positions: list[np.ndarray] = []
        self.material: list[np.ndarray] = []
        self.params: list[np.ndarray] = []
        self.indices: list[np.ndarray] = []
        self.deltas: list[dict[str, np.ndarray]] = []
        self.parts: dict[str, slice] = {}
        self.count = 0

    def add(self, name, positions, triangles, material, params=None, deltas=None, outward=None) -> slice:
        """Add a piece; *outward* [V, 3] says which way its surface faces
        (default: away from its centroid)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        n = positions.shape[0]
        if outward is None:
            outward = positions - positions.mean(axis=0)
        triangles = _outward(positions, np.asarray(triangles, dtype=np.int64), outward)
        if params is None:
            params = np.zeros((n, 2))
        self.positions.append(positions)
        self.material.append(np.full(n, float(material)))
        self.params.append(np.asarray(params, dtype=np.float64).reshape(n, 2))
        self.indices.append(np.asarray(triangles, dtype=np.int64) + self.count)
        self.deltas.append(deltas or {})
        part = slice(self.count, self.count + n)
        self.parts[name] = part
        self.count += n
        return part


def _ellipsoid(center, axes, rotation=None, *, rows=16, cols=24):
    """UV ellipsoid: (positions [rows*cols, 3], triangles, unit-sphere dirs)."""
    theta = np.linspace(0.0, math.pi, rows)
    phi = np.linspace(0.0, 2 * math.pi, cols, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    pts = dirs * np.asarray(axes)
    if rotation is not None:
        pts = pts @ np.asarray(rotation).T
    return pts + np.asarray(center), _grid_triangles(rows, cols, wrap=True), dirs


def _tube(path: np.ndarray, radii: np.ndarray, *, sides=8, flatten=1.0, up=(0.0, 1.0, 0.0)):
    """An open tube swept along *path* [N, 3] with per-point radius.

    *flatten* scales the profile along ``tangent x up`` (depth for a brow).
    """
    path = np.asarray(path, dtype=np.float64)
    tangent = _unit(np.gradient(path, axis=0))
    side = _unit(np.cross(tangent, np.asarray(up)))
    normal = np.cross(side, tangent)
    ang = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = (
        np.cos(ang)[None, :, None] * normal[:, None, :]
        + flatten * np.sin(ang)[None, :, None] * side[:, None, :]
    )
    pts = path[:, None, :] + radii[:, None, None] * ring
    return pts.reshape(-1, 3), _grid_triangles(len(path), sides, wrap=True)


def _face_piece(grid: _FaceGrid):
    """Vertices, triangles, params and per-vertex tags of the face grid."""
    lambdas = np.concatenate([_INNER_LAMBDAS[::-1], _SKIN_LAMBDAS])  # pole inside .. pole behind
    theta = 2 * math.pi * np.arange(_N_THETA) / _N_THETA
    lam, th = np.meshgrid(lambdas, theta, indexing="ij")
    positions = grid.point(lam, th)
    triangles = _grid_triangles(len(lambdas), _N_THETA, wrap=True)
    lip_mask = np.where(lam >= 0.0, grid.lip_border(th) - lam, 0.05)
    depth = np.maximum(-lam, 0.0)
    params = np.stack([lip_mask, depth], -1)
    return positions.reshape(-1, 3), triangles, params.reshape(-1, 2), lam.ravel(), th.ravel()


def _teeth_arch(frame: MouthFrame, *, upper: bool):
    """A curved band of teeth behind one lip, in mouth-frame coordinates."""
    n_u, n_profile = 73, 10
    u = np.linspace(-1.0, 1.0, n_u)
    spread = 1.25
    half_width = 0.205 if upper else 0.19
    front = -0.044 if upper else -0.072
    depth = 0.17 if upper else 0.16
    x = half_width * np.sin(u * spread) / math.sin(spread)
    z = front - depth * (1.0 - np.cos(u * spread)) / (1.0 - math.cos(spread))
    # outward horizontal normal of the arch (in the x-z plane): +z at the front
    dx, dz = np.gradient(x), np.gradient(z)
    length = np.hypot(dx, dz)
    nx, nz = -dz / length, dx / length
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(z)))])
    arc -= arc[n_u // 2]
    tooth_width = 0.052
    tooth = arc / tooth_width + 0.5 * (0 if upper else 1)
    frac = tooth - np.floor(tooth)
    scallop = 0.006 * (1.0 - np.sin(math.pi * frac)) + 0.010 * np.abs(u) ** 2
    height = 0.085 if upper else 0.075
    edge = -0.045 if upper else -0.028
    # closed profile, a rounded rectangle (superellipse) in (depth, height)
    ang = np.linspace(0.0, 2 * math.pi, n_profile, endpoint=False)
    thick = 0.024
    ca, sa = np.cos(ang), np.sin(ang)
    prof_depth = 0.5 * thick * (np.sign(ca) * np.abs(ca) ** 0.5 - 1.0)  # -thick (back) .. 0 (front)
    prof_h = 0.5 * (1.0 - np.sign(sa) * np.abs(sa) ** 0.5)  # 0 at the biting edge .. 1 at the root
    sign = 1.0 if upper else -1.0
    edge_y = edge + sign * scallop
    pos = np.empty((n_u, n_profile, 3))
    pos[..., 0] = x[:, None] + nx[:, None] * prof_depth[None, :]
    pos[..., 1] = edge_y[:, None] + sign * height * prof_h[None, :]
    pos[..., 2] = z[:, None] + nz[:, None] * prof_depth[None, :]
    tris = _grid_triangles(n_u, n_profile, wrap=True)
    back = np.broadcast_to(np.abs(u)[:, None], (n_u, n_profile))
    params = np.stack([np.broadcast_to(tooth[:, None], (n_u, n_profile)), back], -1)
    world = frame.world(pos.reshape(-1, 3))
    return world, tris, params.reshape(-1, 2)


def _tongue(frame: MouthFrame):
    rows, cols = 18, 28
    centre = np.array([0.0, -0.088, -0.255])
    axes = np.array([0.150, 0.042, 0.175])
    pts, tris, dirs = _ellipsoid(np.zeros(3), axes, rows=rows, cols=cols)
    # flatter, a little grooved on top; thicker towards the root
    top = dirs[:, 1] > 0
    pts[top, 1] *= 0.8
    pts[:, 1] -= 0.010 * np.exp(-((pts[:, 0] / 0.03) ** 2)) * top
    pts[:, 1] *= 1.0 + 0.6 * np.clip(-pts[:, 2] / axes[2], 0.0, 1.0)
    local = pts + centre
    depth01 = np.clip((centre[2] + axes[2] - local[:, 2]) / (2 * axes[2]), 0.0, 1.0)
    params = np.stack([np.zeros(len(local)), depth01], -1)
    return frame.world(local), tris, params, local


def _build(grid: _FaceGrid) -> FaceMesh:
    frame = grid.frame
    b = _Builder()
    hinge_rot = _rotation_x(_JAW_OPEN_ANGLE)

    def jaw_open_delta(p, w):
        rel = p - _HINGE
        return w[:, None] * (rel @ hinge_rot.T - rel)

    # ---- face grid (skin, lips, cavity) -------------------------------------
    fpos, ftris, fparams, lam, th = _face_piece(grid)
    s = np.sin(th)  # > 0 on the upper lip side, < 0 on the lower
    local = frame.local(fpos)
    skin = lam >= 0.0
    # Jaw weight: by side of the seam near the lips, by a plane through the
    # hinge and the mouth corners farther out.
    p_inner = 0.7 - 0.45 * _smoothstep(0.0, 0.12, -lam)
    w_lip = 0.5 - 0.5 * np.sign(s) * np.abs(s) ** p_inner
    corner = grid.skin(np.array([0.0]), np.array([0.0]))[0]
    jaw_dir = _unit(corner - _HINGE)
    plane_n = _unit(np.cross(np.array([1.0, 0.0, 0.0]), jaw_dir))
    if plane_n[1] < 0:
        plane_n = -plane_n
    height = (fpos - _HINGE) @ plane_n
    behind = _smoothstep(_HINGE[2] - 0.30, _HINGE[2] + 0.05, fpos[:, 2])
    w_pos = _smoothstep(0.08, -0.17, height) * behind
    w_jaw = np.where(skin, w_lip + (w_pos - w_lip) * _smoothstep(0.02, 0.22, lam), w_lip)

    lam_pos = np.maximum(lam, 0.0)
    lam_neg = np.maximum(-lam, 0.0)

    def near_lips(reach_out, reach_in):
        return np.exp(-((lam_pos / reach_out) ** 2)) * np.exp(-((lam_neg / reach_in) ** 2))

    lower = np.clip(-s, 0.0, 1.0)
    upper = np.clip(s, 0.0, 1.0)
    x_norm = local[:, 0] / _MOUTH_HALF_WIDTH
    side_left = _smoothstep(-0.6, 0.6, x_norm)  # +x is the face's left
    side_right = 1.0 - side_left
    R, U, F = frame.right, frame.up, frame.forward

    def vec(a_r=0.0, a_u=0.0, a_f=0.0):
        return a_r * R + a_u * U + a_f * F

    def corner_gauss(sign, sigma, centre_shift=(0.0, 0.0)):
        cx = sign * (_MOUTH_HALF_WIDTH + centre_shift[0])
        d2 = (local[:, 0] - cx) ** 2 + (local[:, 1] - centre_shift[1]) ** 2 + 0.5 * local[:, 2] ** 2
        return np.exp(-d2 / (2 * sigma**2))

    def slide(shift):
        """Move the surface along its own lam direction by -shift (roll in)."""
        return grid.point(lam - shift, th).reshape(-1, 3) - fpos

    border = grid.lip_border(th)

    def roll(side_mask, amount):
        reach = np.maximum(border, 0.02) * 1.05 * amount
        h_out = np.exp(-((np.maximum(lam - reach, 0.0) / (1.3 * np.maximum(border, 0.02))) ** 2))
        h_in = np.exp(-((lam_neg / 0.16) ** 2))
        shift = reach * np.where(skin, h_out, h_in) * side_mask
        flatten = -(grid.lip_offset(lam, th) - 0.012 * np.abs(s)) * skin * side_mask * 0.6 * amount
        return slide(shift) + flatten[:, None] * F

    jaw = jaw_open_delta(fpos, w_jaw)
    close_w = near_lips(0.09, 0.05)
    round_open = np.sign(s) * np.abs(s) ** 0.5
    funnel_w = near_lips(0.20, 0.06)
    pucker_w = near_lips(0.17, 0.06)
    mouth_w = near_lips(0.24, 0.4)
    cheek_n = _head_normal(fpos - _HEAD_CENTER)
    face = {
        "JawOpen": jaw,
        "MouthClose": -close_w[:, None] * jaw,
        "MouthFunnel": (
            (-0.42 * local[:, 0] * funnel_w)[:, None] * R
            + (0.050 * round_open * near_lips(0.09, 0.10))[:, None] * U
            + (0.055 * funnel_w + 0.025 * near_lips(0.04, 0.06))[:, None] * F
        ),
        "MouthPucker": (
            (-0.50 * local[:, 0] * pucker_w)[:, None] * R
            + (-0.25 * local[:, 1] * pucker_w)[:, None] * U
            + (0.075 * pucker_w + 0.02 * near_lips(0.05, 0.05))[:, None] * F
        ),
        "MouthShrugLower": (
            (lower * near_lips(0.14, 0.1))[:, None] * vec(0.0, 0.012, 0.035)
            + (lower * _smoothstep(0.05, 0.2, lam) * near_lips(0.45, 1.0))[:, None] * vec(0.0, 0.02, 0.01)
        ),
        "MouthShrugUpper": (
            (upper * near_lips(0.14, 0.1) * (0.4 + 0.6 * _smoothstep(0.0, 0.05, lam)))[:, None]
            * vec(0.0, 0.022, 0.02)
        ),
        "MouthRollLower": roll(lower**0.3, 1.0),
        "MouthRollUpper": roll(upper**0.3, 1.0),
        "MouthLeft": (0.085 * mouth_w)[:, None] * R,
        "MouthRight": (-0.085 * mouth_w)[:, None] * R,
        "JawForward": w_jaw[:, None] * vec(0.0, 0.0, 0.06),
        "JawLeft": w_jaw[:, None] * np.array([0.065, 0.0, 0.0]),
        "JawRight": w_jaw[:, None] * np.array([-0.065, 0.0, 0.0]),
        "CheekPuff": (
            (
                0.12
                * skin
                * (corner_gauss(1, 0.15, (0.16, 0.05)) + corner_gauss(-1, 0.15, (0.16, 0.05)))
                * (1.0 - near_lips(0.12, 1.0))
            )[:, None]
            * cheek_n
            + (0.015 * near_lips(0.1, 0.05))[:, None] * F
        ),
    }
    for name, sign, side in (("Left", 1, side_left), ("Right", -1, side_right)):
        g = corner_gauss(sign, 0.12)
        face[f"MouthSmile{name}"] = (
            g[:, None] * vec(sign * 0.045, 0.07, -0.045)
            + corner_gauss(sign, 0.2, (0.12, 0.15))[:, None] * vec(0.0, 0.03, 0.02)
        )
        face[f"MouthFrown{name}"] = (
            g[:, None] * vec(sign * 0.01, -0.065, -0.005)
            + (corner_gauss(sign, 0.16, (0.0, -0.1)) * 0.5)[:, None] * vec(0.0, -0.03, 0.0)
        )
        face[f"MouthDimple{name}"] = corner_gauss(sign, 0.085)[:, None] * vec(sign * 0.03, 0.005, -0.05)
        face[f"MouthStretch{name}"] = (
            corner_gauss(sign, 0.17)[:, None] * vec(sign * 0.07, -0.035, -0.025)
            + (lower * side * near_lips(0.08, 0.06))[:, None] * vec(0.0, -0.02, 0.0)
        )
        face[f"MouthPress{name}"] = roll(side, 0.45) + (side * lower * near_lips(0.1, 0.05))[:, None] * vec(
            0.0, 0.008, -0.004
        )
        face[f"MouthLowerDown{name}"] = (lower**0.6 * side * near_lips(0.12, 0.07))[:, None] * vec(
            0.0, -0.085, -0.012
        )
        face[f"MouthUpperUp{name}"] = (upper**0.6 * side * near_lips(0.11, 0.07))[:, None] * vec(
            0.0, 0.075, -0.01
        )
    part = b.add("face", fpos, ftris, MATERIAL_FACE, fparams, face, outward=(fpos - _HEAD_CENTER) * skin[:, None])
    seam_row = part.start + len(_INNER_LAMBDAS) * _N_THETA  # the lam == 0 ring
    upper_cols = np.arange(1, _N_THETA // 2)
    seam = np.stack([seam_row + upper_cols, seam_row + (_N_THETA - upper_cols)], axis=1)

    # ---- teeth and tongue (inside the cavity) -------------------------------
    for upper_arch in (True, False):
        tpos, ttris, tparams = _teeth_arch(frame, upper=upper_arch)
        deltas = {}
        if not upper_arch:
            ones = np.ones(len(tpos))
            deltas = {
                "JawOpen": jaw_open_delta(tpos, ones),
                "JawForward": np.tile(vec(0, 0, 0.06), (len(tpos), 1)),
                "JawLeft": np.tile([0.065, 0.0, 0.0], (len(tpos), 1)),
                "JawRight": np.tile([-0.065, 0.0, 0.0], (len(tpos), 1)),
            }
        tlocal = frame.local(tpos)
        front = (tlocal[:, 2] > tlocal[:, 2].max() - 0.003)[:, None]
        b.add(
            "upper_teeth" if upper_arch else "lower_teeth",
            tpos, ttris, MATERIAL_TEETH, tparams, deltas, outward=front * frame.forward,
        )

    gpos, gtris, gparams, glocal = _tongue(frame)
    ones = np.ones(len(gpos))
    tip = _smoothstep(-0.40, -0.09, glocal[:, 2])
    tongue_out = (
        (0.24 * tip)[:, None] * F
        + (0.045 * tip)[:, None] * U
        + (-0.25 * glocal[:, 0] * tip)[:, None] * R
    )
    b.add(
        "tongue",
        gpos,
        gtris,
        MATERIAL_TONGUE,
        gparams,
        {
            "JawOpen": jaw_open_delta(gpos, ones),
            "JawForward": np.tile(vec(0, 0, 0.06), (len(gpos), 1)),
            "JawLeft": np.tile([0.065, 0.0, 0.0], (len(gpos), 1)),
            "JawRight": np.tile([-0.065, 0.0, 0.0], (len(gpos), 1)),
            "TongueOut": tongue_out,
        },
    )

    # ---- brows (move with the Brow* channels) -------------------------------
    eye_dirs = {sign: _unit(np.array([sign * 0.36, 0.17, 0.92])) for sign in (1, -1)}
    for sign, side_name in ((1, "Left"), (-1, "Right")):
        t = np.linspace(-1.0, 1.0, 18)  # -1 inner end .. 1 outer end
        ex = sign * 0.30
        arch = 0.37 + 0.035 * (1 - t**2) - 0.012 * t
        dirs = _unit(np.stack([ex + sign * 0.15 * t, arch, np.full_like(t, 0.9)], -1))
        path = _head_point(dirs) + 0.012 * _head_normal(dirs)
        radii = 0.026 * (1.0 - 0.55 * ((t + 1) / 2) ** 1.5)  # thick inner end
        bpos, btris = _tube(path, radii, sides=8, flatten=0.55)
        inner_end = np.repeat(1.0 - (t + 1) / 2, 8)
        outer_end = 1.0 - inner_end
        n = len(bpos)
        up_v = np.tile([0.0, 0.05, 0.01], (n, 1))
        b.add(
            f"brow_{side_name.lower()}",
            bpos,
            btris,
            MATERIAL_BROW,
            None,
            {
                "BrowInnerUp": (inner_end**1.5)[:, None] * up_v,
                f"BrowDown{side_name}": np.tile([-sign * 0.01, -0.04, -0.005], (n, 1)),
                f"BrowOuterUp{side_name}": (outer_end**1.5)[:, None] * up_v,
            },
        )

    morph_vertex_count = b.count

    # ---- static pieces -------------------------------------------------------
    for sign, side_name in ((1, "left"), (-1, "right")):
        direction = eye_dirs[sign]
        radius = 0.13
        centre = _head_point(direction) - 0.07 * _head_normal(direction)
        gaze = _unit(np.array([-sign * 0.06, -0.05, 1.0]))
        epos, etris, edirs = _ellipsoid(centre, (radius, radius, radius), rows=22, cols=32)
        eparams = np.stack([edirs @ gaze, np.zeros(len(edirs))], -1)
        b.add(f"eye_{side_name}", epos, etris, MATERIAL_EYE, eparams)
        # upper lid: a cap of a slightly larger sphere, tilted forward
        rows, cols = 10, 32
        lid_edge = math.radians(50.0)
        a = np.linspace(0.0, lid_edge, rows)
        p = np.linspace(0.0, 2 * math.pi, cols, endpoint=False)
        aa, pp = np.meshgrid(a, p, indexing="ij")
        ldirs = np.stack([np.sin(aa) * np.cos(pp), np.cos(aa), np.sin(aa) * np.sin(pp)], -1).reshape(-1, 3)
        tilt = _rotation_x(math.radians(15.0))
        lpos = centre + 1.1 * radius * ldirs @ tilt.T
        lparams = np.stack([(lid_edge - aa.ravel()) / lid_edge, np.zeros(rows * cols)], -1)
        b.add(f"lid_{side_name}", lpos, _grid_triangles(rows, cols, wrap=True), MATERIAL_LID, lparams)

    # nose: bridge, tip and wings
    nose_base = _head_point(_unit(np.array([0.0, -0.08, 1.0])))
    for name, centre, axes in (
        ("nose_bridge", nose_base + [0.0, 0.13, -0.05], (0.065, 0.17, 0.07)),
        ("nose_tip", nose_base + [0.0, -0.03, 0.045], (0.085, 0.075, 0.075)),
        ("nose_wing_left", nose_base + [0.085, -0.055, -0.025], (0.055, 0.045, 0.05)),
        ("nose_wing_right", nose_base + [-0.085, -0.055, -0.025], (0.055, 0.045, 0.05)),
    ):
        npos, ntris, _ = _ellipsoid(centre, axes, _rotation_x(math.radians(-12.0)), rows=14, cols=22)
        b.add(name, npos, ntris, MATERIAL_SKIN)

    for sign, side_name in ((1, "left"), (-1, "right")):
        centre = np.array([sign * 0.81, -0.02, -0.12])
        apos, atris, _ = _ellipsoid(centre, (0.06, 0.18, 0.11), _rotation_y(sign * math.radians(25)), rows=14, cols=20)
        b.add(f"ear_{side_name}", apos, atris, MATERIAL_SKIN)

    # hair: a cap over the top and the back of the head, with a wavy fringe
    rows, cols = 26, 96
    cap_axis = _unit(np.array([0.0, 0.76, -0.62]))
    cap_right = np.array([1.0, 0.0, 0.0])
    cap_fwd = np.cross(cap_right, cap_axis)
    az = np.linspace(0.0, 2 * math.pi, cols, endpoint=False)
    edge = math.radians(88.0) + math.radians(5.0) * np.sin(7.0 * az) * np.clip(np.sin(az), 0.0, 1.0)
    ring = np.linspace(0.0, 1.0, rows)
    rr, ee = np.meshgrid(ring, edge, indexing="ij")
    aa = np.broadcast_to(az, (rows, cols))
    polar = rr * ee
    hdirs = (
        np.cos(polar)[..., None] * cap_axis
        + np.sin(polar)[..., None] * (np.cos(aa)[..., None] * cap_right + np.sin(aa)[..., None] * cap_fwd)
    ).reshape(-1, 3)
    thickness = 0.07 * (1.0 - _smoothstep(0.85, 1.0, rr.ravel())) + 0.012
    hpos = _head_point(hdirs) + thickness[:, None] * hdirs
    b.add("hair", hpos, _grid_triangles(rows, cols, wrap=True), MATERIAL_HAIR)

    # neck and shoulders
    rows, cols = 14, 40
    y = np.linspace(-0.45, -2.3, rows)
    a = np.linspace(0.0, 2 * math.pi, cols, endpoint=False)
    yy, a2 = np.meshgrid(y, a, indexing="ij")
    flare = 1.0 + 0.35 * _smoothstep(-1.35, -1.8, yy)
    npos = np.stack([0.40 * flare * np.cos(a2), yy, -0.17 + 0.36 * flare * np.sin(a2)], -1)
    b.add("neck", npos.reshape(-1, 3), _grid_triangles(rows, cols, wrap=True), MATERIAL_SKIN)
    spos, stris, _ = _ellipsoid((0.0, -2.1, -0.18), (1.5, 0.7, 0.62), rows=18, cols=40)
    b.add("shoulders", spos, stris, MATERIAL_SHIRT)

    # ---- assemble --------------------------------------------------------------
    positions = np.concatenate(b.positions)
    indices = np.concatenate(b.indices)
    normals = vertex_normals(positions, indices)
    morph_positions = np.zeros((len(MORPH_CHANNELS), len(positions), 3))
    offsets = np.cumsum([0] + [len(p) for p in b.positions])
    for part_index, deltas in enumerate(b.deltas):
        start, stop = offsets[part_index], offsets[part_index + 1]
        for name, delta in deltas.items():
            morph_positions[MORPH_CHANNELS.index(name), start:stop] = delta
    morph_normals = np.zeros_like(morph_positions)
    for k in range(len(MORPH_CHANNELS)):
        if np.any(morph_positions[k]):
            morph_normals[k] = vertex_normals(positions + morph_positions[k], indices) - normals
    return FaceMesh(
        positions=positions.astype(np.float32),
        normals=normals.astype(np.float32),
        material=np.concatenate(b.material).astype(np.float32),
        params=np.concatenate(b.params).astype(np.float32),
        indices=indices.astype(np.uint32),
        morph_names=MORPH_CHANNELS,
        morph_positions=morph_positions.astype(np.float32),
        morph_normals=morph_normals.astype(np.float32),
        morph_vertex_count=int(morph_vertex_count),
        mouth=frame,
        seam=seam,
        parts=dict(b.parts),
    )


@functools.lru_cache(maxsize=1)
def build_face_mesh() -> FaceMesh:
    """The preview head with its morph targets (deterministic, cached).

    Returns
    -------
    FaceMesh
        About 17,000 vertices; one morph target per name in
        :data:`MORPH_CHANNELS`.
    """
    return _build(_FaceGrid())
