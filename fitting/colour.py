"""Colour for the fitted head: skin, lip and eyebrow colours in HSV, merged into one texture on the template's UVs.

A forensic artist presenting a face sets its colours from other evidence (a witness, hair found with the remains)
or leaves them neutral. Each colour is given as hue (degrees), saturation and value (0-1); the template's lip and
eyebrow regions get theirs, everything else the skin's; each region's outline is smoothed (the triangles' edges
zig-zag along a row of vertices) and fades out over EDGE_BLUR_TEXELS so that no seam shows. The texture is laid
on the template's own texture coordinates, so it fits every fitted head.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.draw import polygon

from facerecon.volume.errors import FaceReconError

from .template import Template

__all__ = ["DEFAULT_COLOURS", "Colours", "ColourError", "hsv_rgb", "parse_hsv", "texture", "texture_uv", "uv_tiles"]


class ColourError(FaceReconError, ValueError):
    """A colour that is not hue,saturation,value in range."""


@dataclass(frozen=True)
class Colours:
    """HSV triples: hue in degrees [0, 360), saturation and value in [0, 1]."""

    skin: tuple[float, float, float] = (24.0, 0.38, 0.78)  # a light-medium skin tone
    lips: tuple[float, float, float] = (355.0, 0.42, 0.62)
    brows: tuple[float, float, float] = (25.0, 0.45, 0.22)  # dark brown
    iris: tuple[float, float, float] = (30.0, 0.55, 0.35)  # brown (the eyes' meshes, :mod:`.eyes`)


DEFAULT_COLOURS = Colours()
TEXTURE_SIZE = 1024  # texels per side
OUTLINE_SMOOTHING_TEXELS = 8.0  # the outline's smoothing (a Gaussian's SD, ~2 mm at the lips)
EDGE_BLUR_TEXELS = 4.0  # the Gaussian's SD at TEXTURE_SIZE (~1 mm of skin at the lips, 0.24 mm per texel there)


def parse_hsv(text: str, what: str) -> tuple[float, float, float]:
    """``"24,0.38,0.78"`` as (24.0, 0.38, 0.78); `what` names the option in the error."""
    try:
        h, s, v = (float(x) for x in text.split(","))
    except ValueError:
        raise ColourError(f"{what}: expected HUE,SATURATION,VALUE (degrees, 0-1, 0-1), got {text!r}") from None
    if not (0.0 <= h < 360.0 and 0.0 <= s <= 1.0 and 0.0 <= v <= 1.0):
        raise ColourError(f"{what}: hue must lie in [0, 360), saturation and value in [0, 1]; got {text!r}")
    return h, s, v


def hsv_rgb(hsv: tuple[float, float, float]) -> np.ndarray:
    """An HSV triple (hue in degrees) as RGB in [0, 1]."""
    return np.array(colorsys.hsv_to_rgb(hsv[0] / 360.0, hsv[1], hsv[2]))


def uv_tiles(template: Template) -> int:
    """How many unit tiles side by side the template's UVs span along u (the ICT layout: 2, face and head)."""
    return max(1, int(np.ceil(float(template.uv[:, 0].max()) - 1e-9)))


def texture_uv(template: Template) -> np.ndarray:
    """The template's UVs scaled into one [0, 1] square (u / tiles), as the texture of :func:`texture` needs."""
    return template.uv / np.array([uv_tiles(template), 1.0])


def texture(template: Template, colours: Colours = DEFAULT_COLOURS, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(size, tiles x size, 3) uint8 RGB texture for :func:`texture_uv` (row 0 = v 1, as images are stored)."""
    face_uv, faces = template.face_uv, template.mesh.faces
    tiles = uv_tiles(template)
    uv = texture_uv(template)
    codes = {n: c for c, n in template.region_names.items()}
    # A triangle's region: that of most of its corners.
    corner = template.region[faces]
    region = np.where(corner[:, 1] == corner[:, 2], corner[:, 1], corner[:, 0])
    shape = (size, tiles * size)
    masks = {name: np.zeros(shape, np.float64) for name in ("lips", "eyebrows")}
    px = uv[face_uv] * (np.array(shape[::-1]) - 1)  # (F, 3, 2) in texels (column, row from the bottom)
    for name, mask in masks.items():
        for f in np.flatnonzero(region == codes.get(name)):
            rr, cc = polygon(shape[0] - 1 - px[f, :, 1], px[f, :, 0], shape=shape)
            mask[rr, cc] = 1.0
    out = np.broadcast_to(hsv_rgb(colours.skin), (*shape, 3)).copy()
    for name, hsv in (("lips", colours.lips), ("eyebrows", colours.brows)):
        # The region's outline follows the triangles' edges, which zig-zag where a row of the template's vertices
        # bounds it (the lower lip's border): the outline is smoothed first (blurred and cut at one half, which
        # takes out wiggles narrower than about the blur), then twice the blurred mask: the region keeps its own
        # colour up to its edge, and fades out beyond it.
        outline = ndimage.gaussian_filter(masks[name], OUTLINE_SMOOTHING_TEXELS * size / TEXTURE_SIZE) >= 0.5
        blurred = ndimage.gaussian_filter(outline.astype(np.float64), EDGE_BLUR_TEXELS * size / TEXTURE_SIZE)
        w = np.clip(2.0 * blurred, 0.0, 1.0)[..., None]
        out = out * (1.0 - w) + hsv_rgb(hsv) * w
    return np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
