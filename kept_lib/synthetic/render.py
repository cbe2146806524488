"""Camera renderer: a perspective projection of the scene through a calibrated camera.

The ground is ray cast per pixel: every pixel's ray (through the camera's intrinsic, rotated by the
camera extrinsic and the ego pose) is intersected with the plane z = 0 and the scene's top-down ground
texture (asphalt, markings, stop lines, sidewalks, grass) is sampled there; rays above the horizon get the
sky. Fog, night headlights and sun glare act per pixel on the same rays. Boxes (agents, buildings, trees,
traffic-light poles and heads) are drawn on top with a painter's algorithm: far to near, back faces
culled, faces shaded by the sun, clipped against the near plane, lamps (brake lights, head lights, the
lit signal) drawn as small quads on their faces. The renderer returns the 2D corners of every box it
drew so tests can compare them with the devkit's projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from kept_lib.synthetic.ground import GroundRaster, sample_ground
from kept_lib.synthetic.sensors import Camera, yaw_matrix

NEAR_PLANE = 0.2  # m
FAR_CULL = 180.0  # boxes farther than this from the camera are not drawn, m

# Corner c = ix * 4 + iy * 2 + iz of a box: ix/iy/iz = 0 for -l/2, -w/2, 0 and 1 for +l/2, +w/2, h.
_CORNER_SIGNS = np.array([[ix, iy, iz] for ix in (0, 1) for iy in (0, 1) for iz in (0, 1)], dtype=np.float64)
# faces as corner loops, with their local outward normals (bottom face never faces a camera above ground)
_FACES = np.array([[4, 6, 7, 5], [0, 2, 3, 1], [2, 6, 7, 3], [0, 4, 5, 1], [1, 5, 7, 3]])
_FACE_NORMALS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])
FRONT, REAR, TOP = 0, 1, 4


@dataclass
class Appearance:
    """Per-scene lighting and weather."""

    lighting: str  # 'day', 'dusk' (low sun, glare) or 'night'
    weather: str  # 'clear' or 'rain'
    sky_zenith: np.ndarray  # (3,) colour
    sky_horizon: np.ndarray  # (3,)
    fog_colour: np.ndarray  # (3,)
    fog_distance: float  # m: distance at which 63 % of the colour is fog
    ambient: float  # light on surfaces not lit by the sun
    sun_dir: np.ndarray  # (3,) unit vector towards the sun (world)
    sun_strength: float  # diffuse sun light on surfaces
    glare: float  # strength of the sun's glow in the image
    headlights: bool  # the ego lights the road ahead (night)
    rain_layers: list[np.ndarray] | None = None  # (H, W) streak overlays, cycled per keyframe


@dataclass
class BoxSet:
    """Boxes to draw, all arrays of length N (world frame, z of the bottom face)."""

    centre: np.ndarray  # (N, 3) centre of the bottom face
    yaw: np.ndarray  # (N,)
    size: np.ndarray  # (N, 3) w, l, h
    colour: np.ndarray  # (N, 3)
    lamp: np.ndarray  # (N, 3) colour filling the front face (traffic-light heads), -1 where none
    lights: np.ndarray  # (N,) int: 0 none, 1 a vehicle with head/tail/brake lights
    braking: np.ndarray  # (N,) bool
    ids: np.ndarray  # (N,) int: agent index, -1 for scenery

    @staticmethod
    def concat(sets: list[BoxSet]) -> BoxSet:
        return BoxSet(*(np.concatenate([getattr(b, f) for b in sets]) for f in BoxSet.__dataclass_fields__))


def box_corners(centre: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(N, 8, 3) world corners of boxes in the corner order of _CORNER_SIGNS."""
    w, l, h = size[:, 0], size[:, 1], size[:, 2]
    local = np.empty((len(yaw), 8, 3))
    local[..., 0] = (_CORNER_SIGNS[:, 0] - 0.5)[None] * l[:, None]
    local[..., 1] = (_CORNER_SIGNS[:, 1] - 0.5)[None] * w[:, None]
    local[..., 2] = _CORNER_SIGNS[:, 2][None] * h[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = np.empty_like(local)
    out[..., 0] = c * local[..., 0] - s * local[..., 1] + centre[:, None, 0]
    out[..., 1] = s * local[..., 0] + c * local[..., 1] + centre[:, None, 1]
    out[..., 2] = local[..., 2] + centre[:, None, 2]
    return out


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (M, 3) against z >= NEAR_PLANE."""
    out = []
    m = len(poly)
    for i in range(m):
        a, b = poly[i], poly[(i + 1) % m]
        a_in, b_in = a[2] >= NEAR_PLANE, b[2] >= NEAR_PLANE
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_PLANE - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _project(points_cam: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(M, 2) pixel coordinates of camera-frame points with z > 0 (the devkit's view_points, normalised)."""
    uvw = points_cam @ k.T
    return uvw[:, :2] / uvw[:, 2:3]


class CameraRenderer:
    """Renders one camera of the rig.

    The camera is rigid on the ego and the ego drives on the plane z = 0, so where each pixel's ray meets
    the ground is fixed in the ego frame: it is computed once, and a frame only rotates those points by the
    ego pose before sampling the ground texture. Fog and headlight factors are fixed in the ego frame too
    and are cached per appearance.
    """

    def __init__(self, camera: Camera):
        self.camera = camera
        rays = camera.pixel_rays() @ camera.rotation.T  # (HW, 3) ego-frame directions
        norm = np.linalg.norm(rays, axis=1)
        self.unit_ego = rays / norm[:, None]  # (HW, 3)
        self.below = rays[:, 2] < -1e-9  # pixels that see the ground
        t = -camera.translation[2] / rays[self.below, 2]
        self.ground_ego = camera.translation[:2] + t[:, None] * rays[self.below, :2]  # (G, 2) ego frame
        self.ground_dist = t * norm[self.below]  # (G,) m along the ray
        self._look_cache: tuple[int, tuple] | None = None

    def pose(self, ego_xy: np.ndarray, ego_yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (camera -> world) and origin of the camera for an ego pose on the ground."""
        r_we = yaw_matrix(ego_yaw)
        r_wc = r_we @ self.camera.rotation
        origin = np.array([ego_xy[0], ego_xy[1], 0.0]) + r_we @ self.camera.translation
        return r_wc, origin

    def _look_terms(self, look: Appearance) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G, 1) texture weight, (G, 3) fog term, (HW, 3) background (sky) for an appearance."""
        if self._look_cache is not None and self._look_cache[0] == id(look):
            return self._look_cache[1]
        if look.headlights:
            along, lateral = self.ground_ego[:, 0], self.ground_ego[:, 1]
            beam = np.exp(-((along - 8.0) / 22.0) ** 2) * np.exp(-(lateral / (0.35 * np.abs(along) + 1.5)) ** 2)
            light = look.ambient + 1.1 * np.where(along > 1.0, beam, 0.0)
        else:
            light = np.full(len(self.ground_dist), look.ambient + look.sun_strength * max(0.0, float(look.sun_dir[2])) * 1.4)
        fog = 1.0 - np.exp(-self.ground_dist / look.fog_distance)
        weight = (np.minimum(light, 1.15) * (1 - fog))[:, None].astype(np.float32)
        fog_term = (look.fog_colour[None] * fog[:, None]).astype(np.float32)
        elevation = np.clip(self.unit_ego[:, 2] * 4.0, 0.0, 1.0)[:, None]
        sky = (look.sky_horizon[None] * (1 - elevation) + look.sky_zenith[None] * elevation).astype(np.float32)
        terms = (weight, fog_term, sky)
        self._look_cache = (id(look), terms)
        return terms

    def render(self, ego_xy: np.ndarray, ego_yaw: float, ground: GroundRaster, grass: np.ndarray, boxes: BoxSet,
               look: Appearance, frame_index: int = 0) -> tuple[Image.Image, dict[int, np.ndarray]]:
        """Render a frame.

        Args:
            ego_xy: (2,) ego position (global, m); the ego's z is 0.
            ego_yaw: ego heading, rad.
            ground: the scene's ground texture.
            grass: (3,) colour of the ground beyond the texture.
            boxes: everything standing on the ground.
            look: lighting and weather.
            frame_index: selects the rain streak layer.

        Returns:
            image: the RGB image (camera width x height).
            drawn: agent index -> (8, 2) projected corners (renderer corner order) of every agent box drawn
                with all corners in front of the camera (the numbers the devkit's view_points gives).
        """
        cam = self.camera
        weight, fog_term, sky = self._look_terms(look)
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        gx = ego_xy[0] + c * self.ground_ego[:, 0] - s * self.ground_ego[:, 1]
        gy = ego_xy[1] + s * self.ground_ego[:, 0] + c * self.ground_ego[:, 1]
        colour = sky.copy()
        colour[self.below] = sample_ground(ground, gx, gy, grass) * weight + fog_term
        if look.glare > 0:
            sun_ego = yaw_matrix(ego_yaw).T @ look.sun_dir
            cos_sun = self.unit_ego @ sun_ego
            glow = look.glare * (np.exp((cos_sun - 1.0) * 25.0) * 90.0 + np.exp((cos_sun - 1.0) * 400.0) * 255.0)
            colour += glow[:, None].astype(np.float32)
        if look.rain_layers:
            layer = look.rain_layers[frame_index % len(look.rain_layers)].reshape(-1)
            colour = colour * 0.9 + layer[:, None] * 70.0
        image = Image.fromarray(np.clip(colour, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3))
        r_wc, origin = self.pose(ego_xy, ego_yaw)
        drawn = self._draw_boxes(image, r_wc, origin, ego_xy, ego_yaw, boxes, look)
        return image, drawn

    def _draw_boxes(self, image: Image.Image, r_wc: np.ndarray, origin: np.ndarray, ego_xy: np.ndarray,
                    ego_yaw: float, boxes: BoxSet, look: Appearance) -> dict[int, np.ndarray]:
        cam = self.camera
        drawn: dict[int, np.ndarray] = {}
        if len(boxes.yaw) == 0:
            return drawn
        rel = boxes.centre[:, :2] - origin[:2]
        distance = np.hypot(rel[:, 0], rel[:, 1])
        # cheap cull before any corner maths: far boxes, and boxes well behind the camera's image plane
        optical_axis = r_wc[:2, 2] / max(np.linalg.norm(r_wc[:2, 2]), 1e-9)
        depth = rel @ optical_axis
        radius = 0.5 * np.hypot(boxes.size[:, 0], boxes.size[:, 1])
        keep = (distance < FAR_CULL) & (depth > -radius)
        if not np.any(keep):
            return drawn
        idx = np.flatnonzero(keep)
        corners = box_corners(boxes.centre[idx], boxes.yaw[idx], boxes.size[idx])  # (n, 8, 3)
        corners_cam = (corners - origin) @ r_wc  # row-vector form of r_wc.T @ (p - o)
        in_front = corners_cam[..., 2] > NEAR_PLANE
        uv = np.full(corners.shape[:2] + (2,), np.nan)
        uv[in_front] = _project(corners_cam[in_front], cam.intrinsic)
        all_front = np.all(in_front, axis=1)
        u, v = uv[..., 0], uv[..., 1]
        outside = all_front & ((np.where(in_front, u, -np.inf).max(axis=1) < 0)
                               | (np.where(in_front, u, np.inf).min(axis=1) > cam.width)
                               | (np.where(in_front, v, -np.inf).max(axis=1) < 0)
                               | (np.where(in_front, v, np.inf).min(axis=1) > cam.height))
        visible = np.any(in_front, axis=1) & ~outside
        if not np.any(visible):
            return drawn
        # per-face normals, facing test, shading and colour for all boxes at once
        cy, sy = np.cos(boxes.yaw[idx]), np.sin(boxes.yaw[idx])
        normals = np.empty((len(idx), 5, 3))
        normals[..., 0] = cy[:, None] * _FACE_NORMALS[None, :, 0] - sy[:, None] * _FACE_NORMALS[None, :, 1]
        normals[..., 1] = sy[:, None] * _FACE_NORMALS[None, :, 0] + cy[:, None] * _FACE_NORMALS[None, :, 1]
        normals[..., 2] = _FACE_NORMALS[None, :, 2]
        face_centres = corners[:, _FACES].mean(axis=2)  # (n, 5, 3)
        facing = np.einsum("nfk,nfk->nf", normals, origin - face_centres) > 0
        if look.headlights:
            fwd = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
            along = (boxes.centre[idx, :2] - ego_xy) @ fwd
            lit = look.ambient + np.where(along > 0, np.exp(-((along - 8.0) / 25.0) ** 2), 0.0)
            shade = lit[:, None] * np.array([0.9, 0.9, 0.8, 0.8, 1.0])[None]
        else:
            shade = look.ambient + look.sun_strength * np.clip(normals @ look.sun_dir, 0.0, None)
        fog = (1.0 - np.exp(-distance[idx] / look.fog_distance))[:, None, None]
        rgb = boxes.colour[idx][:, None, :] * np.minimum(shade, 1.2)[..., None]  # (n, 5, 3)
        has_lamp = boxes.lamp[idx, 0] >= 0
        rgb[has_lamp, FRONT] = boxes.lamp[idx][has_lamp]  # a lit signal is emissive: no shading
        rgb = np.clip(rgb * (1 - fog) + look.fog_colour * fog, 0, 255).astype(np.int64)
        lamp_polys = self._lamp_quads(boxes, idx, corners, facing, look, fog[:, 0, 0])
        draw = ImageDraw.Draw(image)
        for j in np.flatnonzero(visible)[np.argsort(-distance[idx][visible], kind="stable")]:
            for f in np.flatnonzero(facing[j]):
                colour = (int(rgb[j, f, 0]), int(rgb[j, f, 1]), int(rgb[j, f, 2]))
                loop = _FACES[f]
                if all_front[j]:
                    draw.polygon([(uv[j, q, 0], uv[j, q, 1]) for q in loop], fill=colour)
                else:
                    self._fill(draw, corners_cam[j, loop], colour)
            for quad_world, colour in lamp_polys.get(j, ()):
                self._fill(draw, (quad_world - origin) @ r_wc, colour)
            b = idx[j]
            if boxes.ids[b] >= 0 and all_front[j]:
                drawn[int(boxes.ids[b])] = uv[j].copy()
        return drawn

    @staticmethod
    def _lamp_quads(boxes: BoxSet, idx: np.ndarray, corners: np.ndarray, facing: np.ndarray, look: Appearance,
                    fog: np.ndarray) -> dict[int, list[tuple[np.ndarray, tuple[int, int, int]]]]:
        """World quads of tail/brake lamps (rear face) and, at night, head lamps (front face) per box."""
        out: dict[int, list] = {}
        night = look.headlights
        for j in np.flatnonzero(boxes.lights[idx] > 0):
            b = idx[j]
            tail = (255, 35, 30) if boxes.braking[b] else ((200, 20, 20) if night else (110, 15, 15))
            for face, rgb in ((REAR, tail), (FRONT, (255, 250, 215) if night else None)):
                if rgb is None or not facing[j, face]:
                    continue
                quad = corners[j, _FACES[face]]  # loop: bottom-a, bottom-b, top-b, top-a
                across, up = quad[1] - quad[0], quad[2] - quad[1]
                outward = 0.02 * (quad.mean(axis=0) - corners[j].mean(axis=0))
                colour = np.array(rgb, dtype=np.float64) * (1 - fog[j]) + look.fog_colour * fog[j]
                colour_t = tuple(int(x) for x in np.clip(colour, 0, 255))
                for lo, hi in ((0.04, 0.24), (0.76, 0.96)):
                    lamp = np.array([quad[0] + across * lo + up * 0.45, quad[0] + across * hi + up * 0.45,
                                     quad[0] + across * hi + up * 0.65, quad[0] + across * lo + up * 0.65]) + outward
                    out.setdefault(j, []).append((lamp, colour_t))
        return out

    def _fill(self, draw: ImageDraw.ImageDraw, poly_cam: np.ndarray, rgb: tuple[int, int, int]) -> None:
        if np.all(poly_cam[:, 2] >= NEAR_PLANE):
            pts = _project(poly_cam, self.camera.intrinsic)
        else:
            clipped = _clip_near(poly_cam)
            if len(clipped) < 3:
                return
            pts = _project(clipped, self.camera.intrinsic)
        draw.polygon([(float(p[0]), float(p[1])) for p in pts], fill=rgb)


def rain_layers(rng: np.random.Generator, width: int, height: int, n_layers: int = 3) -> list[np.ndarray]:
    """Streak overlays (H, W) in [0, 1] for rainy scenes: short slanted bright lines."""
    layers = []
    n_streaks = max(8, width * height // 90)
    length = max(3, height // 14)
    for _ in range(n_layers):
        layer = np.zeros((height, width), dtype=np.float32)
        r0 = rng.integers(-length, height, size=n_streaks)
        c0 = rng.integers(0, width, size=n_streaks)
        slope = rng.uniform(0.1, 0.3)
        steps = np.arange(length)
        rows = r0[:, None] + steps[None]
        cols = c0[:, None] + np.round(steps[None] * slope).astype(np.int64)
        ok = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
        layer[rows[ok], cols[ok]] = rng.uniform(0.3, 0.8)
        layers.append(layer)
    return layers
