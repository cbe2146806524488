"""The ground of one synthetic scene, drawn from its road layout (``kept_lib.synthetic.roads``).

Everything drawn on the ground (asphalt, sidewalks, lane markings, stop lines, crosswalks) is rasterised
once per scene into a top-down colour texture that the camera renderer samples per pixel, and into the
drivable-area map mask written for the devkit's map table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from kept_lib.synthetic.roads import (BOX_HALF, EDGE_LINE, LANE_WIDTH, PATH_STEP, ROAD_HALF_WIDTH, SIDEWALK_WIDTH,
                                      STOP_LINE_GAP, Intersection, Path, RoadLayout, layout_bounds)


@dataclass
class GroundRaster:
    """A top-down raster of the ground: pixel (row, col) covers global (y0 + row*res, x0 + col*res)."""

    image: np.ndarray  # (H, W, 3) uint8 colour texture, or (H, W) uint8 mask
    x0: float
    y0: float
    res: float  # metres per pixel


def _offset_polyline(path: Path, d: float, lo: int = 0, hi: int | None = None) -> np.ndarray:
    h = path.heading[lo:hi]
    xy = path.xy[lo:hi]
    return np.stack([xy[:, 0] - np.sin(h) * d, xy[:, 1] + np.cos(h) * d], axis=1)


def _band_polygons(path: Path, d_lo: float, d_hi: float, chunk: int = 16):
    """Quads (as vertex arrays) covering the band between offsets d_lo and d_hi, chunked so that tight
    turns (where an offset edge would fold over itself) still fill correctly."""
    n = len(path.xy)
    for lo in range(0, n - 1, chunk):
        hi = min(n, lo + chunk + 1)
        a = _offset_polyline(path, d_lo, lo, hi)
        b = _offset_polyline(path, d_hi, lo, hi)
        yield np.concatenate([a, b[::-1]])


def _markings(path: Path, skip: list[tuple[float, float]]):
    """(polyline, colour name) pieces of the lane markings of a road, skipping intersection boxes."""
    s = np.arange(len(path.xy)) * PATH_STEP
    keep = np.ones(len(s), dtype=bool)
    for a, b in skip:
        keep &= ~((s > a - 0.5) & (s < b + 0.5))
    dash = (s % 9.0) < 3.0
    lines = [(0.15, "yellow", keep), (-0.15, "yellow", keep)]
    for side in (1.0, -1.0):
        lines.append((side * LANE_WIDTH, "white", keep & dash))
        lines.append((side * EDGE_LINE, "white", keep))
    for d, colour, mask in lines:
        pts = _offset_polyline(path, d)
        # split the mask into runs of consecutive kept samples
        edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
        for start, stop in zip(edges[::2], edges[1::2]):
            if stop - start >= 2:
                yield pts[start:stop], colour


def _ribbon_skips(layout: RoadLayout, ribbon: Path) -> list[tuple[float, float]]:
    """Arc-length ranges of a ribbon that lie inside an intersection box (no markings there)."""
    if ribbon is layout.route:
        return [(it.route_s_in, it.route_s_out) for it in layout.intersections]
    skips = []
    for it in layout.intersections:
        rel = ribbon.xy - it.center
        dist = np.hypot(rel[:, 0], rel[:, 1])
        inside = np.flatnonzero(dist < BOX_HALF + 0.01)
        if len(inside):
            skips.append((inside[0] * PATH_STEP, inside[-1] * PATH_STEP))
    return skips


def _stop_and_crosswalk_polygons(inter: Intersection):
    """White polygons of the stop lines (incoming half of each arm) and zebra crosswalks."""
    polys = []
    for a in inter.arm_directions():
        left = np.array([-a[1], a[0]])  # incoming lanes (traffic heading -a) lie on the +left side of a
        c = inter.center
        r0, r1 = BOX_HALF + STOP_LINE_GAP - 0.25, BOX_HALF + STOP_LINE_GAP + 0.25
        polys.append(np.array([c + a * r0, c + a * r1, c + a * r1 + left * EDGE_LINE, c + a * r0 + left * EDGE_LINE]))
        # zebra stripes across the whole asphalt, between the box edge and the stop line... just inside it
        for k in np.arange(-ROAD_HALF_WIDTH + 0.5, ROAD_HALF_WIDTH - 0.4, 1.2):
            q0, q1 = BOX_HALF - 3.0, BOX_HALF - 0.3
            polys.append(np.array([c + a * q0 + left * k, c + a * q1 + left * k,
                                   c + a * q1 + left * (k + 0.6), c + a * q0 + left * (k + 0.6)]))
    return polys


def rasterise_ground(layout: RoadLayout, palette: dict, res: float, margin: float, rng: np.random.Generator) -> GroundRaster:
    """Paint grass, sidewalks, asphalt and markings into a colour texture at ``res`` m/pixel."""
    lo, hi = layout_bounds(layout, margin)
    width = int(np.ceil((hi[0] - lo[0]) / res)) + 1
    height = int(np.ceil((hi[1] - lo[1]) / res)) + 1
    # grass with a low-frequency mottle so the ground has texture (motion parallax for the encoder)
    noise = rng.uniform(-1.0, 1.0, size=(max(2, height // 16), max(2, width // 16))).astype(np.float32)
    noise_img = Image.fromarray(((noise + 1) * 127.5).astype(np.uint8)).resize((width, height), Image.BILINEAR)
    mottle = (np.asarray(noise_img, dtype=np.float32) / 127.5 - 1.0)[..., None]
    grass = np.asarray(palette["grass"], dtype=np.float32)
    base = np.clip(grass * (1.0 + 0.18 * mottle), 0, 255).astype(np.uint8)
    img = Image.fromarray(base, "RGB")
    draw = ImageDraw.Draw(img)

    def px(pts: np.ndarray) -> list[tuple[float, float]]:
        return [tuple(p) for p in ((pts - lo) / res)]

    line_px = max(1, int(round(0.15 / res)))
    for ribbon in layout.ribbons:
        for poly in _band_polygons(ribbon, -ROAD_HALF_WIDTH - SIDEWALK_WIDTH, ROAD_HALF_WIDTH + SIDEWALK_WIDTH):
            draw.polygon(px(poly), fill=tuple(palette["sidewalk"]))
    for ribbon in layout.ribbons:
        for poly in _band_polygons(ribbon, -ROAD_HALF_WIDTH, ROAD_HALF_WIDTH):
            draw.polygon(px(poly), fill=tuple(palette["asphalt"]))
    for inter in layout.intersections:
        c, r = inter.center, BOX_HALF + 0.5
        a = inter.arm_directions()
        draw.polygon(px(np.array([c + (a[0] + a[1]) * r, c + (a[1] + a[2]) * r, c + (a[2] + a[3]) * r,
                                  c + (a[3] + a[0]) * r])), fill=tuple(palette["asphalt"]))
    for ribbon in layout.ribbons:
        for pts, colour in _markings(ribbon, _ribbon_skips(layout, ribbon)):
            draw.line(px(pts), fill=tuple(palette[colour]), width=line_px)
    for inter in layout.intersections:
        for poly in _stop_and_crosswalk_polygons(inter):
            draw.polygon(px(poly), fill=tuple(palette["white"]))
    return GroundRaster(np.asarray(img), float(lo[0]), float(lo[1]), res)


def rasterise_drivable_mask(layout: RoadLayout, res: float) -> Image.Image:
    """The devkit's map mask: 255 on drivable asphalt, 0 elsewhere, with global (0, 0) at the bottom-left
    pixel (nuscenes.utils.map_mask.MapMask's convention) and ``res`` metres per pixel."""
    _, hi = layout_bounds(layout, 5.0)
    width, height = int(np.ceil(hi[0] / res)), int(np.ceil(hi[1] / res))
    img = Image.new("L", (width, height), 0)
    draw = ImageDraw.Draw(img)

    def px(pts: np.ndarray) -> list[tuple[float, float]]:
        return [(x / res, height - y / res) for x, y in pts]

    for ribbon in layout.ribbons:
        for poly in _band_polygons(ribbon, -ROAD_HALF_WIDTH, ROAD_HALF_WIDTH, chunk=32):
            draw.polygon(px(poly), fill=255)
    for inter in layout.intersections:
        c, r = inter.center, BOX_HALF + 0.5
        a = inter.arm_directions()
        draw.polygon(px(np.array([c + (a[0] + a[1]) * r, c + (a[1] + a[2]) * r, c + (a[2] + a[3]) * r,
                                  c + (a[3] + a[0]) * r])), fill=255)
    return img


def sample_ground(raster: GroundRaster, x: np.ndarray, y: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """Nearest-pixel colours of the texture at global points; ``outside`` (3,) where off the raster."""
    col = np.floor((x - raster.x0) / raster.res).astype(np.int64)
    row = np.floor((y - raster.y0) / raster.res).astype(np.int64)
    h, w = raster.image.shape[:2]
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.empty((len(x), 3), dtype=np.float32)
    out[:] = outside
    out[inside] = raster.image[row[inside], col[inside]]
    return out
