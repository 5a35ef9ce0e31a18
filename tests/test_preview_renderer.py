"""The GL preview renderer, drawn headless through EGL; checks real pixels."""

from __future__ import annotations

import importlib.resources
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from dam_live.errors import RenderError
from dam_live.preview import renderer as renderer_module
from dam_live.preview.mesh import MORPH_CHANNELS
from dam_live.preview.renderer import (
    FaceRenderer,
    create_headless_context,
    load_program,
    render_side_by_side,
    shader_source,
    split_program,
)

ROOT = Path(__file__).resolve().parents[1]
SHADER_FILES = sorted(p.name for p in (ROOT / "shaders").glob("*.glsl"))
SIZE = (160, 160)
# A mouth-interior pixel is much darker than any lit skin, lip, tooth or tongue
# pixel (the cavity is near black); luminance on 0..255.
DARK = 40.0


def luminance(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


@pytest.fixture(scope="module")
def renderer():
    try:
        r = FaceRenderer(SIZE)
    except RenderError as error:  # no EGL on this machine
        pytest.skip(f"no headless GL: {error}")
    yield r
    r.release()


def dark_pixels(renderer: FaceRenderer, values, channels, box) -> int:
    x0, y0, x1, y1 = box
    image = renderer.render(values, channels)
    return int((luminance(image[y0:y1, x0:x1]) < DARK).sum())


# --- shader files -----------------------------------------------------------------------


def test_shader_files_are_single_file_programs():
    assert {"face.glsl", "overlay.glsl", "background.glsl"} <= set(SHADER_FILES)
    for name in SHADER_FILES:
        text = shader_source(name)
        assert text.startswith("#version 330")
        assert "#if defined VERTEX_SHADER" in text and "#elif defined FRAGMENT_SHADER" in text


def test_shaders_load_from_the_installed_package(monkeypatch, tmp_path):
    # Install-like layout: a package dam_live.shaders whose files differ from the repo's,
    # so the test sees which one was read.
    package = tmp_path / "shaders_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "face.glsl").write_text("#version 330\n// from the package\n")
    spec = importlib.util.spec_from_file_location(
        "dam_live.shaders", package / "__init__.py", submodule_search_locations=[str(package)]
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setitem(sys.modules, "dam_live.shaders", module)
    assert shader_source("face.glsl") == "#version 330\n// from the package\n"
    # a file the package lacks falls back to the checkout's shaders/ folder
    assert "FRAGMENT_SHADER" in shader_source("overlay.glsl")


def test_shaders_fall_back_to_the_repository_folder(monkeypatch):
    def missing(name):
        raise ModuleNotFoundError(name)

    monkeypatch.setattr(importlib.resources, "files", missing)
    assert shader_source("face.glsl") == (ROOT / "shaders" / "face.glsl").read_text()
    monkeypatch.setattr(renderer_module, "_REPO_SHADERS", ROOT / "no-such-folder")
    with pytest.raises(RenderError, match="not found"):
        shader_source("face.glsl")


def test_split_program_defines_the_stage_after_the_version_line():
    vertex, fragment = split_program("#version 330\n#if defined VERTEX_SHADER\n#elif defined FRAGMENT_SHADER\n#endif\n")
    assert vertex.splitlines()[:2] == ["#version 330", "#define VERTEX_SHADER 1"]
    assert fragment.splitlines()[:2] == ["#version 330", "#define FRAGMENT_SHADER 1"]
    with pytest.raises(RenderError, match="#version"):
        split_program("void main() {}\n")
    with pytest.raises(RenderError, match="sections"):
        split_program("#version 330\nvoid main() {}\n")


@pytest.mark.gl
@pytest.mark.parametrize("name", SHADER_FILES)
def test_every_shader_program_builds(renderer, name):
    program = load_program(renderer.ctx, name)
    program.release()


@pytest.mark.gl
def test_a_broken_shader_is_a_render_error(renderer, monkeypatch):
    monkeypatch.setattr(
        renderer_module,
        "shader_source",
        lambda name: "#version 330\n#if defined VERTEX_SHADER\nvoid main() { oops }\n"
        "#elif defined FRAGMENT_SHADER\nvoid main() {}\n#endif\n",
    )
    with pytest.raises(RenderError, match="failed to build"):
        load_program(renderer.ctx, "broken.glsl")


# --- pixels -----------------------------------------------------------------------------


@pytest.mark.gl
def test_render_returns_an_rgb_frame_of_the_requested_size(renderer):
    image = renderer.render([0.0], ["JawOpen"])
    assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
    # a head in front of the backdrop: the centre is skin, not background
    centre = image[SIZE[1] // 2 - 5 : SIZE[1] // 2 + 5, SIZE[0] // 2 - 5 : SIZE[0] // 2 + 5]
    r, g, b = centre.reshape(-1, 3).mean(axis=0)
    assert r > g > b and r > 150  # warm skin tone
    corner = image[:10, :10].reshape(-1, 3).mean(axis=0)
    assert corner[2] > corner[0]  # bluish backdrop


@pytest.mark.gl
def test_mouth_opening_grows_with_jaw_open(renderer):
    box = renderer.mouth_box([1.0], ["JawOpen"])
    counts = [dark_pixels(renderer, [w], ["JawOpen"], box) for w in (0.0, 0.5, 1.0)]
    assert counts[0] == 0  # closed at rest: no mouth interior
    assert 0 < counts[1] < counts[2]
    box_area = (box[2] - box[0]) * (box[3] - box[1])
    assert counts[2] > 0.15 * box_area


@pytest.mark.gl
def test_lips_meet_with_mouth_close(renderer):
    channels = ["JawOpen", "MouthClose"]
    box = renderer.mouth_box([1.0, 0.0], channels)
    assert dark_pixels(renderer, [0.2, 0.0], channels, box) > 0  # jaw a little open: a gap
    assert dark_pixels(renderer, [0.2, 1.0], channels, box) == 0  # lips shut over it
    assert dark_pixels(renderer, [1.0, 1.0], channels, box) == 0  # even with the jaw wide open


@pytest.mark.gl
def test_other_channels_change_the_picture(renderer):
    neutral = renderer.render([0.0], ["JawOpen"]).astype(int)
    for name in ("MouthPucker", "MouthSmileLeft", "TongueOut", "CheekPuff", "MouthLowerDownLeft"):
        values = [1.0, 0.4] if name == "TongueOut" else [1.0, 0.0]
        posed = renderer.render(values, [name, "JawOpen"]).astype(int)
        changed = (np.abs(posed - neutral).max(axis=2) > 24).sum()
        assert changed > 20, name


@pytest.mark.gl
def test_smile_left_lifts_the_corner_on_the_faces_left(renderer):
    # the face's left is the viewer's right: the smile changes pixels right of the mouth centre
    neutral = renderer.render([0.0], ["MouthSmileLeft"]).astype(int)
    smile = renderer.render([1.0], ["MouthSmileLeft"]).astype(int)
    diff = np.abs(smile - neutral).max(axis=2) > 24
    centre_x = renderer.project(renderer.mesh.mouth.origin[None])[0, 0]
    cols = np.nonzero(diff)[1]
    assert len(cols) > 10 and (cols > centre_x).mean() > 0.8


@pytest.mark.gl
def test_unknown_and_non_finite_weights_are_drawn_as_rest(renderer):
    before = renderer.dropped_values
    rest = renderer.render([0.0], ["JawOpen"])
    odd = renderer.render([float("nan"), 0.7], ["JawOpen", "EyeBlinkLeft"])
    np.testing.assert_array_equal(odd, rest)
    assert renderer.dropped_values == before + 1
    with pytest.raises(RenderError, match="2 weights for 1 channels"):
        renderer.render([0.1, 0.2], ["JawOpen"])


@pytest.mark.gl
def test_overlay_draws_channel_bars_bottom_left(renderer):
    plain = renderer.render([0.8], ["JawOpen"]).astype(int)
    bars = renderer.render([0.8], ["JawOpen"], overlay=True).astype(int)
    diff = np.abs(bars - plain).max(axis=2) > 10
    rows, cols = np.nonzero(diff)
    assert len(rows) > 50
    assert rows.min() > SIZE[1] // 2 and cols.max() < SIZE[0] // 2


@pytest.mark.gl
def test_mouth_box_and_projection(renderer):
    x0, y0, x1, y1 = renderer.mouth_box()
    assert 0 < x0 < x1 < SIZE[0] and SIZE[1] // 2 < y0 < y1 < SIZE[1]
    # the open jaw's box reaches lower
    assert renderer.mouth_box([1.0], ["JawOpen"])[3] > y1 + 5


@pytest.mark.gl
def test_supersampling_gives_the_same_picture_smoothed():
    try:
        msaa = FaceRenderer((96, 96))
    except RenderError as error:
        pytest.skip(f"no headless GL: {error}")
    with msaa, FaceRenderer((96, 96), samples=0, supersample=2) as ssaa:
        a = msaa.render([0.6], ["JawOpen"]).astype(int)
        b = ssaa.render([0.6], ["JawOpen"]).astype(int)
    assert a.shape == b.shape == (96, 96, 3)
    assert np.abs(a - b).mean() < 6


def test_bad_settings_are_render_errors():
    with pytest.raises(RenderError, match="frame size"):
        FaceRenderer((4, 4))
    with pytest.raises(RenderError, match="framing"):
        FaceRenderer((64, 64), framing="feet")
    with pytest.raises(RenderError, match="supersample"):
        FaceRenderer((64, 64), supersample=9)


@pytest.mark.gl
def test_render_sequence_yields_one_frame_per_row(renderer):
    weights = np.array([[0.0], [0.5], [1.0]])
    frames = list(renderer.render_sequence(weights, ["JawOpen"], overlay=False))
    assert len(frames) == 3
    assert not np.array_equal(frames[0], frames[2])
    with pytest.raises(RenderError, match="shape"):
        list(renderer.render_sequence(np.zeros((3, 2)), ["JawOpen"]))


@pytest.mark.gl
def test_side_by_side_tiles_each_sequence(renderer):
    capture = np.array([[0.0], [1.0]])
    dam = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 1.0]])
    frames = list(
        render_side_by_side(
            [("capture", capture, ["JawOpen"]), ("DAM", dam, ["JawOpen", "MouthClose"])],
            tile_size=SIZE,
            overlay=False,
            renderer=renderer,
        )
    )
    assert len(frames) == 3  # the longest sequence; the short one holds its last frame
    assert frames[0].shape == (SIZE[1], 2 * SIZE[0], 3)
    left, right = frames[2][:, : SIZE[0]], frames[2][:, SIZE[0] :]
    box = renderer.mouth_box([1.0], ["JawOpen"])
    x0, y0, x1, y1 = box
    assert (luminance(left[y0:y1, x0:x1]) < DARK).sum() > 50  # jaw open
    assert (luminance(right[y0:y1, x0:x1]) < DARK).sum() == 0  # jaw open but lips closed
    # labels drawn top left of each tile
    tag = renderer.render([1.0], ["JawOpen"], label="capture")
    assert np.abs(tag[:20, :60].astype(int) - frames[1][:20, :60].astype(int)).max() < 3
    with pytest.raises(RenderError):
        list(render_side_by_side([], renderer=renderer))


@pytest.mark.gl
def test_a_headless_context_can_be_made_and_released():
    try:
        ctx = create_headless_context()
    except RenderError as error:
        pytest.skip(f"no headless GL: {error}")
    assert ctx.version_code >= 330
    ctx.release()


def test_uses_morph_channel_list():
    # the renderer's weight uniform array must hold every morph target
    assert len(MORPH_CHANNELS) <= renderer_module._MAX_ACTIVE
