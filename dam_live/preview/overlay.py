"""2-D overlays drawn with Pillow: channel bars and tile labels.

Pure functions from values to RGBA pixel arrays; the renderer blends them
over the frame in GL (``shaders/overlay.glsl``), so the window and the
headless writers show the same thing.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from ..errors import RenderError
from ..retarget import normalise_channel_name

__all__ = [
    "DEFAULT_OVERLAY_CHANNELS",
    "draw_channel_bars",
    "draw_label",
    "pick_overlay_channels",
    "short_label",
]

#: Channels shown in the bar overlay, when the sequence has them.
DEFAULT_OVERLAY_CHANNELS: tuple[str, ...] = (
    "JawOpen",
    "MouthClose",
    "MouthFunnel",
    "MouthPucker",
    "MouthSmileLeft",
    "MouthStretchLeft",
    "MouthRollLower",
    "MouthLowerDownLeft",
    "MouthUpperUpLeft",
    "TongueOut",
)

_BAR_COLOR = (255, 196, 80)
_TRACK_COLOR = (255, 255, 255, 40)
_PANEL_COLOR = (10, 12, 20, 150)
_TEXT_COLOR = (235, 235, 240, 255)


@functools.lru_cache(maxsize=16)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def pick_overlay_channels(
    channels: Sequence[str], wanted: Sequence[str] = DEFAULT_OVERLAY_CHANNELS
) -> list[int]:
    """Columns of *channels* to show, in the order of *wanted*."""
    lookup = {normalise_channel_name(c): i for i, c in enumerate(channels)}
    return [lookup[name] for name in wanted if name in lookup]


def short_label(name: str) -> str:
    """A compact bar label: ``"MouthSmileLeft"`` -> ``"Smile L"``."""
    label = name[5:] if name.startswith("Mouth") and len(name) > 5 else name
    for side, tag in (("Left", " L"), ("Right", " R")):
        if label.endswith(side) and len(label) > len(side):
            label = label[: -len(side)] + tag
    return label


def draw_channel_bars(
    values: Sequence[float],
    names: Sequence[str],
    *,
    frame_height: int,
) -> np.ndarray:
    """A panel of horizontal bars, one per channel.

    Parameters
    ----------
    values : sequence of float [length N]
        Weights in [0, 1] (clipped; NaN shows as an empty bar).
    names : sequence of str [length N]
        Channel names (shortened with :func:`short_label`).
    frame_height : int
        Height of the frame the panel goes on (pixels); sets the text size.

    Returns
    -------
    np.ndarray [shape=(h, w, 4), uint8]
        Premultiplied RGBA, top row first.
    """
    from PIL import Image, ImageDraw

    if len(values) != len(names):
        raise RenderError(f"{len(values)} values for {len(names)} names")
    names = [short_label(n) for n in names]
    text = max(8, int(round(frame_height / 52)))
    row = int(text * 1.4)
    pad = max(3, text // 2)
    font = _font(text)
    label_w = max((int(font.getlength(n)) for n in names), default=0)
    bar_w = max(24, int(frame_height * 0.11))
    width = pad * 3 + label_w + bar_w
    height = pad * 2 + row * max(len(names), 1)
    image = Image.new("RGBA", (width, height), _PANEL_COLOR)
    draw = ImageDraw.Draw(image)
    for i, (name, value) in enumerate(zip(names, values)):
        y = pad + i * row
        draw.text((pad, y + (row - text) // 2 - 1), name, font=font, fill=_TEXT_COLOR)
        x0 = pad * 2 + label_w
        y0, y1 = y + row // 5, y + row - row // 5
        draw.rectangle((x0, y0, x0 + bar_w, y1), fill=_TRACK_COLOR)
        v = float(value)
        v = min(max(v, 0.0), 1.0) if math.isfinite(v) else 0.0
        if v > 0:
            draw.rectangle((x0, y0, x0 + max(1, int(round(v * bar_w))), y1), fill=_BAR_COLOR + (255,))
    return _premultiply(np.asarray(image))


def draw_label(text: str, *, frame_height: int) -> np.ndarray:
    """A small text tag (for side-by-side tiles), premultiplied RGBA [h, w, 4]."""
    from PIL import Image, ImageDraw

    size = max(9, int(round(frame_height / 20)))
    font = _font(size)
    pad = max(3, size // 3)
    width = int(font.getlength(text)) + 2 * pad
    image = Image.new("RGBA", (width, size + 2 * pad), _PANEL_COLOR)
    ImageDraw.Draw(image).text((pad, pad - 1), text, font=font, fill=_TEXT_COLOR)
    return _premultiply(np.asarray(image))


def _premultiply(rgba: np.ndarray) -> np.ndarray:
    out = rgba.astype(np.uint16)
    out[..., :3] = out[..., :3] * out[..., 3:4] // 255
    return out.astype(np.uint8)
