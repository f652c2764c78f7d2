"""An embedded synthetic dataset in the exact KITTI layout (``mononerd make-synthetic``).

Each frame is a street scene made of boxes, rendered by ray casting (NumPy,
vectorised over rays; no torch):

- a flat textured ground (asphalt road with dashed lane lines, grass beyond),
  a sky gradient with haze, unlabelled buildings along the road;
- cars (and some vans) built from a body, a cabin and two wheel axles, with
  a front and a back that differ (head lights and a grille, a light windscreen;
  red tail lights and a number plate, a dark rear window), so the heading is
  visible over the full turn, not only up to a half turn,
  optionally pedestrians (legs, torso, head) and cyclists (bike, rider, head),
  with KITTI-like sizes, random colours, headings mostly along the road, at
  3-60 m, placed without overlap;
- left / right images with KITTI-like P2 / P3 (0.54 m baseline; full size
  375 x 1242 or any ``H x W``, the intrinsics scaled with the size);
- a 64-beam, 360-degree LiDAR scan cast from a Velodyne pose (KITTI's
  ``Tr_velo_to_cam``, ``R0_rect``), written in the Velodyne frame;
- labels: 3D boxes (bottom centre, camera-rect), 2D boxes = the projected 3D
  box corners clipped to the image, truncation = 1 - (clipped / unclipped 2D
  box area), occlusion from the rendered visibility (visible / own silhouette:
  >= 0.95 -> 0, >= 0.5 -> 1, else 2), alpha = ry - atan2(x, z); objects whose
  box is under ``min_label_height`` px tall are written as DontCare; objects
  with no visible pixel are not written.

Layout: ``OUT/training/{image_2,image_3,calib,label_2,velodyne}``,
``OUT/ImageSets/{train,val}.txt``. Frame i is generated from
``np.random.default_rng([seed, i])``: the dataset is the same for a seed
whatever the number of worker processes.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np

from mononerd.cli import reports_errors
from mononerd.data.kitti_format import (
    KITTI_P2,
    Calibration,
    anno_from_objects,
    write_calib,
    write_label_file,
)
from mononerd.geometry import image_boxes_and_truncation, rect_intersection_paired, ry_to_alpha

__all__ = [
    "SyntheticConfig",
    "SyntheticFrame",
    "configure_parser",
    "ensure_synthetic",
    "make_synthetic",
    "render_frame",
    "run_cli",
]

# KITTI's calibration (drive 2011_09_26), used as the base camera / LiDAR rig
_KITTI_SIZE = (375, 1242)
_KITTI_F, _KITTI_CX, _KITTI_CY = KITTI_P2[0, 0], KITTI_P2[0, 2], KITTI_P2[1, 2]
_R0_RECT = np.array(
    [
        [0.9999239, 0.00983776, -0.007445048],
        [-0.009869795, 0.9999421, -0.004278459],
        [0.007402527, 0.004351614, 0.9999631],
    ]
)
_TR_VELO_TO_CAM = np.array(
    [
        [0.007533745, -0.9999714, -0.000616602, -0.004069766],
        [0.01480249, 0.0007280733, -0.9998902, -0.07631618],
        [0.9998621, 0.00752379, 0.01480755, -0.2717806],
    ]
)
# HDL-64E elevation angles (degrees): upper block 1/3 deg, lower block 1/2 deg apart
_BEAMS = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)])
# mean (h, w, l) and relative spread
_SIZES = {
    "Car": ((1.53, 1.63, 3.88), (0.09, 0.06, 0.1)),
    "Van": ((2.2, 1.9, 5.0), (0.06, 0.05, 0.08)),
    "Pedestrian": ((1.76, 0.66, 0.84), (0.07, 0.12, 0.2)),
    "Cyclist": ((1.74, 0.6, 1.76), (0.05, 0.12, 0.08)),
}
_CAR_COLOURS = np.array(
    [
        [0.85, 0.85, 0.85],
        [0.6, 0.62, 0.65],
        [0.12, 0.12, 0.13],
        [0.65, 0.08, 0.07],
        [0.1, 0.2, 0.55],
        [0.35, 0.36, 0.38],
        [0.8, 0.75, 0.55],
        [0.15, 0.35, 0.2],
    ]
)
_GLASS = (0.1, 0.12, 0.16)
_TYRE = (0.04, 0.04, 0.045)
_SKIN = (0.78, 0.6, 0.5)
_TO_LIGHT = np.array([0.35, -0.85, -0.4]) / np.linalg.norm([0.35, -0.85, -0.4])
# texture codes of the primitives
_PLAIN, _BODY, _WINDOWS, _CABIN, _VAN = 0, 1, 2, 3, 4
# per body texture, the rows (y in [-1, 1] down the end face) of its lights and plate
_LIGHT_ROWS = {_BODY: ((-0.85, -0.2), (0.0, 0.6)), _VAN: ((0.1, 0.45), (0.5, 0.8))}
# the front / back cues of a car (emitted, not shaded): head lights, tail lights,
# a grille, a number plate; a light windscreen and a dark rear window
_HEAD_LIGHT = (1.0, 0.96, 0.82)
_TAIL_LIGHT = (0.85, 0.06, 0.04)
_GRILLE = (0.05, 0.05, 0.05)
_PLATE = (0.92, 0.92, 0.88)
_WINDSCREEN = (0.5, 0.6, 0.7)
_REAR_WINDOW = (0.02, 0.02, 0.03)
# object ids in the id buffer (labelled objects are >= 0)
GROUND, SKY, STATIC = -1, -2, -3


@dataclass(frozen=True)
class SyntheticConfig:
    """What a synthetic frame contains.

    ``size``: image (H, W); the intrinsics are KITTI's scaled by W/1242, H/375.
    ``objects``: inclusive range of placed objects per frame. ``pedestrians``:
    also place pedestrians and cyclists. ``lidar_azimuths``: LiDAR columns over
    360 degrees (64 beams each). ``min_label_height``: 2D boxes lower than this
    (px) are labelled DontCare. ``val_fraction``: the last part of the frames
    goes to ``val.txt``. ``png_compress_level``: 0-9 (1 = fast).
    """

    size: tuple[int, int] = _KITTI_SIZE
    objects: tuple[int, int] = (4, 12)
    pedestrians: bool = True
    van_fraction: float = 0.1
    buildings: tuple[int, int] = (2, 6)
    lidar_azimuths: int = 1800
    lidar_max_range: float = 120.0
    min_label_height: float = 10.0
    val_fraction: float = 0.5
    png_compress_level: int = 1


@dataclass
class SyntheticFrame:
    """One rendered frame (what :func:`make_synthetic` writes, plus render buffers).

    ``image_2``/``image_3`` uint8 ``[H, W, 3]``; ``depth_2`` float32 ``[H, W]``:
    camera-rect z of the surface seen by each left-image pixel (inf for sky);
    ``ids_2`` int32 ``[H, W]``: object index seen (>= 0), or GROUND / SKY /
    STATIC; ``points`` float32 ``[N, 4]`` Velodyne frame; ``anno`` the label
    annotation (:mod:`mononerd.data.kitti_format`); ``label_of_object[k]`` =
    the label row of object k (-1 if not written); ``boxes`` ``[K, 7]`` camera
    boxes of all placed objects; ``visible_fraction [K]``: visible pixels / own
    silhouette pixels in the left image (0 when not in the image).
    """

    frame_id: str
    image_2: np.ndarray
    image_3: np.ndarray
    depth_2: np.ndarray
    ids_2: np.ndarray
    calib: Calibration
    points: np.ndarray
    anno: dict
    label_of_object: np.ndarray
    boxes: np.ndarray
    names: list = field(default_factory=list)
    visible_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0))


# ---------------------------------------------------------------------------
# scene
# ---------------------------------------------------------------------------
@dataclass
class _Prims:
    """Oriented boxes (the renderable primitives), all arrays over K primitives.

    Local axes of a primitive with yaw ry (camera-rect frame): e_l = (cos ry, 0,
    -sin ry) (length), e_y = (0, 1, 0) (down), e_w = (sin ry, 0, cos ry) (width).
    """

    centre: np.ndarray  # [K, 3]
    ry: np.ndarray  # [K]
    half: np.ndarray  # [K, 3] half sizes along (e_l, e_y, e_w)
    albedo: np.ndarray  # [K, 3]
    texture: np.ndarray  # [K] texture code
    owner: np.ndarray  # [K] object index, or STATIC

    @property
    def axes(self) -> np.ndarray:
        """[K, 3, 3]: rows e_l, e_y, e_w."""
        c, s = np.cos(self.ry), np.sin(self.ry)
        z, o = np.zeros_like(c), np.ones_like(c)
        return np.stack(
            [np.stack([c, z, -s], -1), np.stack([z, o, z], -1), np.stack([s, z, c], -1)], 1
        )

    def corners(self) -> np.ndarray:
        """[K, 8, 3] corners in camera-rect."""
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
        local = signs[None] * self.half[:, None, :]  # [K, 8, 3]
        return self.centre[:, None, :] + np.einsum("kpa,kab->kpb", local, self.axes)


@dataclass
class _Scene:
    ground_y: float
    road_x: float
    road_half: float
    tex_dir: np.ndarray  # [4, 2] ground texture wave vectors (x, z)
    tex_phase: np.ndarray  # [4]
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    prims: _Prims
    names: list  # per object
    boxes: np.ndarray  # [K, 7] camera boxes of the objects


def _camera(rng: np.random.Generator, size: tuple[int, int]) -> Calibration:
    """KITTI-like P2 / P3 for an image size, with a little per-frame jitter."""
    H, W = size
    sx, sy = W / _KITTI_SIZE[1], H / _KITTI_SIZE[0]
    f = _KITTI_F * rng.uniform(0.98, 1.0)
    fx, fy = f * sx, f * sy
    cx = (_KITTI_CX + rng.uniform(-4, 4)) * sx
    cy = (_KITTI_CY + rng.uniform(-3, 3)) * sy
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # camera centres in camera-rect (camera 2 is 6 cm left of camera 0, camera 3 0.47 m right)
    t2 = np.array([0.06, 0.0003, 0.0027])
    t3 = np.array([-0.4739, 0.003, 0.0027])
    P2 = np.concatenate([K, (K @ t2)[:, None]], 1)
    P3 = np.concatenate([K, (K @ t3)[:, None]], 1)
    P0 = np.concatenate([K, np.zeros((3, 1))], 1)
    extra = {"P0": P0, "P1": np.concatenate([K, (K @ np.array([-0.5372, 0.0, 0.0]))[:, None]], 1)}
    return Calibration(P2, _R0_RECT.copy(), _TR_VELO_TO_CAM.copy(), P3, extra)


def _object_prims(name: str, box: np.ndarray, rng: np.random.Generator) -> list[tuple]:
    """The primitives of one object: (centre, half sizes, albedo, texture) tuples.

    Parts are given in fractions of the box: length span [a0, a1] * l along the
    heading, heights [y0, y1] * h above the ground, half width * w; together they
    touch all six faces of the labelled box (so its 2D box is tight).
    """
    x, y, z, h, w, l, ry = box
    el = np.array([np.cos(ry), 0.0, -np.sin(ry)])

    def part(a0, a1, y0, y1, half_w, colour, tex=_PLAIN):
        centre = np.array([x, y - 0.5 * (y0 + y1) * h, z]) + 0.5 * (a0 + a1) * l * el
        return centre, np.array([0.5 * (a1 - a0) * l, 0.5 * (y1 - y0) * h, half_w * w]), colour, tex

    if name in ("Car", "Van"):
        paint = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] * rng.uniform(0.85, 1.1)
        paint = np.clip(paint + rng.normal(0, 0.03, 3), 0, 1)
        axle = (0.0, 0.3, 0.48, _TYRE)
        if name == "Car":
            return [
                part(-0.5, 0.5, 0.18, 0.62, 0.5, paint, _BODY),
                part(-0.33, 0.22, 0.62, 1.0, 0.43, _GLASS, _CABIN),
                part(0.22, 0.42, *axle),
                part(-0.42, -0.22, *axle),
            ]
        return [
            part(-0.5, 0.5, 0.15, 1.0, 0.5, paint, _VAN),
            part(0.22, 0.42, *axle),
            part(-0.42, -0.22, *axle),
        ]
    clothes = np.clip(rng.uniform(0.05, 0.8, 3), 0, 1)
    if name == "Pedestrian":
        legs = np.clip(rng.uniform(0.05, 0.5, 3), 0, 1)
        return [
            part(-0.3, 0.3, 0.0, 0.48, 0.3, legs),
            part(-0.5, 0.5, 0.48, 0.86, 0.5, clothes),
            part(-0.22, 0.22, 0.86, 1.0, 0.22, _SKIN),
        ]
    # cyclist
    frame_colour = np.clip(rng.uniform(0.1, 0.9, 3), 0, 1)
    return [
        part(-0.5, 0.5, 0.0, 0.55, 0.12, frame_colour),
        part(-0.25, 0.1, 0.5, 0.86, 0.5, clothes),
        part(-0.15, 0.02, 0.86, 1.0, 0.2, _SKIN),
    ]


def _place_objects(rng: np.random.Generator, cfg: SyntheticConfig, road_x: float, road_half: float):
    """Names and non-overlapping camera boxes (x, y, z, h, w, l, ry) on the ground."""
    n_target = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    names, boxes = [], []
    rects = np.zeros((0, 5))
    for _ in range(n_target * 6):
        if len(names) >= n_target:
            break
        u = rng.random()
        if cfg.pedestrians and u < 0.15:
            name = "Pedestrian"
        elif cfg.pedestrians and u < 0.25:
            name = "Cyclist"
        else:
            name = "Van" if rng.random() < cfg.van_fraction else "Car"
        mean, spread = _SIZES[name]
        h, w, l = np.asarray(mean) * (1.0 + np.asarray(spread) * rng.normal(0, 1, 3))
        z = rng.uniform(3.0, 60.0)
        if name in ("Car", "Van"):
            # on the road, mostly along it; some parked at the kerb, a few random
            lane = rng.integers(-1, 2)
            x = road_x + lane * 3.5 + rng.normal(0, 0.5)
            if rng.random() < 0.25:
                x = road_x + rng.choice([-1, 1]) * (road_half - 1.0 + rng.normal(0, 0.2))
            ry = (np.pi / 2 if rng.random() < 0.5 else -np.pi / 2) + rng.normal(0, 0.08)
            if rng.random() < 0.15:
                ry = rng.uniform(-np.pi, np.pi)
        else:
            x = road_x + rng.choice([-1, 1]) * rng.uniform(road_half - 1.5, road_half + 4.0)
            if rng.random() < 0.3:
                x = rng.uniform(-0.7, 0.7) * z
            ry = rng.uniform(-np.pi, np.pi)
        box = np.array([x, 0.0, z, h, w, l, ry])
        # all corners in front of the camera and near its field of view
        corners_z = z + np.array([-1, 1]) * 0.5 * np.hypot(l, w)
        if corners_z.min() < 1.5 or abs(x) > 0.9 * z + 4.0:
            continue
        rect = np.array([x, z, l + 0.6, w + 0.6, -ry])
        if rects.shape[0] and rect_intersection_paired(rects, rect[None]).max() > 0:
            continue
        rects = np.concatenate([rects, rect[None]])
        names.append(name)
        boxes.append(box)
    return names, np.asarray(boxes, dtype=np.float64).reshape(-1, 7), rects


def _make_scene(rng: np.random.Generator, cfg: SyntheticConfig) -> _Scene:
    ground_y = rng.uniform(1.6, 1.72)
    road_x = rng.normal(0.0, 1.0)
    road_half = rng.uniform(6.0, 9.0)
    names, boxes, rects = _place_objects(rng, cfg, road_x, road_half)
    boxes[:, 1] = ground_y
    parts: list[tuple] = []
    owner: list[int] = []
    yaws: list[float] = []
    for k, (name, box) in enumerate(zip(names, boxes)):
        for p in _object_prims(name, box, rng):
            parts.append(p)
            owner.append(k)
            yaws.append(box[6])
    # buildings along the road (unlabelled), not overlapping the objects
    n_build = int(rng.integers(cfg.buildings[0], cfg.buildings[1] + 1))
    for _ in range(n_build):
        side = rng.choice([-1, 1])
        depth = rng.uniform(6, 14)
        x = road_x + side * (road_half + rng.uniform(3, 10) + depth / 2)
        z = rng.uniform(8, 90)
        length, height = rng.uniform(8, 25), rng.uniform(5, 14)
        ry = np.pi / 2 + rng.normal(0, 0.05)  # facade parallel to the road
        rect = np.array([x, z, length, depth, -ry])
        if rects.shape[0] and rect_intersection_paired(rects, rect[None]).max() > 0:
            continue
        rects = np.concatenate([rects, rect[None]])
        palette = np.array([[0.7, 0.65, 0.55], [0.6, 0.35, 0.28], [0.55, 0.56, 0.58]])
        colour = np.clip(palette[rng.integers(3)] * rng.uniform(0.8, 1.1), 0, 1)
        centre = np.array([x, ground_y - height / 2, z])
        parts.append((centre, np.array([length / 2, height / 2, depth / 2]), colour, _WINDOWS))
        owner.append(STATIC)
        yaws.append(ry)
    if parts:
        prims = _Prims(
            centre=np.array([p[0] for p in parts]),
            ry=np.array(yaws),
            half=np.array([p[1] for p in parts]),
            albedo=np.array([p[2] for p in parts], dtype=np.float64),
            texture=np.array([p[3] for p in parts]),
            owner=np.array(owner),
        )
    else:
        empty3 = np.zeros((0, 3))
        prims = _Prims(empty3, np.zeros(0), empty3, empty3, np.zeros(0, int), np.zeros(0, int))
    theta = rng.uniform(0, np.pi, 4)
    freq = np.array([0.7, 2.3, 6.1, 17.0]) * rng.uniform(0.8, 1.2, 4)
    tex_dir = np.stack([np.cos(theta), np.sin(theta)], 1) * freq[:, None]
    return _Scene(
        ground_y=ground_y,
        road_x=road_x,
        road_half=road_half,
        tex_dir=tex_dir,
        tex_phase=rng.uniform(0, 2 * np.pi, 4),
        sky_top=np.array([0.32, 0.52, 0.85]) * rng.uniform(0.9, 1.05),
        sky_horizon=np.array([0.78, 0.84, 0.9]) * rng.uniform(0.95, 1.02),
        prims=prims,
        names=names,
        boxes=boxes,
    )


# ---------------------------------------------------------------------------
# ray casting
# ---------------------------------------------------------------------------
def _ground_albedo(scene: _Scene, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """[3, ...] float32 ground colour at ground points (x, z): asphalt road with
    dashed lane lines and edge lines, grass beyond; the texture (four plane
    waves) fades with distance so that it does not alias."""
    x = x.astype(np.float32, copy=False)
    z = z.astype(np.float32, copy=False)
    n = np.zeros_like(x)
    for k, amp in enumerate((0.05, 0.035, 0.02, 0.02)):
        fx, fz = float(scene.tex_dir[k, 0]), float(scene.tex_dir[k, 1])
        freq = float(np.hypot(fx, fz))
        fade = np.clip(1.0 - np.abs(z) * np.float32(freq / 150.0), 0.0, 1.0)
        n += np.float32(amp) * fade * np.sin(fx * x + fz * z + float(scene.tex_phase[k]))
    adx = np.abs(x - np.float32(scene.road_x))
    road = adx < np.float32(scene.road_half)
    dash = (z - np.floor(z * np.float32(1 / 9.0)) * np.float32(9.0)) < 3.0
    lane = (np.abs(adx - 1.75) < 0.07) & dash
    edge = np.abs(adx - np.float32(scene.road_half - 0.3)) < 0.08
    paint = (lane | edge) & road
    grey = 0.33 + n
    grass = 0.3 + 1.5 * n
    out = np.empty((3,) + x.shape, dtype=np.float32)
    for c, (g, r) in enumerate(((1.0, 0.95), (1.0, 1.3), (1.03, 0.6))):
        ch = np.where(road, grey * np.float32(g), grass * np.float32(r))
        out[c] = np.where(paint, np.float32(0.88), ch)
    return out


def _slab(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray):
    """Ray / box intersection in the box frame: origin [3], dirs [3, ...], half [3].

    Returns ``(t, axis, hit)``: entry distance (in units of ``dirs``), the entry
    face's axis (0..2) and whether the ray enters the box in front of the origin.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        o = origin.reshape((3,) + (1,) * (dirs.ndim - 1)).astype(dirs.dtype)
        h = half.reshape(o.shape).astype(dirs.dtype)
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    t_near = tmin.max(axis=0)
    t_far = tmax.min(axis=0)
    hit = (t_near <= t_far) & (t_near > 1e-4)
    return t_near, tmin.argmax(axis=0), hit


def _ends(local_hit: np.ndarray, axis: np.ndarray, half: np.ndarray):
    """Where hits lie on the two end faces of a primitive (the faces normal to e_l):
    ``(front, rear, w, y)`` with ``w`` in [-1, 1] across the face (e_w) and ``y`` in
    [-1, 1] down it (-1: top)."""
    inv = np.float32(1.0) / np.maximum(half, 1e-6).astype(np.float32)
    on_end = axis == 0
    front = on_end & (local_hit[0] > 0)
    return front, on_end & ~front, local_hit[2] * inv[2], local_hit[1] * inv[1]


def _paint(colour: np.ndarray, mask: np.ndarray, rgb, scale=1.0) -> np.ndarray:
    """``colour`` [3, ...] with ``rgb * scale`` where ``mask``."""
    value = np.asarray(rgb, np.float32).reshape((3,) + (1,) * mask.ndim) * scale
    return np.where(mask[None], value, colour)


def _car_cues(colour, tex, local_hit, axis, half, shade):
    """The front / back cues of a car's or van's body (``_BODY``, ``_VAN``) or cabin.

    The front is the +e_l end (the heading). The body's front face carries two
    head lights at its outer thirds and a dark grille between; its rear face two
    wider red tail lights and a light number plate. The cabin's front face is a
    light windscreen, its rear face a dark rear window. Lights are emitted (not
    shaded), so they read at any light direction.
    """
    front, rear, w, y = _ends(local_hit, axis, half)
    aw = np.abs(w)
    if tex in _LIGHT_ROWS:
        (l0, l1), (p0, p1) = _LIGHT_ROWS[tex]
        lights = (y > l0) & (y < l1)
        colour = _paint(colour, front & lights & (aw > 0.55) & (aw < 0.92), _HEAD_LIGHT)
        colour = _paint(colour, front & lights & (aw < 0.45), _GRILLE)
        colour = _paint(colour, rear & lights & (aw > 0.45) & (aw < 0.95), _TAIL_LIGHT)
        return _paint(colour, rear & (aw < 0.25) & (y > p0) & (y < p1), _PLATE)
    framed = (aw < 0.85) & (y > -0.8) & (y < 0.85)
    colour = _paint(colour, front & framed, _WINDSCREEN, shade)
    return _paint(colour, rear & framed, _REAR_WINDOW)


def _shade_prim(prims: _Prims, k: int, local_hit: np.ndarray, axis: np.ndarray, dirs_local):
    """Colour [3, ...] of primitive k at local hit points [3, ...] (Lambert + texture)."""
    d_axis = np.take_along_axis(dirs_local, axis[None], 0)[0]
    sign = -np.sign(d_axis)
    to_light = (prims.axes[k] @ _TO_LIGHT).astype(np.float32)  # in the box frame
    lambert = np.maximum(np.choose(axis, to_light) * sign, 0)
    shade = 0.45 + 0.55 * lambert
    tex = prims.texture[k]
    if tex in (_BODY, _VAN):  # a slight vertical gradient and a darker stripe
        rel = local_hit[1] * np.float32(1.0 / max(prims.half[k, 1], 1e-6))
        shade = shade * (0.92 + 0.08 * rel)
        shade = np.where(np.abs(rel - 0.2) < 0.08, shade * 0.6, shade)
    base = prims.albedo[k].astype(np.float32)
    colour = shade[None] * base.reshape((3,) + (1,) * shade.ndim)
    if tex in (_BODY, _VAN, _CABIN):
        colour = _car_cues(colour, tex, local_hit, axis, prims.half[k], shade[None])
    if tex == _WINDOWS:  # a grid of windows on the walls
        along = np.where(axis == 0, local_hit[2], local_hit[0])
        wx = (along - np.floor(along * np.float32(1 / 3.2)) * np.float32(3.2)) < 1.6
        yy = local_hit[1]
        wy = (yy - np.floor(yy * np.float32(1 / 3.0)) * np.float32(3.0)) < 1.4
        window = wx & wy & (axis != 1)
        glass = np.float32([0.15, 0.2, 0.28]).reshape((3,) + (1,) * shade.ndim) * shade[None]
        colour = np.where(window[None], glass, colour)
    return colour


def _cast(scene: _Scene, origin: np.ndarray, dirs: np.ndarray, regions, want_colour: bool = True):
    """Cast rays ``origin + t dirs`` ([3, ...] directions) against ground and primitives.

    ``regions[k]``: a tuple of slices into the ray grid where primitive k can be
    hit (None: skip it). Returns ``(colour [3, ...] or None, t [...] (inf: no hit),
    ids [...], own: object -> [(region, hit mask)] of its primitives (occluded or
    not), reflectance [...] for the LiDAR)``.
    """
    shape = dirs.shape[1:]
    dy = dirs[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dy > 1e-6, (scene.ground_y - origin[1]) / dy, np.inf).astype(np.float32)
    gx = float(origin[0]) + t_ground * dirs[0]
    gz = float(origin[2]) + t_ground * dirs[2]
    ground = np.isfinite(t_ground)
    t = t_ground
    ids = np.where(ground, GROUND, SKY).astype(np.int32)
    colour = np.zeros((3,) + shape, dtype=np.float32) if want_colour else None
    refl = np.where(ground, 0.25, 0.0).astype(np.float32)
    own: dict[int, list] = {}
    prims = scene.prims
    axes = prims.axes.astype(np.float32)
    for k in range(prims.centre.shape[0]):
        reg = regions[k]
        if reg is None:
            continue
        d = dirs[(slice(None),) + reg]
        if d.size == 0:
            continue
        R = axes[k]
        dl = np.tensordot(R, d, 1)  # [3, ...] in the box frame
        ol = (R @ (origin - prims.centre[k])).astype(np.float32)
        tk, axis, hit = _slab(ol, dl, prims.half[k])
        owner = int(prims.owner[k])
        if owner >= 0:
            own.setdefault(owner, []).append((reg, hit))
        t_reg = t[reg]  # views into the buffers
        closer = hit & (tk < t_reg)
        if not closer.any():
            continue
        tk_c = tk[closer]
        t_reg[closer] = tk_c
        ids[reg][closer] = owner
        refl[reg][closer] = float(prims.albedo[k].mean()) * 0.8 + 0.1
        if want_colour:
            dl_c = dl[:, closer]
            local_hit = ol[:, None] + tk_c[None] * dl_c
            colour[(slice(None),) + reg][:, closer] = _shade_prim(
                prims, k, local_hit, axis[closer], dl_c
            )
    if want_colour:  # the ground's colour where it is still the nearest surface
        seen = ids == GROUND
        colour[:, seen] = _ground_albedo(scene, gx[seen], gz[seen])
    return colour, t, ids, own, refl


def _image_regions(scene: _Scene, P: np.ndarray, size: tuple[int, int]) -> list:
    """Per primitive, the pixel rectangle (row slice, column slice) that can see it."""
    H, W = size
    corners = scene.prims.corners()
    out = []
    for c in corners:
        h = c @ P[:, :3].T + P[:, 3]
        if (h[:, 2] <= 1e-3).any():
            out.append((slice(0, H), slice(0, W)))
            continue
        u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
        u0, u1 = int(np.floor(u.min())), int(np.ceil(u.max())) + 1
        v0, v1 = int(np.floor(v.min())), int(np.ceil(v.max())) + 1
        u0, u1, v0, v1 = max(u0, 0), min(u1, W), max(v0, 0), min(v1, H)
        out.append((slice(v0, v1), slice(u0, u1)) if u1 > u0 and v1 > v0 else None)
    return out


def _pixel_rays(P: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (camera-rect) and float32 ray directions [3, H, W] through pixel
    centres (integer pixel coordinates), scaled so that the z component is 1."""
    H, W = size
    M = P[:, :3]
    Minv = np.linalg.inv(M)
    centre = -Minv @ P[:, 3]
    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    m = Minv.astype(np.float32)
    d = np.empty((3, H, W), dtype=np.float32)
    for i in range(3):
        d[i] = m[i, 0] * u + m[i, 1] * v + m[i, 2]
    d[:2] /= d[2]
    d[2] = 1.0
    return centre, d


def _render(scene: _Scene, P: np.ndarray, size: tuple[int, int]):
    """(uint8 image [H, W, 3], depth z [H, W] (inf = sky), ids [H, W], own silhouettes)."""
    centre, dirs = _pixel_rays(P, size)
    colour, t, ids, own, _ = _cast(scene, centre, dirs, _image_regions(scene, P, size))
    finite = np.isfinite(t)
    z = np.where(finite, float(centre[2]) + t * dirs[2], np.float32(np.inf))
    # sky gradient by ray elevation, haze growing with distance
    dy = dirs[1]
    elev = np.clip(dy * np.float32(-4.0) / np.sqrt(dy * dy + np.float32(1.0)), 0.0, 1.0)
    haze = np.ones_like(t)
    haze[finite] = 1.0 - np.exp(t[finite] * np.float32(-1.0 / 220.0))
    for c in range(3):
        lo, hi = float(scene.sky_horizon[c]), float(scene.sky_top[c])
        sky = lo + (hi - lo) * elev
        ch = np.where(finite, colour[c], np.float32(0.0))
        colour[c] = ch + (sky - ch) * haze
    colour *= np.float32(255.0)
    colour += np.float32(0.5)
    np.clip(colour, 0.0, 255.0, out=colour)
    image = np.ascontiguousarray(colour.astype(np.uint8).transpose(1, 2, 0))
    return image, z.astype(np.float32), ids, own


def _lidar(scene: _Scene, cfg: SyntheticConfig, calib: Calibration, rng: np.random.Generator):
    """A 64-beam scan (Velodyne frame, float32 [N, 4]) cast from the Velodyne pose."""
    T = calib.velo_to_rect()  # velodyne -> camera-rect
    origin = T[:3, 3]
    el = np.deg2rad(_BEAMS)[:, None]
    az = np.linspace(-np.pi, np.pi, cfg.lidar_azimuths, endpoint=False)[None, :]
    d_velo = np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], 0
    )  # [3, beams, azimuths]
    dirs = np.tensordot(T[:3, :3], d_velo, 1).astype(np.float32)
    # per primitive: the beam / azimuth window of its corners seen from the scanner
    regions = []
    inv = np.linalg.inv(T)
    n_az = cfg.lidar_azimuths
    for c in scene.prims.corners():
        cv = c @ inv[:3, :3].T + inv[:3, 3]
        # azimuth is monotonic along each edge, so the corners bound it; elevation is
        # bounded with the nearest / farthest horizontal distance of the footprint
        mid = cv[:, :2].mean(0)
        radius = np.hypot(*(cv[:, :2] - mid).T).max()
        r_min = np.hypot(*mid) - radius
        r_max = np.hypot(*mid) + radius
        a = np.arctan2(cv[:, 1], cv[:, 0])
        if r_min < 0.5 or a.max() - a.min() > np.pi:  # around or behind the scanner
            regions.append((slice(None), slice(None)))
            continue
        z0, z1 = cv[:, 2].min(), cv[:, 2].max()
        e_lo = np.rad2deg(np.arctan2(z0, r_min if z0 < 0 else r_max))
        e_hi = np.rad2deg(np.arctan2(z1, r_min if z1 > 0 else r_max))
        a0 = int(np.floor((a.min() + np.pi) / (2 * np.pi) * n_az)) - 1
        a1 = int(np.ceil((a.max() + np.pi) / (2 * np.pi) * n_az)) + 2
        beams = np.flatnonzero((_BEAMS >= e_lo - 0.01) & (_BEAMS <= e_hi + 0.01))
        if beams.size == 0:
            regions.append(None)
            continue
        regions.append((slice(beams[0], beams[-1] + 1), slice(max(a0, 0), min(a1, n_az))))
    _, t, ids, _, refl = _cast(scene, origin, dirs, regions, want_colour=False)
    dist = t * np.linalg.norm(dirs, axis=0)
    ok = np.isfinite(t) & (dist > 1.0) & (dist < cfg.lidar_max_range)
    hit = origin[:, None] + t[ok][None] * dirs[:, ok]  # [3, N] camera-rect
    xyz = (inv[:3, :3] @ hit + inv[:3, 3:4]).T
    r = np.clip(refl[ok] + rng.normal(0, 0.02, ok.sum()), 0, 1)
    return np.concatenate([xyz, r[:, None]], 1).astype(np.float32)


# ---------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------
def _labels(scene, cfg, calib, ids, own, size) -> tuple[dict, np.ndarray, np.ndarray]:
    H, W = size
    n = len(scene.names)
    visible = np.bincount(ids[ids >= 0].ravel(), minlength=n) if n else np.zeros(0, int)
    objects = []
    label_of = np.full(n, -1, dtype=np.int64)
    fractions = np.zeros(n)
    if n == 0:
        return anno_from_objects([]), label_of, fractions
    clipped, truncation, ok = image_boxes_and_truncation(calib.P2, scene.boxes, size)
    for k in range(n):
        if visible[k] == 0 or not ok[k]:
            continue
        mask = np.zeros((H, W), dtype=bool)
        for reg, hit in own.get(k, []):
            mask[reg] |= hit
        silhouette = max(int(mask.sum()), 1)
        frac = fractions[k] = visible[k] / silhouette
        occluded = 0 if frac >= 0.95 else (1 if frac >= 0.5 else 2)
        trunc = float(truncation[k])
        x, y, z, h, w, l, ry = scene.boxes[k]
        box2d = clipped[k]
        if box2d[3] - box2d[1] < cfg.min_label_height:
            placeholder = dict(dimensions=[-1, -1, -1], location=[-1000, -1000, -1000])
            objects.append(
                dict(placeholder, name="DontCare", truncated=-1, occluded=-1, alpha=-10,
                     bbox=box2d, rotation_y=-10)
            )  # fmt: skip
        else:
            objects.append(
                dict(
                    name=scene.names[k],
                    truncated=trunc,
                    occluded=occluded,
                    alpha=float(ry_to_alpha(ry, x, z)),
                    bbox=box2d,
                    dimensions=[h, w, l],
                    location=[x, y, z],
                    rotation_y=float((ry + np.pi) % (2 * np.pi) - np.pi),
                )
            )
        label_of[k] = len(objects) - 1
    return anno_from_objects(objects), label_of, fractions


def render_frame(
    index: int, seed: int = 0, config: SyntheticConfig = SyntheticConfig()
) -> SyntheticFrame:
    """Render frame ``index`` of the dataset of ``seed`` (deterministic)."""
    rng = np.random.default_rng([seed, index])
    size = tuple(config.size)
    calib = _camera(rng, size)
    scene = _make_scene(rng, config)
    image_2, depth_2, ids_2, own = _render(scene, calib.P2, size)
    image_3, _, _, _ = _render(scene, calib.P3, size)
    points = _lidar(scene, config, calib, rng)
    anno, label_of, fractions = _labels(scene, config, calib, ids_2, own, size)
    return SyntheticFrame(
        frame_id=f"{index:06d}",
        image_2=image_2,
        image_3=image_3,
        depth_2=depth_2,
        ids_2=ids_2,
        calib=calib,
        points=points,
        anno=anno,
        label_of_object=label_of,
        boxes=scene.boxes,
        names=list(scene.names),
        visible_fraction=fractions,
    )


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------
_SUBDIRS = ("image_2", "image_3", "calib", "label_2", "velodyne")


def _save_png(path: Path, image: np.ndarray, level: int) -> None:
    """Write an RGB uint8 ``[H, W, 3]`` image as PNG: every row with the "Sub" filter
    (byte minus the byte one pixel to the left, mod 256), one zlib-compressed IDAT
    chunk. About twice as fast as PIL's adaptive filtering for these images."""
    import struct
    import zlib

    H, W, _ = image.shape
    rows = np.ascontiguousarray(image).reshape(H, W * 3)
    filtered = np.empty((H, W * 3 + 1), dtype=np.uint8)
    filtered[:, 0] = 1  # filter type Sub
    filtered[:, 1:4] = rows[:, :3]
    np.subtract(rows[:, 3:], rows[:, :-3], out=filtered[:, 4:])

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", header))
        f.write(chunk(b"IDAT", zlib.compress(filtered.tobytes(), level)))
        f.write(chunk(b"IEND", b""))


def _write_frame(args) -> int:
    """Render and write one frame (a worker task); returns the number of labels."""
    index, seed, config, base = args
    fr = render_frame(index, seed, config)
    base = Path(base)
    _save_png(base / "image_2" / f"{fr.frame_id}.png", fr.image_2, config.png_compress_level)
    _save_png(base / "image_3" / f"{fr.frame_id}.png", fr.image_3, config.png_compress_level)
    write_calib(base / "calib" / f"{fr.frame_id}.txt", fr.calib)
    write_label_file(base / "label_2" / f"{fr.frame_id}.txt", fr.anno)
    fr.points.tofile(base / "velodyne" / f"{fr.frame_id}.bin")
    return len(fr.anno["name"])


def make_synthetic(
    out_dir: str | os.PathLike,
    frames: int = 200,
    seed: int = 0,
    config: Optional[SyntheticConfig] = None,
    workers: Optional[int] = None,
    progress: bool = True,
    stamp: Optional[str] = None,
    **overrides,
) -> dict:
    """Write a synthetic KITTI-format dataset to ``out_dir`` (see the module docstring).

    ``config`` fields can also be given as keyword ``overrides`` (e.g.
    ``size=(96, 320)``). ``workers``: processes (default: up to 2, one per CPU;
    1 = in this process). Returns ``{"frames", "objects", "seconds", "root"}``.

    ``out_dir`` must be missing, empty or a dataset this function wrote (its
    ``SYNTHETIC`` marker file; see :func:`check_writable`): anything else raises
    ``FileExistsError`` and nothing is written. The marker says "incomplete" until
    the last frame is written, then records ``frames``, ``seed`` and the options
    (``stamp``, when given).
    """
    from tqdm import tqdm

    cfg = replace(config or SyntheticConfig(), **overrides)
    if frames < 1:
        raise ValueError(f"frames must be >= 1 (--frames), got {frames}")
    if not 0.0 <= cfg.val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1) (--val-fraction), got {cfg.val_fraction}")
    root = Path(out_dir)
    check_writable(root)
    from mononerd.fileio import output_dir

    output_dir(root, None)
    (root / MARKER).write_text(_INCOMPLETE)  # ours from now on; complete when stamped
    base = root / "training"
    for sub in _SUBDIRS:
        (base / sub).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    ids = [f"{i:06d}" for i in range(frames)]
    n_val = int(round(frames * cfg.val_fraction))
    n_train = frames - n_val if frames > 1 else 1
    (root / "ImageSets" / "train.txt").write_text("".join(i + "\n" for i in ids[:n_train]))
    (root / "ImageSets" / "val.txt").write_text("".join(i + "\n" for i in ids[n_train:]))
    if workers is None:
        workers = max(1, min(2, os.cpu_count() or 1, frames))
    tasks = [(i, seed, cfg, str(base)) for i in range(frames)]
    t0 = time.perf_counter()
    bar = tqdm(total=frames, desc="make-synthetic", unit="frame", disable=not progress)
    n_obj = 0
    if workers <= 1:
        for task in tasks:
            n_obj += _write_frame(task)
            bar.update()
    else:
        import multiprocessing as mp

        # fresh interpreters: no state inherited from the caller (torch / OpenMP threads,
        # allocator settings), and the same behaviour on every platform
        with mp.get_context("spawn").Pool(workers) as pool:
            for count in pool.imap(_write_frame, tasks, chunksize=1):
                n_obj += count
                bar.update()
    bar.close()
    (root / MARKER).write_text(stamp if stamp is not None else
                               _stamp(frames, seed, overrides if config is None else
                                      {"config": config, **overrides}))  # fmt: skip
    return {
        "root": str(root),
        "frames": frames,
        "objects": n_obj,
        "seconds": time.perf_counter() - t0,
    }


MARKER = "SYNTHETIC"  # the marker file of a folder written by make_synthetic
_INCOMPLETE = "incomplete: mononerd make-synthetic is writing (or was stopped)\n"


# the generator's version: a dataset made by an older generator is made again
GENERATOR_VERSION = 2  # 2: the cars' front / back cues


def _stamp(frames: int, seed: int, options: dict) -> str:
    return f"frames={frames} seed={seed} version={GENERATOR_VERSION} {sorted(options.items())!r}\n"


def check_writable(root: Path) -> None:
    """Raise ``FileExistsError`` unless generating into ``root`` loses nothing: ``root``
    is missing, an empty folder, or carries the ``SYNTHETIC`` marker of
    :func:`make_synthetic`. The message says what is there and how to proceed."""
    if not root.exists():
        return
    if not root.is_dir():
        raise FileExistsError(f"{root} is a file, not a folder: the synthetic dataset needs "
                              f"a missing or empty folder")  # fmt: skip
    if (root / MARKER).is_file():
        return
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())
    if not entries:
        return
    shown = ", ".join(entries[:6]) + (f", ... ({len(entries)} entries)" if len(entries) > 6 else "")
    raise FileExistsError(
        f"{root} holds files not written by make-synthetic ({shown}) and no {MARKER} "
        f"marker: the synthetic dataset is only generated into a missing or empty folder or "
        f"one it made, so nothing was written. If this is a real dataset, use a config "
        f"without data.synthetic (e.g. kitti) or an --out/--data elsewhere; if it is a "
        f"synthetic set made before the marker existed, delete the folder to regenerate it")


def ensure_synthetic(
    out_dir: str | os.PathLike, frames: int = 200, seed: int = 0, progress: bool = True,
    **kwargs,
) -> Path:
    """Create the dataset unless ``out_dir`` already holds one made with the same
    ``frames``, ``seed``, options and generator version (recorded in
    ``out_dir/SYNTHETIC``); returns its root. Only a missing, empty or marked folder
    is written (:func:`check_writable`). ``progress``: a progress bar while generating."""
    root = Path(out_dir)
    stamp = _stamp(frames, seed, kwargs)
    marker = root / MARKER
    if marker.is_file() and marker.read_text() == stamp:
        return root
    make_synthetic(root, frames, seed, progress=progress, stamp=stamp, **kwargs)
    return root


# ---------------------------------------------------------------------------
# command line: mononerd make-synthetic
# ---------------------------------------------------------------------------
def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError("size must be at least 16x16")
    return h, w


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory (KITTI layout)")
    parser.add_argument("--frames", type=_positive, default=200,
                        help="number of frames (%(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (%(default)s)")
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--size", type=_size, default=None, metavar="HxW", help="image size (375x1242)"
    )
    size.add_argument("--small", action="store_true", help="half size, 188x621")
    parser.add_argument("--no-pedestrians", action="store_true", help="cars and vans only")
    parser.add_argument(
        "--val-fraction", type=_fraction, default=0.5, help="share of val, in [0, 1) (%(default)s)"
    )
    parser.add_argument("--workers", type=_positive, default=None,
                        help="processes (default: up to 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return v


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return v


@reports_errors("make-synthetic")
def run_cli(args: argparse.Namespace) -> int:
    size = (188, 621) if args.small else (args.size or _KITTI_SIZE)
    info = make_synthetic(
        args.out,
        frames=args.frames,
        seed=args.seed,
        workers=args.workers,
        progress=not args.quiet,
        size=size,
        pedestrians=not args.no_pedestrians,
        val_fraction=args.val_fraction,
    )
    print(
        f"wrote {info['frames']} frames ({info['objects']} labels, {size[0]}x{size[1]}) "
        f"to {info['root']} in {info['seconds']:.1f} s"
    )
    return 0
