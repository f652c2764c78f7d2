"""Camera and 3D-box geometry shared by ``data``, ``eval`` and ``models``.

NumPy in, NumPy out (float64 unless stated); no torch import at module level, so
the evaluator runs without torch. Every function broadcasts over leading dimensions
``...``. :class:`Camera` is the exception: the network input's camera as torch tensors
(it imports torch when its methods run).

Frames
------
- **camera-rect** (KITTI rectified camera 0): x right, y down, z forward.
- **pseudo-LiDAR** (the voxel grid's frame): x forward = z_cam, y left = -x_cam,
  z up = -y_cam. It is a rotation of camera-rect, not the Velodyne frame.
- **Velodyne**: the real scanner, ``X_rect = R0_rect @ (Tr_velo_to_cam @ [X; 1])``.

Box formats
-----------
- camera box ``[..., 7] = (x, y, z, h, w, l, ry)`` as in a KITTI label:
  (x, y, z) is the *bottom* centre (the box spans y - h .. y), ``ry`` turns
  about the camera y axis and the length axis points along
  ``(cos ry, 0, -sin ry)``.
- LiDAR box ``[..., 7] = (x, y, z, l, w, h, heading)`` in pseudo-LiDAR:
  (x, y, z) is the centre at mid-height and the length axis points along
  ``(cos heading, sin heading, 0)``; hence ``heading = -ry - pi/2`` (wrapped).
- BEV rectangle ``[..., 5] = (cx, cy, length, width, angle)`` in any
  right-handed 2D frame: corners ``c + R(angle) (+-length/2, +-width/2)`` with
  ``R`` the counter-clockwise rotation. A camera box lies in the (x, z) plane as
  ``(x, z, l, w, -ry)``; a LiDAR box in the (x, y) plane as ``(x, y, l, w, heading)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Optional, Sequence

import numpy as np

__all__ = [
    "Camera",
    "alpha_to_ry",
    "bev_rect_cam",
    "bev_rect_lidar",
    "box_corners_cam",
    "box_corners_lidar",
    "boxes_cam_to_lidar",
    "boxes_lidar_to_cam",
    "boxes_to_2d",
    "cam_overlaps_paired",
    "cam_to_lidar_points",
    "crop_matrix",
    "crop_projection",
    "iou_2d",
    "image_boxes_and_truncation",
    "iou_2d_paired",
    "iou_3d_cam",
    "iou_3d_lidar",
    "iou_bev_cam",
    "iou_bev_lidar",
    "lidar_to_cam_points",
    "project_points",
    "rect_corners",
    "rect_intersection_paired",
    "rect_to_velo",
    "ry_to_alpha",
    "uncrop_projection",
    "unproject_points",
    "velo_to_rect",
    "wrap_angle",
]

# Relative tolerance of the rotated-rectangle intersection (inside tests, edge
# parameters and the final snapping of near-empty / near-containment areas).
_REL_TOL = 1e-9
# Pairs evaluated per chunk by the rotated intersection (bounds the memory).
_CHUNK = 1 << 16


# ---------------------------------------------------------------------------
# angles and frames
# ---------------------------------------------------------------------------
def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles (radians) to ``[-pi, pi)``."""
    angle = np.asarray(angle, dtype=np.float64)
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def ry_to_alpha(ry: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """KITTI observation angle ``alpha = ry - atan2(x, z)``, wrapped to ``[-pi, pi)``."""
    return wrap_angle(np.asarray(ry, np.float64) - np.arctan2(x, z))


def alpha_to_ry(alpha: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ry_to_alpha`: ``ry = alpha + atan2(x, z)``, wrapped."""
    return wrap_angle(np.asarray(alpha, np.float64) + np.arctan2(x, z))


def cam_to_lidar_points(points: np.ndarray) -> np.ndarray:
    """Camera-rect ``[..., 3+]`` -> pseudo-LiDAR: ``(z, -x, -y)``; extra columns kept."""
    p = np.asarray(points, dtype=np.float64)
    out = p.copy()
    out[..., 0], out[..., 1], out[..., 2] = p[..., 2], -p[..., 0], -p[..., 1]
    return out


def lidar_to_cam_points(points: np.ndarray) -> np.ndarray:
    """Pseudo-LiDAR ``[..., 3+]`` -> camera-rect: ``(-y, -z, x)``; extra columns kept."""
    p = np.asarray(points, dtype=np.float64)
    out = p.copy()
    out[..., 0], out[..., 1], out[..., 2] = -p[..., 1], -p[..., 2], p[..., 0]
    return out


def boxes_cam_to_lidar(boxes: np.ndarray) -> np.ndarray:
    """Camera boxes ``(x, y, z, h, w, l, ry)`` -> LiDAR boxes ``(x, y, z, l, w, h, heading)``.

    The centre moves from the bottom to mid-height: ``z_lidar = -(y - h/2)``;
    ``heading = wrap(-ry - pi/2)``.
    """
    b = np.asarray(boxes, dtype=np.float64)
    x, y, z, h, w, l, ry = np.moveaxis(b[..., :7], -1, 0)
    return np.stack([z, -x, -(y - 0.5 * h), l, w, h, wrap_angle(-ry - 0.5 * np.pi)], axis=-1)


def boxes_lidar_to_cam(boxes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`boxes_cam_to_lidar`."""
    b = np.asarray(boxes, dtype=np.float64)
    x, y, z, l, w, h, heading = np.moveaxis(b[..., :7], -1, 0)
    return np.stack([-y, -z + 0.5 * h, x, h, w, l, wrap_angle(-heading - 0.5 * np.pi)], axis=-1)


def _as_4x4(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def velo_to_rect(points: np.ndarray, R0_rect: np.ndarray, Tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """Velodyne points ``[N, 3+]`` -> camera-rect ``[N, 3+]`` (extra columns kept).

    ``X_rect = R0_rect (3x3) @ (Tr_velo_to_cam (3x4) @ [X; 1])``.
    """
    p = np.asarray(points, dtype=np.float64)
    T = _as_4x4(R0_rect) @ _as_4x4(Tr_velo_to_cam)
    out = p.copy()
    out[..., :3] = p[..., :3] @ T[:3, :3].T + T[:3, 3]
    return out


def rect_to_velo(points: np.ndarray, R0_rect: np.ndarray, Tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`velo_to_rect`."""
    p = np.asarray(points, dtype=np.float64)
    T = np.linalg.inv(_as_4x4(R0_rect) @ _as_4x4(Tr_velo_to_cam))
    out = p.copy()
    out[..., :3] = p[..., :3] @ T[:3, :3].T + T[:3, 3]
    return out


# ---------------------------------------------------------------------------
# projection
# ---------------------------------------------------------------------------
def project_points(P: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-rect points ``[..., 3]`` with a 3x4 matrix ``P``.

    Returns ``uv [..., 2] = (P X)[:2] / (P X)[2]`` (pixel coordinates; integer
    values are pixel centres) and ``depth [...]``, the camera-rect z of the point
    (for KITTI's P2 this differs from ``(P X)[2]`` by the constant ``P[2, 3]``).
    Points with ``(P X)[2] <= 0`` get ``uv = nan``.
    """
    P = np.asarray(P, dtype=np.float64)
    X = np.asarray(points, dtype=np.float64)[..., :3]
    h = X @ P[:, :3].T + P[:, 3]
    w = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[..., :2] / w[..., None]
    uv = np.where((w > 0)[..., None], uv, np.nan)
    return uv, X[..., 2].copy()


def unproject_points(P: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-rect points ``[..., 3]`` whose projection is ``uv`` and whose z is ``depth``.

    With ``P = [M | p]``: ``X = M^-1 (s [u, v, 1] - p)`` where the scale ``s`` is
    chosen so that ``X_z = depth``.
    """
    P = np.asarray(P, dtype=np.float64)
    Minv = np.linalg.inv(P[:, :3])
    uv = np.asarray(uv, dtype=np.float64)
    q = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    ray = q @ Minv.T  # M^-1 q
    off = Minv @ P[:, 3]  # M^-1 p
    s = (np.asarray(depth, np.float64) + off[2]) / ray[..., 2]
    return s[..., None] * ray - off


def crop_matrix(top: float, left: float, scale: float = 1.0) -> np.ndarray:
    """``A = [[s, 0, -left], [0, s, -top], [0, 0, 1]]``: original pixels -> pixels of the
    image resized by ``s`` and cropped at ``(top, left)`` (in resized pixels)."""
    return np.array([[scale, 0.0, -left], [0.0, scale, -top], [0.0, 0.0, 1.0]])


def crop_projection(P: np.ndarray, top: float, left: float, scale: float = 1.0) -> np.ndarray:
    """The 3x4 matrix after resizing the image by ``scale`` and then cropping it at
    ``(top, left)`` (in resized pixels): ``P' = A P`` with ``A`` of :func:`crop_matrix`
    (``[[1,0,-left],[0,1,-top],[0,0,1]] diag(s,s,1)``).
    """
    P = np.asarray(P, dtype=np.float64)
    return crop_matrix(top, left, scale) @ P


def uncrop_projection(P: np.ndarray, top: float, left: float, scale: float = 1.0) -> np.ndarray:
    """Inverse of :func:`crop_projection`: ``A^-1 P'``, the original image's matrix."""
    return np.linalg.solve(crop_matrix(top, left, scale), np.asarray(P, dtype=np.float64))


@dataclass(eq=False)
class Camera:
    """The camera of a network input: what projects camera-rect points onto its pixels
    and unprojects its pixels, for one frame or a batch (leading dimension ``B``).

    Fields (torch tensors; ``[...]`` is ``[]`` for one frame, ``[B]`` for a batch):

    - ``P2`` float32 ``[..., 3, 4]``: the left camera after resize and crop
      (:func:`crop_projection` of the calibration's P2);
    - ``P3`` float32 ``[..., 3, 4]`` or None: the right camera, preprocessed alike;
    - ``crop`` int64 ``[..., 2]``: (top, left) of the crop in resized pixels;
    - ``scale`` float32 ``[...]``: the resize factor applied first;
    - ``image_shape`` int64 ``[..., 2]``: (H, W) of the original image;
    - ``input_shape`` int64 ``[..., 2]``: (H, W) of the image part of the input
      (before the zero padding).

    Built once by the dataset (:meth:`from_preprocessing`), batched by
    :meth:`stack` (the collate), moved by :meth:`to`; it pickles (DataLoader workers).
    Fields other than P2 may be None for a bare projection (tests, benchmarks); the
    methods that need them say so. Cameras compare by identity.
    ``view`` selects P2 (``"left"``) or P3 (``"right"``).
    """

    P2: Any
    P3: Any = None
    crop: Any = None
    scale: Any = None
    image_shape: Any = None
    input_shape: Any = None

    _FIELDS: ClassVar[tuple[str, ...]] = ("P2", "P3", "crop", "scale", "image_shape", "input_shape")

    @classmethod
    def from_preprocessing(cls, P2: np.ndarray, P3: Optional[np.ndarray], top: int, left: int,
                           scale: float, image_shape: tuple[int, int],
                           input_shape: tuple[int, int]) -> Camera:
        """One frame's camera from the preprocessed (cropped) float64 matrices."""
        import torch

        def f32(P):
            return None if P is None else torch.from_numpy(np.asarray(P).astype(np.float32))

        return cls(f32(P2), f32(P3), torch.tensor([top, left], dtype=torch.int64),
                   torch.tensor(float(scale), dtype=torch.float32),
                   torch.tensor(list(image_shape), dtype=torch.int64),
                   torch.tensor(list(input_shape), dtype=torch.int64))

    @classmethod
    def stack(cls, cameras: Sequence[Camera]) -> Camera:
        """The batch ``[B, ...]`` of per-frame cameras (all with or all without P3)."""
        import torch

        def st(name):
            vals = [getattr(c, name) for c in cameras]
            if all(v is None for v in vals):
                return None
            if any(v is None for v in vals):
                raise ValueError(f"Camera.stack: {name} is set for some frames only")
            return torch.stack(vals)

        return cls(**{name: st(name) for name in cls._FIELDS})

    def _map(self, fn) -> Camera:
        return type(self)(**{n: None if getattr(self, n) is None else fn(getattr(self, n))
                             for n in self._FIELDS})

    def to(self, *args, **kwargs) -> Camera:
        """Every tensor moved with ``Tensor.to`` (a device; dtypes are left as they are)."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def pin_memory(self) -> Camera:
        return self._map(lambda t: t.pin_memory())

    def __getitem__(self, index) -> Camera:
        """Frame ``index`` (an int: one frame; a slice: a smaller batch)."""
        return self._map(lambda t: t[index])

    def __len__(self) -> int:
        return self.P2.shape[0]

    def projection(self, view: str = "left"):
        """P2 (``view="left"``) or P3 (``"right"``), ``[..., 3, 4]``."""
        if view == "left":
            return self.P2
        if view == "right":
            if self.P3 is None:
                raise ValueError("Camera: the right view needs P3 (data.load_right: true)")
            return self.P3
        raise ValueError(f"Camera: view must be 'left' or 'right', got {view!r}")

    def project(self, points, view: str = "left"):
        """Batched points ``[B, P, 3]`` (camera-rect) -> homogeneous ``P [X; 1]``
        ``[B, P, 3]``: the pixel is ``hom[..., :2] / hom[..., 2]``."""
        P = self.projection(view)
        return points @ P[:, :, :3].transpose(1, 2) + P[:, None, :, 3]

    def pixel_rays(self, h: int, w: int, stride: int, view: str = "left"):
        """``M^-1 [u, v, 1]`` (M = P[:, :, :3]) for feature pixel (i, j) at input pixel
        (u, v) = (stride j, stride i): ``[B, h, w, 3]`` (z component 1 for a rectified
        camera)."""
        import torch

        P = self.projection(view)
        B = P.shape[0]
        v, u = torch.meshgrid(torch.arange(h, dtype=P.dtype, device=P.device) * stride,
                              torch.arange(w, dtype=P.dtype, device=P.device) * stride,
                              indexing="ij")
        q = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, h * w, 3).expand(B, -1, -1)
        rays = torch.linalg.solve(P[:, :, :3], q.transpose(1, 2)).transpose(1, 2)
        return rays.reshape(B, h, w, 3)

    def ray_norms(self, h: int, w: int, stride: int, view: str = "left"):
        """``||M^-1 [u, v, 1]||`` per feature pixel, ``[B, h, w]`` (turns depth spacing
        into distance along the ray)."""
        import torch

        return torch.linalg.vector_norm(self.pixel_rays(h, w, stride, view), dim=-1)

    def unproject(self, depths, h: int, w: int, stride: int, view: str = "left"):
        """Camera-rect points ``[B, D h w, 3]`` (plane-major) of the feature pixels of
        :meth:`pixel_rays` at the camera depths (z) ``depths [B, D]``: with ``P = [M | p]``,
        ``X = lam M^-1 [u, v, 1] - M^-1 p`` and ``lam`` such that ``X_z = depth``."""
        import torch

        P = self.projection(view)
        M, p = P[:, :, :3], P[:, :, 3]
        rays = self.pixel_rays(h, w, stride, view)                        # [B, h, w, 3]
        off = torch.linalg.solve(M, p[..., None])[..., 0]                 # M^-1 p  [B, 3]
        lam = (depths[:, :, None, None] + off[:, None, None, None, 2]) / rays[:, None, ..., 2]
        pts = lam[..., None] * rays[:, None] - off[:, None, None, None, :]
        return pts.reshape(P.shape[0], -1, 3)

    def original_projection(self) -> np.ndarray:
        """One frame's P2 of the original image (crop and scale undone,
        :func:`uncrop_projection`), float64 ``[3, 4]``."""
        def np64(x):
            return np.asarray(x.detach().cpu().numpy(), dtype=np.float64)

        top, left = np64(self.crop).reshape(2)
        return uncrop_projection(np64(self.P2).reshape(3, 4), top, left,
                                 float(np64(self.scale).reshape(())))

    def original_image_shape(self) -> tuple[int, int]:
        """One frame's (H, W) of the original image."""
        H, W = (int(v) for v in self.image_shape.reshape(2).tolist())
        return H, W


# ---------------------------------------------------------------------------
# box corners and 2D boxes
# ---------------------------------------------------------------------------
# local (length, width) signs of the footprint corners, counter-clockwise
_FOOT = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def box_corners_cam(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 8, 3]`` of camera boxes ``(x, y, z, h, w, l, ry)``.

    Corners 0-3 are the bottom face (y = box y), 4-7 the top face (y - h), in the
    same footprint order; corner k's local offset along (length, width) is
    ``(+,+), (-,+), (-,-), (+,-)`` times ``(l/2, w/2)``. A local point ``(a, b)``
    (length, width) maps to ``x + a cos ry + b sin ry``, ``z - a sin ry + b cos ry``.
    """
    b = np.asarray(boxes, dtype=np.float64)
    x, y, z, h, w, l, ry = (b[..., i, None] for i in range(7))
    a = _FOOT[:, 0] * l
    c = _FOOT[:, 1] * w
    cos, sin = np.cos(ry), np.sin(ry)
    cx = x + a * cos + c * sin
    cz = z - a * sin + c * cos
    yb = np.broadcast_to(y, cx.shape)
    bottom = np.stack([cx, yb, cz], axis=-1)
    top = np.stack([cx, yb - h, cz], axis=-1)
    return np.concatenate([bottom, top], axis=-2)


def box_corners_lidar(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 8, 3]`` of LiDAR boxes ``(x, y, z, l, w, h, heading)``.

    Corners 0-3: bottom face (z - h/2), 4-7: top face, footprint order as in
    :func:`box_corners_cam` (the same physical corners for converted boxes).
    """
    b = np.asarray(boxes, dtype=np.float64)
    x, y, z, l, w, h, t = (b[..., i, None] for i in range(7))
    # camera-local width axis (sin ry, 0, cos ry) maps to pseudo-LiDAR (cos ry, -sin ry)
    # = (-sin t, cos t): the left of the heading, so the footprint order matches.
    a = _FOOT[:, 0] * l
    c = _FOOT[:, 1] * w
    cos, sin = np.cos(t), np.sin(t)
    cx = x + a * cos - c * sin
    cy = y + a * sin + c * cos
    zb = np.broadcast_to(z - 0.5 * h, cx.shape)
    bottom = np.stack([cx, cy, zb], axis=-1)
    top = np.stack([cx, cy, zb + h], axis=-1)
    return np.concatenate([bottom, top], axis=-2)


def boxes_to_2d(
    P: np.ndarray, boxes_cam: np.ndarray, image_shape: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """2D boxes ``[..., 4] = (x1, y1, x2, y2)`` enclosing the projected 3D corners.

    With ``image_shape = (H, W)`` the box is clipped to ``[0, W-1] x [0, H-1]``
    (KITTI's pixel range). Returns ``(boxes_2d, valid)`` where ``valid`` is False
    for boxes with a corner at or behind the camera plane (their box is nan) and
    for clipped boxes that are empty.
    """
    corners = box_corners_cam(boxes_cam)
    uv, _ = project_points(P, corners)
    ok = np.all(np.isfinite(uv[..., 0]), axis=-1)
    with np.errstate(invalid="ignore"):
        box = np.concatenate([uv.min(axis=-2), uv.max(axis=-2)], axis=-1)
    box = np.where(ok[..., None], box, np.nan)
    if image_shape is not None:
        H, W = image_shape
        box = np.stack(
            [
                np.clip(box[..., 0], 0, W - 1),
                np.clip(box[..., 1], 0, H - 1),
                np.clip(box[..., 2], 0, W - 1),
                np.clip(box[..., 3], 0, H - 1),
            ],
            axis=-1,
        )
        with np.errstate(invalid="ignore"):
            ok = ok & (box[..., 2] > box[..., 0]) & (box[..., 3] > box[..., 1])
    return box, ok


def image_boxes_and_truncation(
    P: np.ndarray, boxes_cam: np.ndarray, image_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(clipped 2D boxes [..., 4], truncation [...], valid [...])`` of camera boxes:
    the boxes of :func:`boxes_to_2d` clipped to ``image_shape``, and the truncation
    ``clip(1 - area(clipped) / area(unclipped), 0, 1)`` (0 where not valid); ``valid``
    as :func:`boxes_to_2d` for both the clipped and the unclipped box."""
    full, ok_full = boxes_to_2d(P, boxes_cam)
    clipped, ok = boxes_to_2d(P, boxes_cam, image_shape)
    ok = ok & ok_full
    area_full = np.prod(full[..., 2:] - full[..., :2], axis=-1)
    area_clip = np.prod(clipped[..., 2:] - clipped[..., :2], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        trunc = np.clip(1.0 - area_clip / area_full, 0.0, 1.0)
    return clipped, np.where(ok, np.nan_to_num(trunc), 0.0), ok


# ---------------------------------------------------------------------------
# 2D (image) overlaps
# ---------------------------------------------------------------------------
def iou_2d_paired(a: np.ndarray, b: np.ndarray, criterion: str = "iou") -> np.ndarray:
    """Overlap of axis-aligned boxes ``(x1, y1, x2, y2)`` element-wise (broadcast).

    ``criterion``: ``"iou"`` = I / (|a| + |b| - I); ``"a"`` = I / |a| (KITTI's
    DontCare test, ``a`` the detection); ``"b"`` = I / |b|. Areas are
    ``(x2 - x1) (y2 - y1)`` (no +1, as in the KITTI protocol); 0 where there is no
    positive-width and positive-height intersection.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    iw = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    ih = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    if criterion == "iou":
        denom = area_a + area_b - inter
    elif criterion == "a":
        denom = np.broadcast_to(area_a, inter.shape)
    elif criterion == "b":
        denom = np.broadcast_to(area_b, inter.shape)
    else:
        raise ValueError(f"unknown criterion {criterion!r}")
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inter > 0, inter / denom, 0.0)


def iou_2d(a: np.ndarray, b: np.ndarray, criterion: str = "iou") -> np.ndarray:
    """Pairwise 2D overlaps ``[..., N, M]`` of ``a [..., N, 4]`` and ``b [..., M, 4]``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return iou_2d_paired(a[..., :, None, :], b[..., None, :, :], criterion)


# ---------------------------------------------------------------------------
# rotated rectangles
# ---------------------------------------------------------------------------
def bev_rect_cam(boxes: np.ndarray) -> np.ndarray:
    """Camera boxes ``[..., 7]`` -> BEV rectangles ``(x, z, l, w, -ry)`` in the (x, z) plane."""
    b = np.asarray(boxes, dtype=np.float64)
    return np.stack([b[..., 0], b[..., 2], b[..., 5], b[..., 4], -b[..., 6]], axis=-1)


def bev_rect_lidar(boxes: np.ndarray) -> np.ndarray:
    """LiDAR boxes ``[..., 7]`` -> BEV rectangles ``(x, y, l, w, heading)``."""
    b = np.asarray(boxes, dtype=np.float64)
    return np.stack([b[..., 0], b[..., 1], b[..., 3], b[..., 4], b[..., 6]], axis=-1)


def rect_corners(rects: np.ndarray) -> np.ndarray:
    """Corners ``[..., 4, 2]`` (counter-clockwise) of rectangles ``(cx, cy, l, w, angle)``."""
    r = np.asarray(rects, dtype=np.float64)
    c, s = np.cos(r[..., 4, None]), np.sin(r[..., 4, None])
    lx = _FOOT[:, 0] * r[..., 2, None]
    ly = _FOOT[:, 1] * r[..., 3, None]
    x = r[..., 0, None] + c * lx - s * ly
    y = r[..., 1, None] + s * lx + c * ly
    return np.stack([x, y], axis=-1)


def _intersection_core(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Raw intersection areas of rectangle pairs ``ra, rb [P, 5]`` (no snapping).

    Works in A's frame, where A is the axis-aligned box ``|x| <= ax, |y| <= ay``.
    The intersection of two convex polygons is the convex hull of (corners of A
    inside B) + (corners of B inside A) + (crossings of B's edges with A's edge
    lines that lie on A's boundary). All 24 candidates are kept in fixed-size
    arrays with a validity mask, sorted by angle about their mean and summed with
    the shoelace formula. The inside and crossing tests accept points within a
    relative tolerance of the boundary, so coincident edges and shared corners
    count (duplicated vertices add zero-length edges).
    """
    P = ra.shape[0]
    ax, ay = 0.5 * ra[:, 2, None], 0.5 * ra[:, 3, None]  # [P, 1]
    bx_half, by_half = 0.5 * rb[:, 2, None], 0.5 * rb[:, 3, None]
    scale = np.maximum(np.maximum(ra[:, 2], ra[:, 3]), np.maximum(rb[:, 2], rb[:, 3]))
    tol = _REL_TOL * scale[:, None]

    # B in A's frame: centre (cx, cy), relative angle phi
    ca, sa = np.cos(ra[:, 4]), np.sin(ra[:, 4])
    dx, dy = rb[:, 0] - ra[:, 0], rb[:, 1] - ra[:, 1]
    cx, cy = (ca * dx + sa * dy)[:, None], (-sa * dx + ca * dy)[:, None]
    phi = rb[:, 4] - ra[:, 4]
    cp, sp = np.cos(phi)[:, None], np.sin(phi)[:, None]
    lx, ly = _FOOT[:, 0] * rb[:, 2, None], _FOOT[:, 1] * rb[:, 3, None]  # [P, 4]
    Bx = cx + cp * lx - sp * ly
    By = cy + sp * lx + cp * ly
    # A's corners, in A's frame and in B's frame
    Ax = np.broadcast_to(2.0 * _FOOT[:, 0] * ax, (P, 4))
    Ay = np.broadcast_to(2.0 * _FOOT[:, 1] * ay, (P, 4))
    ux, uy = Ax - cx, Ay - cy
    a_in_b = (np.abs(cp * ux + sp * uy) <= bx_half + tol) & (
        np.abs(-sp * ux + cp * uy) <= by_half + tol
    )
    b_in_a = (np.abs(Bx) <= ax + tol) & (np.abs(By) <= ay + tol)

    # B's edges j: B_j + t (B_{j+1} - B_j), against the lines x = +-ax and y = +-ay
    ex = np.roll(Bx, -1, axis=1) - Bx
    ey = np.roll(By, -1, axis=1) - By
    lo, hi = -_REL_TOL, 1.0 + _REL_TOL
    xs, ys, ok = [], [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for sign in (1.0, -1.0):
            t = (sign * ax - Bx) / ex  # crossing x = sign * ax
            yy = By + t * ey
            ok.append((t >= lo) & (t <= hi) & (np.abs(yy) <= ay + tol))
            xs.append(np.broadcast_to(sign * ax, (P, 4)))
            ys.append(yy)
            t = (sign * ay - By) / ey  # crossing y = sign * ay
            xx = Bx + t * ex
            ok.append((t >= lo) & (t <= hi) & (np.abs(xx) <= ax + tol))
            xs.append(xx)
            ys.append(np.broadcast_to(sign * ay, (P, 4)))
    X = np.concatenate([Ax, Bx] + xs, axis=1)  # [P, 24]
    Y = np.concatenate([Ay, By] + ys, axis=1)
    valid = np.concatenate([a_in_b, b_in_a] + ok, axis=1)
    X = np.where(valid, X, 0.0)
    Y = np.where(valid, Y, 0.0)
    count = valid.sum(axis=1)
    n = np.maximum(count, 1)
    mx, my = X.sum(axis=1) / n, Y.sum(axis=1) / n
    ang = np.where(valid, np.arctan2(Y - my[:, None], X - mx[:, None]), np.inf)
    order = np.argsort(ang, axis=1)
    X = np.take_along_axis(X, order, axis=1)
    Y = np.take_along_axis(Y, order, axis=1)
    # positions past the valid count repeat the first vertex: zero-length edges
    pad = np.arange(24)[None, :] >= count[:, None]
    X = np.where(pad, X[:, :1], X)
    Y = np.where(pad, Y[:, :1], Y)
    Xn, Yn = np.roll(X, -1, axis=1), np.roll(Y, -1, axis=1)
    area = 0.5 * np.abs((X * Yn - Y * Xn).sum(axis=1))
    return np.where(count >= 3, area, 0.0)


def _circles_overlap(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """True where the circumscribed circles of the rectangles intersect (a cheap prefilter)."""
    d2 = (ra[..., 0] - rb[..., 0]) ** 2 + (ra[..., 1] - rb[..., 1]) ** 2
    r = 0.5 * (np.hypot(ra[..., 2], ra[..., 3]) + np.hypot(rb[..., 2], rb[..., 3]))
    return d2 <= r * r * (1.0 + 1e-6)


def rect_intersection_paired(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Intersection area of rotated rectangles ``(cx, cy, length, width, angle)``,
    element-wise with broadcasting: ``ra [..., 5], rb [..., 5] -> [...]``.

    Exact cases: identical rectangles give exactly ``length * width``; an area
    within a relative 1e-9 of ``min(|a|, |b|)`` is snapped to it and one below
    1e-9 ``min(|a|, |b|)`` to 0 (touching rectangles give 0). Points within a
    relative 1e-9 of the longest side from an edge count as on it, so edges
    nearer to each other than that change the area by up to that distance times
    the edge length. Angles may be any real number (``-pi`` and ``pi`` are the
    same rectangle).
    """
    ra = np.asarray(ra, dtype=np.float64)
    rb = np.asarray(rb, dtype=np.float64)
    shape = np.broadcast_shapes(ra.shape[:-1], rb.shape[:-1])
    fa = np.broadcast_to(ra, shape + (5,)).reshape(-1, 5)
    fb = np.broadcast_to(rb, shape + (5,)).reshape(-1, 5)
    area_a = fa[:, 2] * fa[:, 3]
    area_b = fb[:, 2] * fb[:, 3]
    small = np.minimum(area_a, area_b)
    out = np.zeros(fa.shape[0])
    todo = np.flatnonzero(_circles_overlap(fa, fb) & (small > 0))
    for start in range(0, todo.size, _CHUNK):
        idx = todo[start : start + _CHUNK]
        out[idx] = _intersection_core(fa[idx], fb[idx])
    out = np.minimum(out, small)
    out = np.where(out >= (1.0 - _REL_TOL) * small, small, out)
    out = np.where(out <= _REL_TOL * small, 0.0, out)
    return out.reshape(shape)


def _iou_from_inter(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    union = area_a + area_b - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((inter > 0) & (union > 0), inter / union, 0.0)


def cam_overlaps_paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BEV IoU and 3D IoU of camera boxes ``(x, y, z, h, w, l, ry)``, element-wise.

    BEV: rotated IoU in the (x, z) plane. 3D: the BEV intersection times the
    vertical overlap ``min(y_a, y_b) - max(y_a - h_a, y_b - h_b)`` (clamped at 0),
    over ``V_a + V_b - I`` with ``V = l w (y - (y - h))`` (the same height
    expression as the overlap, so identical boxes give exactly 1).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ra, rb = bev_rect_cam(a), bev_rect_cam(b)
    inter = rect_intersection_paired(ra, rb)
    area_a = ra[..., 2] * ra[..., 3]
    area_b = rb[..., 2] * rb[..., 3]
    iou_bev = _iou_from_inter(inter, area_a, area_b)
    top_a, top_b = a[..., 1] - a[..., 3], b[..., 1] - b[..., 3]
    ha, hb = a[..., 1] - top_a, b[..., 1] - top_b
    dh = np.maximum(np.minimum(a[..., 1], b[..., 1]) - np.maximum(top_a, top_b), 0.0)
    iou_3d = _iou_from_inter(inter * dh, area_a * ha, area_b * hb)
    return iou_bev, iou_3d


def _lidar_overlaps_paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ra, rb = bev_rect_lidar(a), bev_rect_lidar(b)
    inter = rect_intersection_paired(ra, rb)
    area_a = ra[..., 2] * ra[..., 3]
    area_b = rb[..., 2] * rb[..., 3]
    iou_bev = _iou_from_inter(inter, area_a, area_b)
    bot_a, bot_b = a[..., 2] - 0.5 * a[..., 5], b[..., 2] - 0.5 * b[..., 5]
    top_a, top_b = bot_a + a[..., 5], bot_b + b[..., 5]
    dh = np.maximum(np.minimum(top_a, top_b) - np.maximum(bot_a, bot_b), 0.0)
    iou_3d = _iou_from_inter(inter * dh, area_a * (top_a - bot_a), area_b * (top_b - bot_b))
    return iou_bev, iou_3d


def _pairwise(fn, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return fn(a[..., :, None, :], b[..., None, :, :])


def iou_bev_cam(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise rotated BEV IoU ``[..., N, M]`` of camera boxes ``a [..., N, 7]``, ``b [..., M, 7]``
    (batch dimensions broadcast)."""
    return _pairwise(cam_overlaps_paired, a, b)[0]


def iou_3d_cam(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU ``[..., N, M]`` of camera boxes (see :func:`cam_overlaps_paired`)."""
    return _pairwise(cam_overlaps_paired, a, b)[1]


def iou_bev_lidar(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise rotated BEV IoU ``[..., N, M]`` of LiDAR boxes ``(x, y, z, l, w, h, heading)``."""
    return _pairwise(_lidar_overlaps_paired, a, b)[0]


def iou_3d_lidar(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU ``[..., N, M]`` of LiDAR boxes (vertical extent ``z +- h/2``)."""
    return _pairwise(_lidar_overlaps_paired, a, b)[1]
