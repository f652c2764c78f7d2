"""KITTI-format dataset reader, the paper's preprocessing and a batching collate.

Layout read (KITTI object benchmark; Waymo converted to KITTI looks the same;
:func:`split_file`, :func:`split_dir`, :func:`frame_file` spell it for everyone)::

    ROOT/ImageSets/{train,val,trainval,test}.txt
    ROOT/training/{image_2,image_3,calib,label_2,velodyne}/ID.{png,png,txt,txt,bin}
    ROOT/testing/...   (split "test"; no label_2)

Preprocessing (MonoNeRD / LIGA-Stereo, :class:`PreprocessConfig`): optional
resize by ``scale``; keep the bottom ``crop_height`` rows (320 for KITTI);
centre-crop to at most ``max_width`` columns (1280); pad right/bottom with
zeros to a multiple of ``pad_multiple`` (32: 320 x 1248 for KITTI); P2 / P3 are
changed accordingly (:func:`mononerd.geometry.crop_projection`); ImageNet
mean/std normalisation. Waymo's 640 x 960 input: ``scale=0.5,
crop_height=640, max_width=960``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from mononerd.data.kitti_format import (
    KITTI_CLASSES,
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT,
    Calibration,
    KittiFormatError,
    empty_anno,
    read_calib,
    read_label_file,
    read_split_file,
    read_velodyne,
)
from mononerd.geometry import (
    Camera,
    boxes_cam_to_lidar,
    crop_projection,
    project_points,
    velo_to_rect,
)

__all__ = [
    "DEFAULT_CLASSES",
    "DEFAULT_CLASS_MAP",
    "FRAME_FILES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "KittiDataset",
    "PreprocessConfig",
    "build_sample",
    "collate_kitti",
    "kitti_difficulty",
    "preprocess_image",
    "read_image",
    "sparse_depth_map",
    "frame_dir",
    "frame_file",
    "image_sets_dir",
    "split_dir",
    "split_file",
]

DEFAULT_CLASSES = KITTI_CLASSES
# label name -> training class; names not listed keep their own name
DEFAULT_CLASS_MAP: Mapping[str, str] = {
    "Car": "Car",
    "Van": "Car",
    "Pedestrian": "Pedestrian",
    "Person_sitting": "Pedestrian",
    "Cyclist": "Cyclist",
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# ---------------------------------------------------------------------------
# the folder layout (the one place that spells it)
# ---------------------------------------------------------------------------
# file kind (its folder inside training/ or testing/) -> the files' suffix
FRAME_FILES: Mapping[str, str] = {"image_2": ".png", "image_3": ".png", "calib": ".txt",
                                  "label_2": ".txt", "velodyne": ".bin"}


def image_sets_dir(root: str | os.PathLike) -> Path:
    """``ROOT/ImageSets``: the split files."""
    return Path(root) / "ImageSets"


def split_file(root: str | os.PathLike, split: str) -> Path:
    """``ROOT/ImageSets/<split>.txt``."""
    return image_sets_dir(root) / f"{split}.txt"


def split_dir(root: str | os.PathLike, split: str) -> Path:
    """The folder of a split's frames: ``ROOT/testing`` for ``"test"``, else
    ``ROOT/training``."""
    return Path(root) / ("testing" if split == "test" else "training")


def frame_dir(root: str | os.PathLike, split: str, kind: str) -> Path:
    """The folder of one file kind of :data:`FRAME_FILES` (``image_2``, ``label_2``, ...)."""
    return split_dir(root, split) / kind


def frame_file(root: str | os.PathLike, split: str, kind: str, fid: str) -> Path:
    """A frame's file of one kind: ``ROOT/training/image_2/<fid>.png``, ..."""
    return frame_dir(root, split, kind) / f"{fid}{FRAME_FILES[kind]}"


@dataclass(frozen=True)
class PreprocessConfig:
    """Image preprocessing; defaults are the paper's KITTI setting (320 x 1248 input).

    ``scale``: resize factor applied first (bilinear, antialiased when shrinking).
    ``crop_height``: keep the bottom rows (None: all; an image shorter than this
    is kept whole). ``max_width``: centre crop of wider images (None: no limit).
    ``pad_multiple``: pad right/bottom with zeros (after normalisation) to a
    multiple. ``depth_range``: open interval (m) of the sparse depth map.
    ``fov_points``: keep only the LiDAR points in front of the camera whose nearest
    pixel lies in the image part of the input (the authors' ``FOV_POINTS_ONLY``).
    """

    scale: float = 1.0
    crop_height: Optional[int] = 320
    max_width: Optional[int] = 1280
    pad_multiple: int = 32
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    depth_range: tuple[float, float] = (2.0, 59.6)
    fov_points: bool = False


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as uint8 ``[H, W, 3]`` RGB; a missing or undecodable (e.g.
    truncated) file raises :class:`KittiFormatError` naming it. A 16-bit grayscale
    image (PIL mode ``I;16``) is scaled to 8 bits (``v * 255 / 65535``, rounded) and
    repeated over the three channels; other integer or float modes (``I``, ``F``)
    are refused (their range is unknown)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode.startswith("I;16"):
                v = np.asarray(im).astype(np.float64)
                g = np.floor(v * (255.0 / 65535.0) + 0.5).astype(np.uint8)
                return np.ascontiguousarray(np.repeat(g[..., None], 3, axis=2))
            if im.mode in ("I", "F"):
                raise KittiFormatError(path, f"image mode {im.mode!r} (32-bit integer or float "
                                             f"pixels) is not supported: expected 8-bit RGB or "
                                             f"grayscale, or 16-bit grayscale")  # fmt: skip
            return np.array(im.convert("RGB"))
    except FileNotFoundError:
        raise KittiFormatError(path, "file not found") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise KittiFormatError(path, f"cannot decode image ({exc})") from None


def sparse_depth_map(
    points_rect: np.ndarray,
    P: np.ndarray,
    shape: tuple[int, int],
    depth_range: tuple[float, float] = (2.0, 59.6),
    valid_shape: Optional[tuple[int, int]] = None,
) -> np.ndarray:
    """Sparse depth map ``[H, W]`` float32 (0 = no point) from camera-rect points.

    Each point with camera-rect depth z in the open interval ``depth_range`` is
    projected with ``P`` and goes to the nearest pixel (row ``floor(v + 0.5)``,
    column ``floor(u + 0.5)``; integer coordinates are pixel centres). When
    several points fall in one pixel **the nearest one wins** (smallest z), so an
    occluded surface seen by the LiDAR from its slightly different viewpoint
    does not overwrite the visible one. Pixels outside ``valid_shape`` (the
    image before padding; default ``shape``) stay 0.
    """
    H, W = shape
    vh, vw = valid_shape if valid_shape is not None else shape
    depth = np.zeros((H, W), dtype=np.float32)
    pts = np.asarray(points_rect, dtype=np.float64)
    if pts.size == 0:
        return depth
    uv, z = project_points(P, pts[:, :3])
    lo, hi = depth_range
    with np.errstate(invalid="ignore"):
        col = np.floor(uv[:, 0] + 0.5)
        row = np.floor(uv[:, 1] + 0.5)
        ok = (z > lo) & (z < hi) & (col >= 0) & (col < vw) & (row >= 0) & (row < vh)
    pix = row[ok].astype(np.int64) * W + col[ok].astype(np.int64)
    zk = z[ok]
    order = np.lexsort((zk, pix))  # by pixel, then nearest first
    pix, zk = pix[order], zk[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    depth.reshape(-1)[pix[first]] = zk[first]
    return depth


def kitti_difficulty(bbox: np.ndarray, occluded: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """KITTI difficulty per object: 0 easy, 1 moderate, 2 hard, -1 none (the
    evaluation's height > 40/25/25 px, occlusion <= 0/1/2, truncation <= 0.15/0.3/0.5)."""
    height = bbox[:, 3] - bbox[:, 1]
    out = np.full(len(height), -1, dtype=np.int64)
    limits = zip(MIN_HEIGHT, MAX_OCCLUSION, MAX_TRUNCATION)
    for d, (h, o, t) in reversed(list(enumerate(limits))):
        out[(height > h) & (occluded <= o) & (truncated <= t)] = d
    return out


@dataclass
class _Frame:
    fid: str
    line: int


class KittiDataset(Dataset):
    """A KITTI-format split as a torch Dataset (see the module docstring for the layout).

    Args:
        root: the directory holding ``ImageSets/`` and ``training/`` (``testing/``).
        split: ``ImageSets/<split>.txt``; ``"test"`` reads ``testing/``.
        classes: training classes; ``gt_classes`` are 1-based indices into it.
        class_map: label name -> class (default: Van -> Car, Person_sitting ->
            Pedestrian); objects whose mapped name is not in ``classes`` are
            dropped, ``DontCare`` boxes are kept as 2D ignore regions.
        preprocess: :class:`PreprocessConfig`.
        load_right: also read ``image_3`` (keys ``image_right``, ``image_right_raw``).
        load_points: read ``velodyne`` (keys ``points``, ``points_rect``, ``depth``).
        load_labels: read ``label_2`` (default: when ``label_2/`` exists).
        ids: frame ids to use instead of the split file.

    Every frame's files are checked at construction: an id without its files
    raises :class:`KittiFormatError` naming the split file and line. Reading a
    truncated or malformed file raises it naming that file (and line).

    A sample is a dict (``H x W`` = the padded input size, ``N`` objects):

    - ``image`` float32 ``[3, H, W]``: normalised RGB, zero padding;
      ``image_raw`` float32 ``[3, H, W]``: RGB in [0, 1] (for the RGB loss);
      ``image_right`` / ``image_right_raw`` when ``load_right``.
    - ``camera``: the input's :class:`mononerd.geometry.Camera` (P2, and P3 when the
      calib file has it, after resize + crop; the crop, the scale, the original
      ``image_shape`` (H, W) and the ``input_shape``: the image part of the input
      before padding); ``R0_rect`` ``[3, 3]``; ``Tr_velo_to_cam`` ``[3, 4]``.
    - ``points`` float32 ``[P, 4]``: the scan in the Velodyne frame (x, y, z,
      reflectance); ``points_rect`` ``[P, 4]``: the same in camera-rect;
      ``depth`` float32 ``[H, W]``: sparse depth map (:func:`sparse_depth_map`,
      0 = no point).
    - ``gt_boxes_cam`` float32 ``[N, 7]`` (x, y, z, h, w, l, ry), bottom centre;
      ``gt_boxes_lidar`` ``[N, 7]`` (x, y, z, l, w, h, heading) in pseudo-LiDAR,
      centre at mid-height (:mod:`mononerd.geometry`); ``gt_names`` list of
      mapped names; ``gt_classes`` int64 ``[N]`` (1-based); ``gt_boxes_2d``
      ``[N, 4]`` in input-image pixels (scaled and shifted by the crop, not
      clipped); ``gt_truncated``, ``gt_occluded`` (int64), ``gt_alpha``,
      ``gt_difficulty`` (int64, :func:`kitti_difficulty`, on the original image).
    - ``dontcare_boxes_2d`` float32 ``[K, 4]`` in input-image pixels.
    - ``frame_id`` str.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        classes: Sequence[str] = DEFAULT_CLASSES,
        class_map: Optional[Mapping[str, str]] = None,
        preprocess: PreprocessConfig = PreprocessConfig(),
        load_right: bool = False,
        load_points: bool = True,
        load_labels: Optional[bool] = None,
        ids: Optional[Sequence[str]] = None,
    ):
        self.root = Path(root)
        self.split = split
        self.classes = tuple(classes)
        self.class_map = dict(DEFAULT_CLASS_MAP if class_map is None else class_map)
        self.preprocess = preprocess
        self.load_right = load_right
        self.load_points = load_points
        self.base = split_dir(self.root, split)
        if load_labels is None:
            load_labels = frame_dir(self.root, split, "label_2").is_dir()
        self.load_labels = load_labels
        if ids is None:
            self.split_file = split_file(self.root, split)
            frames = [_Frame(f, n) for f, n in read_split_file(self.split_file)]
        else:
            self.split_file = Path("<ids>")
            frames = [_Frame(str(f), i + 1) for i, f in enumerate(ids)]
        self.frames = frames
        self._check_files()

    # -- files -------------------------------------------------------------
    def _paths(self, fid: str) -> dict[str, Path]:
        kinds = ["image_2", "calib"] + ["image_3"] * self.load_right
        kinds += ["velodyne"] * self.load_points + ["label_2"] * self.load_labels
        return {k: frame_file(self.root, self.split, k, fid) for k in kinds}

    def _check_files(self) -> None:
        listings: dict[str, set[str]] = {}
        for fr in self.frames:
            for kind, path in self._paths(fr.fid).items():
                if kind not in listings:
                    d = path.parent
                    listings[kind] = set(os.listdir(d)) if d.is_dir() else set()
                if path.name not in listings[kind]:
                    raise KittiFormatError(
                        self.split_file, f"frame {fr.fid!r}: missing {path}", fr.line
                    )

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def frame_ids(self) -> list[str]:
        return [f.fid for f in self.frames]

    # -- one sample ---------------------------------------------------------
    def __getitem__(self, index: int) -> dict[str, Any]:
        fid = self.frames[index].fid
        paths = self._paths(fid)
        calib = read_calib(paths["calib"])
        image = read_image(paths["image_2"])
        right = read_image(paths["image_3"]) if self.load_right else None
        points = read_velodyne(paths["velodyne"]) if self.load_points else None
        anno = read_label_file(paths["label_2"]) if self.load_labels else empty_anno()
        return build_sample(
            fid,
            image,
            calib,
            preprocess=self.preprocess,
            classes=self.classes,
            class_map=self.class_map,
            image_right=right,
            points=points,
            anno=anno,
            paths=paths,
        )

    def calibration(self, index: int) -> Calibration:
        """The frame's calibration as read from its file (before the crop)."""
        return read_calib(self._paths(self.frames[index].fid)["calib"])

    def _image(self, image: np.ndarray):
        return preprocess_image(image, self.preprocess)

    def _labels(self, anno: dict, top: int, left: int, scale: float) -> dict[str, Any]:
        return _label_tensors(anno, top, left, scale, self.classes, self.class_map)


def preprocess_image(image: np.ndarray, cfg: PreprocessConfig = PreprocessConfig()):
    """uint8 [H0, W0, 3] -> (normalised [3, H, W], raw [3, H, W], (top, left, scale, h, w))
    with the preprocessing of :class:`PreprocessConfig` (resize, crop, pad, normalise)."""
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
    if cfg.scale != 1.0:
        size = (int(round(x.shape[1] * cfg.scale)), int(round(x.shape[2] * cfg.scale)))
        x = torch.nn.functional.interpolate(
            x[None], size=size, mode="bilinear", align_corners=False, antialias=cfg.scale < 1.0
        )[0].clamp_(0.0, 1.0)
    h, w = x.shape[1:]
    top = h - cfg.crop_height if cfg.crop_height is not None and h > cfg.crop_height else 0
    left = (w - cfg.max_width) // 2 if cfg.max_width is not None and w > cfg.max_width else 0
    x = x[:, top:, left : left + (cfg.max_width or w)]
    in_h, in_w = x.shape[1:]
    m = cfg.pad_multiple
    H, W = -(-in_h // m) * m, -(-in_w // m) * m
    mean = torch.tensor(cfg.mean).view(3, 1, 1)
    std = torch.tensor(cfg.std).view(3, 1, 1)
    raw = torch.zeros(3, H, W)
    raw[:, :in_h, :in_w] = x
    norm = torch.zeros(3, H, W)
    norm[:, :in_h, :in_w] = (x - mean) / std
    return norm, raw, (int(top), int(left), float(cfg.scale), int(in_h), int(in_w))


def _label_tensors(
    anno: dict, top: int, left: int, scale: float, classes: Sequence[str], class_map: Mapping
) -> dict[str, Any]:
    names = [str(n) for n in anno["name"]]
    mapped = [class_map.get(n, n) for n in names]
    keep = np.array([m in classes and n != "DontCare" for n, m in zip(names, mapped)], bool)
    dc = np.array([n == "DontCare" for n in names], bool)
    shift = np.array([left, top, left, top], dtype=np.float64)
    boxes = np.concatenate(
        [anno["location"], anno["dimensions"], anno["rotation_y"][:, None]], axis=1
    )[keep]
    difficulty = kitti_difficulty(anno["bbox"], anno["occluded"], anno["truncated"])
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return {
        "gt_boxes_cam": f32(boxes.reshape(-1, 7)),
        "gt_boxes_lidar": f32(boxes_cam_to_lidar(boxes).reshape(-1, 7)),
        "gt_names": [m for m, k in zip(mapped, keep) if k],
        "gt_classes": torch.tensor(
            [list(classes).index(m) + 1 for m, k in zip(mapped, keep) if k], dtype=torch.int64
        ),
        "gt_boxes_2d": f32((anno["bbox"][keep] * scale - shift).reshape(-1, 4)),
        "gt_truncated": f32(anno["truncated"][keep]),
        "gt_occluded": torch.from_numpy(anno["occluded"][keep].astype(np.int64)),
        "gt_alpha": f32(anno["alpha"][keep]),
        "gt_difficulty": torch.from_numpy(difficulty[keep]),
        "dontcare_boxes_2d": f32((anno["bbox"][dc] * scale - shift).reshape(-1, 4)),
    }


def build_sample(
    frame_id: str,
    image: np.ndarray,
    calib: Calibration,
    preprocess: PreprocessConfig = PreprocessConfig(),
    classes: Sequence[str] = DEFAULT_CLASSES,
    class_map: Optional[Mapping[str, str]] = None,
    image_right: Optional[np.ndarray] = None,
    points: Optional[np.ndarray] = None,
    anno: Optional[dict] = None,
    paths: Optional[Mapping[str, Path]] = None,
) -> dict[str, Any]:
    """One sample (the keys of :class:`KittiDataset`) from arrays already read:
    ``image`` uint8 ``[H0, W0, 3]``, its :class:`Calibration`, optionally the right
    image, the Velodyne scan ``[P, 4]`` (keys ``points``, ``points_rect``,
    ``depth``) and the label annotation (default: no objects). ``paths`` (kind ->
    file) only name the files in errors. Used by :class:`KittiDataset` and for a
    single image at inference."""
    paths = dict(paths or {})
    classes = tuple(classes)
    class_map = dict(DEFAULT_CLASS_MAP if class_map is None else class_map)
    sample: dict[str, Any] = {"frame_id": frame_id}
    img, raw, geo = preprocess_image(image, preprocess)
    sample["image"], sample["image_raw"] = img, raw
    H0, W0 = image.shape[:2]
    if image_right is not None:
        if image_right.shape != image.shape:
            raise KittiFormatError(
                paths.get("image_3", "<image_3>"),
                f"size {image_right.shape[:2]} differs from image_2 {image.shape[:2]}",
            )
        sample["image_right"], sample["image_right_raw"], _ = preprocess_image(
            image_right, preprocess
        )
    top, left, scale, in_h, in_w = geo
    P2 = crop_projection(calib.P2, top, left, scale)
    P3 = None if calib.P3 is None else crop_projection(calib.P3, top, left, scale)
    if P3 is None and image_right is not None:
        raise KittiFormatError(
            paths.get("calib", "<calib>"), "missing P3 (needed for the right image)"
        )
    sample["camera"] = Camera.from_preprocessing(P2, P3, top, left, scale, (H0, W0),
                                                 (in_h, in_w))
    sample["R0_rect"] = torch.from_numpy(calib.R0_rect.astype(np.float32))
    sample["Tr_velo_to_cam"] = torch.from_numpy(calib.Tr_velo_to_cam.astype(np.float32))
    H, W = img.shape[1:]
    if points is not None:
        rect = velo_to_rect(points, calib.R0_rect, calib.Tr_velo_to_cam)
        if preprocess.fov_points:
            uv, z = project_points(P2, rect[:, :3])
            with np.errstate(invalid="ignore"):
                col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)  # pixel seen
                fov = (z > 0) & (col >= 0) & (col < in_w) & (row >= 0) & (row < in_h)
            points, rect = np.ascontiguousarray(points[fov]), rect[fov]
        sample["points"] = torch.from_numpy(points)
        sample["points_rect"] = torch.from_numpy(rect.astype(np.float32))
        depth = sparse_depth_map(rect, P2, (H, W), preprocess.depth_range, (in_h, in_w))
        sample["depth"] = torch.from_numpy(depth)
    anno = empty_anno() if anno is None else anno
    sample.update(_label_tensors(anno, top, left, scale, classes, class_map))
    return sample


# ---------------------------------------------------------------------------
# collate
# ---------------------------------------------------------------------------
_IMAGE_KEYS = ("image", "image_raw", "image_right", "image_right_raw", "depth")
_STACK_KEYS = ("R0_rect", "Tr_velo_to_cam")
_LIST_KEYS = ("frame_id", "gt_names")
# padded per-object keys -> the count key written next to them
_PAD_GROUPS = {
    "num_gt": (
        "gt_boxes_cam",
        "gt_boxes_lidar",
        "gt_classes",
        "gt_boxes_2d",
        "gt_truncated",
        "gt_occluded",
        "gt_alpha",
        "gt_difficulty",
    ),
    "num_dontcare": ("dontcare_boxes_2d",),
    "num_points": ("points", "points_rect"),
}


def _pad_stack(tensors: Sequence[torch.Tensor], fill: float = 0.0) -> torch.Tensor:
    """Stack tensors after padding every dimension to the largest size (at the end)."""
    shape = [max(t.shape[d] for t in tensors) for d in range(tensors[0].dim())]
    out = tensors[0].new_full([len(tensors)] + shape, fill)
    for i, t in enumerate(tensors):
        out[(i,) + tuple(slice(0, s) for s in t.shape)] = t
    return out


def collate_kitti(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch :class:`KittiDataset` samples (B >= 1).

    Images and depth maps are zero-padded to the largest H, W of the batch and
    stacked (``[B, 3, H, W]`` / ``[B, H, W]``); matrices and shapes are stacked.
    Per-object and per-point tensors are zero-padded to the largest count
    (``gt_boxes_cam [B, Nmax, 7]``, ``points [B, Pmax, 4]``, ...; padded
    ``gt_classes`` are 0) with the counts in ``num_gt``, ``num_dontcare``,
    ``num_points`` ``[B]`` and the masks ``gt_mask [B, Nmax]``,
    ``points_mask [B, Pmax]``. ``frame_id`` and ``gt_names`` stay lists;
    ``camera`` becomes the batch's :class:`~mononerd.geometry.Camera` (:meth:`Camera.stack`).
    """
    if not samples:
        raise ValueError("collate_kitti needs at least one sample")
    keys = set(samples[0])
    for s in samples[1:]:
        if set(s) != keys:
            raise ValueError(f"samples have different keys: {sorted(keys ^ set(s))}")
    batch: dict[str, Any] = {}
    for key in _IMAGE_KEYS:
        if key in keys:
            batch[key] = _pad_stack([s[key] for s in samples])
    for key in _STACK_KEYS:
        if key in keys:
            batch[key] = torch.stack([s[key] for s in samples])
    for key in _LIST_KEYS:
        if key in keys:
            batch[key] = [s[key] for s in samples]
    if "camera" in keys:
        batch["camera"] = Camera.stack([s["camera"] for s in samples])
    for count_key, group in _PAD_GROUPS.items():
        present = [k for k in group if k in keys]
        if not present:
            continue
        counts = torch.tensor([s[present[0]].shape[0] for s in samples], dtype=torch.int64)
        batch[count_key] = counts
        for key in present:
            batch[key] = _pad_stack([s[key] for s in samples])
        n = batch[present[0]].shape[1]
        mask = torch.arange(n)[None, :] < counts[:, None]
        if count_key == "num_gt":
            batch["gt_mask"] = mask
        elif count_key == "num_points":
            batch["points_mask"] = mask
    known = set(_IMAGE_KEYS + _STACK_KEYS + _LIST_KEYS) | {"camera"}
    known |= {k for g in _PAD_GROUPS.values() for k in g}
    for key in keys - known:  # anything else: a list
        batch[key] = [s[key] for s in samples]
    return batch
