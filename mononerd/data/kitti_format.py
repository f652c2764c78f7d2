"""KITTI object files: parsing and writing with errors that name the file and line.

Torch-free (NumPy only), so the evaluator and the synthetic generator use it
without torch.

Formats (``training/`` or ``testing/`` of the KITTI object benchmark)
--------------------------------------------------------------------
- ``label_2/ID.txt``: one object a line, 15 fields (+ a 16th, the score, in
  detection files)::

      type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]

  ``truncated`` in [0, 1], ``occluded`` in {0, 1, 2, 3}, ``alpha`` the
  observation angle, (x1, y1, x2, y2) the 2D box in pixels, (h, w, l) metres,
  (x, y, z) the bottom centre in camera-rect coordinates, ``ry`` the yaw.
  ``DontCare`` lines mark 2D regions without labels (their 3D fields are
  placeholders such as -1 / -1000 / -10).
- ``calib/ID.txt``: ``KEY: v1 v2 ...`` lines; ``P0..P3`` (3x4, row-major),
  ``R0_rect`` (3x3), ``Tr_velo_to_cam`` (3x4), ``Tr_imu_to_velo`` (3x4).
- ``velodyne/ID.bin``: float32 ``N x 4`` (x, y, z, reflectance), Velodyne frame.
- ``ImageSets/SPLIT.txt``: one frame id a line.

An *annotation* (``anno``) is a dict of NumPy arrays over the N objects of one
frame: ``name`` (str), ``truncated`` (float), ``occluded`` (int), ``alpha``,
``bbox [N, 4]``, ``dimensions [N, 3]`` in label-file order **(h, w, l)**,
``location [N, 3]``, ``rotation_y [N]`` and ``score [N]`` (0 for ground truth
without a score column).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence

import numpy as np

__all__ = [
    "ANNO_KEYS",
    "KITTI_CLASSES",
    "KITTI_TYPES",
    "KITTI_IMAGE_SHAPE",
    "KITTI_P2",
    "MAX_OCCLUSION",
    "MAX_TRUNCATION",
    "MIN_HEIGHT",
    "Calibration",
    "KittiFormatError",
    "anno_from_objects",
    "concat_annos",
    "empty_anno",
    "format_label_line",
    "parse_label_lines",
    "read_calib",
    "read_label_file",
    "read_split_file",
    "read_velodyne",
    "write_calib",
    "write_label_file",
]

# the benchmark's three evaluated classes
KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist")
# every object type of KITTI's label files (the devkit's readme)
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc",
               "DontCare")
# difficulty d (0 easy, 1 moderate, 2 hard): 2D box height > MIN_HEIGHT[d] px, occlusion
# <= MAX_OCCLUSION[d], truncation <= MAX_TRUNCATION[d] (the official devkit's limits)
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
# a typical left colour camera (P2 of training frame 000000) and its image size (H, W)
KITTI_P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
                     [0.0, 721.5377, 172.854, 0.2163791],
                     [0.0, 0.0, 1.0, 0.002745884]])
KITTI_IMAGE_SHAPE = (375, 1242)

ANNO_KEYS = (
    "name",
    "truncated",
    "occluded",
    "alpha",
    "bbox",
    "dimensions",
    "location",
    "rotation_y",
    "score",
)


class KittiFormatError(ValueError):
    """A KITTI file is missing, truncated or malformed.

    ``path`` and ``line`` (1-based, or None for the whole file) say where.
    """

    def __init__(
        self, path: str | os.PathLike, message: Optional[str] = None, line: Optional[int] = None
    ):
        if message is None:  # rebuilt from its text alone (e.g. by a DataLoader worker)
            super().__init__(str(path))
            self.path, self.line, self.reason = None, None, str(path)
            return
        self.path = os.fspath(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        if self.path is None:
            return (type(self), (self.args[0],))
        return (type(self), (self.path, self.reason, self.line))


def _read_text(path: str | os.PathLike) -> list[str]:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read().splitlines()
    except FileNotFoundError:
        raise KittiFormatError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KittiFormatError(path, f"cannot read: {exc}") from None


def _floats(tokens: Sequence[str], path, line: int, what: str) -> list[float]:
    out = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise KittiFormatError(path, f"{what}: {tok!r} is not a number", line) from None
        if not math.isfinite(v):
            raise KittiFormatError(path, f"{what}: value {tok!r} is not finite", line)
        out.append(v)
    return out


# ---------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------
def empty_anno() -> dict[str, np.ndarray]:
    """An annotation with no objects (all arrays of length 0)."""
    return {
        "name": np.zeros(0, dtype="<U16"),
        "truncated": np.zeros(0),
        "occluded": np.zeros(0, dtype=np.int64),
        "alpha": np.zeros(0),
        "bbox": np.zeros((0, 4)),
        "dimensions": np.zeros((0, 3)),
        "location": np.zeros((0, 3)),
        "rotation_y": np.zeros(0),
        "score": np.zeros(0),
    }


def parse_label_lines(
    lines: Iterable[str], path: str | os.PathLike = "<label>", require_score: bool = False
) -> dict[str, np.ndarray]:
    """Parse label lines into an annotation (see the module docstring).

    Blank lines are skipped. A line with other than 15 or 16 fields, a field
    that is not a number, an occlusion that is not an integer or a negative
    size raises :class:`KittiFormatError` naming ``path`` and the line.
    ``require_score``: every line must have the 16th (score) field.
    """
    names, rows, occ, scores = [], [], [], []
    for number, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) not in (15, 16):
            raise KittiFormatError(
                path, f"expected 15 or 16 fields, found {len(tokens)} (truncated line?)", number
            )
        if require_score and len(tokens) != 16:
            raise KittiFormatError(path, "detection line without a score (16th field)", number)
        values = _floats(tokens[1:], path, number, "label")
        if values[1] != int(values[1]):
            raise KittiFormatError(path, f"occlusion {tokens[2]!r} is not an integer", number)
        if tokens[0] != "DontCare" and min(values[7:10]) < 0:
            raise KittiFormatError(path, "negative box size (h, w, l)", number)
        names.append(tokens[0])
        occ.append(int(values[1]))
        rows.append(values[:1] + values[2:14])
        scores.append(values[14] if len(values) == 15 else 0.0)
    if not names:
        return empty_anno()
    arr = np.asarray(rows, dtype=np.float64)
    return {
        "name": np.asarray(names),
        "truncated": arr[:, 0],
        "occluded": np.asarray(occ, dtype=np.int64),
        "alpha": arr[:, 1],
        "bbox": arr[:, 2:6],
        "dimensions": arr[:, 6:9],
        "location": arr[:, 9:12],
        "rotation_y": arr[:, 12],
        "score": np.asarray(scores, dtype=np.float64),
    }


def read_label_file(path: str | os.PathLike, require_score: bool = False) -> dict[str, np.ndarray]:
    """Read a ``label_2`` (or detection) file; an empty file is a frame without objects."""
    return parse_label_lines(_read_text(path), path, require_score)


def format_label_line(
    name: str,
    truncated: float,
    occluded: int,
    alpha: float,
    bbox: Sequence[float],
    dimensions: Sequence[float],
    location: Sequence[float],
    rotation_y: float,
    score: Optional[float] = None,
) -> str:
    """One label line; ``dimensions`` in file order (h, w, l). Two decimals as in KITTI
    (the score gets four)."""
    fields = [name, f"{truncated:.2f}", f"{int(occluded):d}", f"{alpha:.2f}"]
    fields += [f"{v:.2f}" for v in bbox]
    fields += [f"{v:.2f}" for v in dimensions]
    fields += [f"{v:.2f}" for v in location]
    fields.append(f"{rotation_y:.2f}")
    if score is not None:
        fields.append(f"{score:.4f}")
    return " ".join(fields)


def write_label_file(
    path: str | os.PathLike, anno: dict[str, np.ndarray], with_score: bool = False
) -> None:
    """Write an annotation as a label file (``with_score``: add the 16th column)."""
    lines = []
    for i in range(len(anno["name"])):
        lines.append(
            format_label_line(
                str(anno["name"][i]),
                float(anno["truncated"][i]),
                int(anno["occluded"][i]),
                float(anno["alpha"][i]),
                anno["bbox"][i],
                anno["dimensions"][i],
                anno["location"][i],
                float(anno["rotation_y"][i]),
                float(anno["score"][i]) if with_score else None,
            )
        )
    with open(path, "w", encoding="utf-8") as f:
        f.write("".join(line + "\n" for line in lines))


def anno_from_objects(objects: Sequence[dict]) -> dict[str, np.ndarray]:
    """Build an annotation from a list of per-object dicts with the ``ANNO_KEYS``."""
    if not objects:
        return empty_anno()
    out = {}
    for key in ANNO_KEYS:
        vals = [o.get(key, 0.0) for o in objects]
        if key == "name":
            out[key] = np.asarray(vals)
        elif key == "occluded":
            out[key] = np.asarray(vals, dtype=np.int64)
        else:
            out[key] = np.asarray(vals, dtype=np.float64)
    return out


def concat_annos(annos: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate annotations object-wise."""
    if not annos:
        return empty_anno()
    return {k: np.concatenate([np.asarray(a[k]) for a in annos]) for k in ANNO_KEYS}


# ---------------------------------------------------------------------------
# calibration
# ---------------------------------------------------------------------------
_CALIB_SHAPES = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}
_CALIB_ALIASES = {
    "R_rect": "R0_rect",
    "Tr_velo_cam": "Tr_velo_to_cam",
    "Tr_imu_velo": "Tr_imu_to_velo",
}


@dataclass
class Calibration:
    """Camera/LiDAR calibration of one frame (float64 arrays).

    ``P2``/``P3``: 3x4 projections of the left/right colour cameras from the
    camera-rect frame; ``R0_rect``: 3x3 rectifying rotation;
    ``Tr_velo_to_cam``: 3x4 Velodyne -> camera-0 (unrectified). ``extra`` holds
    the remaining keys (P0, P1, Tr_imu_to_velo, ...).
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    P3: Optional[np.ndarray] = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def velo_to_rect(self) -> np.ndarray:
        """The 4x4 matrix ``R0_rect @ Tr_velo_to_cam`` (both padded to 4x4)."""
        R = np.eye(4)
        R[:3, :3] = self.R0_rect
        T = np.eye(4)
        T[:3, :] = self.Tr_velo_to_cam
        return R @ T


def read_calib(path: str | os.PathLike) -> Calibration:
    """Read a calib file. ``P2``, ``R0_rect`` and ``Tr_velo_to_cam`` are required;
    a line that is not ``KEY: numbers``, a wrong number count or a duplicate key
    raises :class:`KittiFormatError` naming the line."""
    mats: dict[str, np.ndarray] = {}
    for number, raw in enumerate(_read_text(path), start=1):
        if not raw.strip():
            continue
        key, sep, rest = raw.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise KittiFormatError(
                path, f"expected 'KEY: values', found {raw.strip()[:40]!r}", number
            )
        key = _CALIB_ALIASES.get(key, key)
        values = _floats(rest.split(), path, number, key)
        shape = _CALIB_SHAPES.get(key)
        if shape is not None and len(values) != shape[0] * shape[1]:
            raise KittiFormatError(
                path, f"{key} needs {shape[0] * shape[1]} numbers, found {len(values)}", number
            )
        if key in mats:
            raise KittiFormatError(path, f"duplicate key {key}", number)
        mats[key] = np.asarray(values).reshape(shape) if shape else np.asarray(values)
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if key not in mats:
            raise KittiFormatError(path, f"missing {key}")
    if abs(np.linalg.det(mats["P2"][:, :3])) < 1e-12:
        raise KittiFormatError(path, "P2 has a singular 3x3 part")
    extra = {k: v for k, v in mats.items() if k not in ("P2", "P3", "R0_rect", "Tr_velo_to_cam")}
    return Calibration(mats["P2"], mats["R0_rect"], mats["Tr_velo_to_cam"], mats.get("P3"), extra)


def write_calib(path: str | os.PathLike, calib: Calibration) -> None:
    """Write a calib file with P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    (missing optional matrices are written as P2 / identity-like placeholders)."""
    P2 = np.asarray(calib.P2)
    mats = {
        "P0": calib.extra.get("P0", P2),
        "P1": calib.extra.get("P1", P2),
        "P2": P2,
        "P3": calib.P3 if calib.P3 is not None else P2,
        "R0_rect": calib.R0_rect,
        "Tr_velo_to_cam": calib.Tr_velo_to_cam,
        "Tr_imu_to_velo": calib.extra.get("Tr_imu_to_velo", np.eye(4)[:3]),
    }
    with open(path, "w", encoding="utf-8") as f:
        for key, m in mats.items():
            f.write(key + ": " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()) + "\n")


# ---------------------------------------------------------------------------
# point clouds and splits
# ---------------------------------------------------------------------------
def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.bin`` scan as float32 ``[N, 4]``; a size that is not a multiple of
    16 bytes (a truncated file) or non-finite values raise :class:`KittiFormatError`."""
    try:
        size = os.path.getsize(path)
    except OSError:
        raise KittiFormatError(path, "file not found") from None
    if size % 16 != 0:
        raise KittiFormatError(path, f"size {size} bytes is not a multiple of 16 (truncated?)")
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise KittiFormatError(path, f"non-finite value in point {bad}")
    return points


def read_split_file(path: str | os.PathLike) -> list[tuple[str, int]]:
    """Frame ids of an ImageSets file as ``(id, line_number)``; blank lines are
    skipped, a line with more than one token or a duplicate id raises."""
    out: list[tuple[str, int]] = []
    seen: dict[str, int] = {}
    for number, raw in enumerate(_read_text(path), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != 1:
            raise KittiFormatError(
                path, f"expected one frame id, found {raw.strip()[:40]!r}", number
            )
        fid = tokens[0]
        if fid in seen:
            raise KittiFormatError(
                path, f"duplicate id {fid!r} (first on line {seen[fid]})", number
            )
        seen[fid] = number
        out.append((fid, number))
    return out
