"""The head's colours: HSV for skin, lips and brows, merged into one texture on the template's UVs."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

from facerecon.fitting.colour import DEFAULT_COLOURS, ColourError, Colours, parse_hsv, texture, texture_uv


def _texels(template, region: str, size: int) -> np.ndarray:
    """Texel (row, column) of the UV centroid of each of the region's triangles."""
    uv = texture_uv(template)[template.face_uv].mean(1)
    corner = template.region[template.mesh.faces]
    code = {n: c for c, n in template.region_names.items()}[region]
    inside = (corner == code).all(1)
    cols = np.round(uv[inside, 0] * (2 * size - 1)).astype(int)
    rows = np.round((1.0 - uv[inside, 1]) * (size - 1)).astype(int)
    return np.stack([rows, cols], axis=1)


def test_each_region_gets_its_colour_with_soft_edges(template):
    colours = Colours(skin=(30.0, 0.3, 0.8), lips=(0.0, 0.8, 0.6), brows=(240.0, 0.5, 0.2))
    image = texture(template, colours, size=512)
    assert image.shape == (512, 1024, 3) and image.dtype == np.uint8
    rgb = {k: np.round(np.array(colorsys.hsv_to_rgb(h / 360, s, v)) * 255) for k, (h, s, v) in
           colours.__dict__.items()}  # fmt: skip
    # Inside each region (the median over its triangles' centres) the colour is its own, to rounding.
    for region, key in (("lips", "lips"), ("eyebrows", "brows"), ("scalp", "skin")):
        px = _texels(template, region, 512)
        assert np.abs(np.median(image[px[:, 0], px[:, 1]].astype(float), axis=0) - rgb[key]).max() <= 2, region
    # Soft edges: a band of texels around the lips and brows is neither colour but a blend (measured 0.8 % of
    # the texture); a hard edge would leave none, a blur over everything most.
    pure = np.stack(list(rgb.values()))
    off = np.linalg.norm(image.reshape(-1, 1, 3).astype(float) - pure[None], axis=2).min(1)
    assert 0.001 < (off > 10).mean() < 0.05, (off > 10).mean()


def test_colour_options_are_checked():
    assert parse_hsv("24,0.38,0.78", "--skin-color") == DEFAULT_COLOURS.skin
    with pytest.raises(ColourError, match="--lip-color: hue must lie in"):
        parse_hsv("360,0.5,0.5", "--lip-color")
    with pytest.raises(ColourError, match="--brow-color: expected HUE,SATURATION,VALUE"):
        parse_hsv("brown", "--brow-color")


def test_the_lips_outline_runs_smoothly_across_the_template_s_vertex_rows(template):
    """The lower lip's border in the texture follows no zig-zag of the triangles along the row of vertices that
    bounds the template's lip region (it showed as scallops under the lower lip): across the middle three fifths
    of the lip, the lowest lip-coloured texel of each column stays within 0.7 texels (rms) of its 25-column
    running mean (measured 0.42; the triangles' own outline, before it was smoothed, 1.16)."""
    from scipy import ndimage

    colours = Colours(skin=(30.0, 0.3, 0.8), lips=(0.0, 0.8, 0.6), brows=(240.0, 0.5, 0.2))
    image = texture(template, colours, size=1024).astype(float)
    lip = np.array(colorsys.hsv_to_rgb(0.0, 0.8, 0.6)) * 255
    labels, n = ndimage.label(np.linalg.norm(image - lip, axis=2) < 40)
    rows, cols = np.nonzero(labels == 1 + np.argmax(ndimage.sum(labels > 0, labels, range(1, n + 1))))
    columns = np.arange(cols.min() + 20, cols.max() - 20)
    lowest = np.array([rows[cols == c].max() for c in columns], float)
    middle = slice(len(lowest) // 5, 4 * len(lowest) // 5)
    off = (lowest - ndimage.uniform_filter1d(lowest, 25))[middle]
    assert np.sqrt(np.mean(off**2)) < 0.7
