"""Channel-bar and label overlays (Pillow, no GL)."""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.errors import RenderError
from dam_live.preview.overlay import (
    DEFAULT_OVERLAY_CHANNELS,
    draw_channel_bars,
    draw_label,
    pick_overlay_channels,
    short_label,
)

BAR = np.array([255, 196, 80])


def bar_lengths(panel: np.ndarray) -> list[int]:
    """Bar-coloured pixels in each row band of the panel."""
    rgb = panel[..., :3].astype(int)
    is_bar = (np.abs(rgb - BAR).max(axis=2) < 4).sum(axis=1)
    return is_bar


def test_panel_is_premultiplied_rgba_sized_by_the_frame():
    small = draw_channel_bars([0.5, 0.2], ["JawOpen", "MouthClose"], frame_height=240)
    big = draw_channel_bars([0.5, 0.2], ["JawOpen", "MouthClose"], frame_height=960)
    assert small.dtype == np.uint8 and small.ndim == 3 and small.shape[2] == 4
    assert big.shape[0] > 2 * small.shape[0] and big.shape[1] > 2 * small.shape[1]
    # premultiplied: no colour channel exceeds alpha
    assert (small[..., :3] <= small[..., 3:4]).all()


def test_bar_length_follows_the_value_and_bad_values_show_empty():
    panel = draw_channel_bars([0.0, 0.25, 1.0, 7.0, float("nan")], ["A", "B", "C", "D", "E"], frame_height=500)
    rows = bar_lengths(panel)
    band = len(rows) // 5
    lengths = [int(rows[i * band : (i + 1) * band].max()) for i in range(5)]
    assert lengths[0] == 0 and lengths[4] == 0  # zero and NaN: empty
    assert 0 < lengths[1] < lengths[2]
    assert lengths[3] == lengths[2]  # clipped to 1
    assert lengths[1] == pytest.approx(lengths[2] / 4, abs=2)


def test_values_and_names_must_match():
    with pytest.raises(RenderError):
        draw_channel_bars([0.1], ["A", "B"], frame_height=200)


def test_labels_are_short_and_channels_picked_in_order():
    assert short_label("MouthSmileLeft") == "Smile L"
    assert short_label("JawOpen") == "JawOpen"
    assert short_label("MouthRight") == "Right"
    channels = ["TongueOut", "x", "jawOpen", "MouthClose"]
    assert pick_overlay_channels(channels) == [2, 3, 0]
    assert DEFAULT_OVERLAY_CHANNELS[0] == "JawOpen"


def test_label_tag_has_text_pixels():
    tag = draw_label("capture", frame_height=320)
    assert tag.shape[2] == 4 and tag.shape[1] > tag.shape[0]
    assert tag[..., :3].max() > 200  # the text is light on a dark tag
