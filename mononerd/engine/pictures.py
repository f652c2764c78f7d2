"""Pictures of one frame's prediction (matplotlib, Agg backend; PNG files).

- ``<id>_boxes.png``: the predicted 3D boxes (projected corners) on the input image,
  ground truth dashed in :data:`GT_COLOUR` when the frame has labels;
- ``<id>_bev.png``: bird's-eye view of the same boxes over the predicted density;
- ``<id>_depth.png``: the rendered depth map (colour-mapped, with a colour bar);
- ``<id>_rgb.png``: the rendered RGB;
- ``<id>_density.png``: the predicted density summed over height (``bev_density``,
  the paper's Fig. 6 view), log-scaled, with a colour bar.

Detections: only those with score >= ``min_score`` (default :data:`DRAW_SCORE`; the
model keeps boxes from ``model.head.score_threshold``, the authors' 0.1, which on a
frame is a crowd of low-score boxes) are drawn, solid, coloured by score with the
:data:`SCORE_CMAP` colormap from ``min_score`` (red) to 1 (yellow), a colour bar and a
label "class score" per box when the config has several classes; the title says the
threshold and how many of the frame's detections pass it. The same holds for the 2D
auxiliary head's boxes (``<id>_boxes_2d.png``).

BEV axes: forward (pseudo-LiDAR x) up, left (y) to the left, metres, over the
voxel grid's extent (``cfg.model.voxel``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from mononerd.data.kitti_format import parse_label_lines
from mononerd.data.kitti_output import BOX_EDGES, kitti_lines
from mononerd.geometry import box_corners_cam, box_corners_lidar, project_points

__all__ = ["DRAW_SCORE", "GT_COLOUR", "SCORE_CMAP", "loss_curve",
           "save_frame_pictures"]

GT_COLOUR = "#00e5ff"  # ground truth: cyan, dashed (no score colour is near it)
SCORE_CMAP = "autumn"  # detections: red (min_score) to yellow (score 1)
DRAW_SCORE = 0.3  # the default lowest score drawn


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _np(x) -> np.ndarray:
    try:
        import torch

        if isinstance(x, torch.Tensor):
            return x.detach().float().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(x)


class _ScoreStyle:
    """Which detections are drawn (score >= ``min_score``, low scores first so the best
    are on top) and their colours (``SCORE_CMAP`` over [min_score, 1])."""

    def __init__(self, scores, min_score: float):
        import matplotlib

        self.scores = _np(scores).reshape(-1).astype(np.float64)
        self.min_score = float(min_score)
        keep = np.flatnonzero(self.scores >= self.min_score)
        self.keep = keep[np.argsort(self.scores[keep], kind="stable")]
        self.norm = matplotlib.colors.Normalize(self.min_score, max(1.0, self.min_score + 1e-6))
        self.cmap = matplotlib.colormaps[SCORE_CMAP]

    def colour(self, k: int) -> str:
        return _hex(self.cmap(self.norm(self.scores[k])))

    def label(self, k: int, name: str) -> str:
        return f"{name} {self.scores[k]:.2f}"

    def title(self) -> str:
        return (f"{len(self.keep)} of {len(self.scores)} detections with score >= "
                f"{self.min_score:.2f} (solid, coloured by score)")

    def colour_bar(self, fig, ax, **kw) -> None:
        import matplotlib

        sm = matplotlib.cm.ScalarMappable(norm=self.norm, cmap=self.cmap)
        fig.colorbar(sm, ax=ax, label="detection score", **kw)


def _hex(rgba) -> str:
    import matplotlib

    return matplotlib.colors.to_hex(rgba)


def _legend(ax, plt, gt: bool, loc: str = "lower right") -> None:
    """Solid = detection (coloured by score), dashed cyan = ground truth."""
    import matplotlib

    top = _hex(matplotlib.colormaps[SCORE_CMAP](1.0))
    handles = [plt.Line2D([], [], color=top, lw=1.2, label="detection (colour: score)")]
    if gt:
        handles.append(plt.Line2D([], [], color=GT_COLOUR, lw=1.2, ls="--",
                                  label="ground truth"))  # fmt: skip
    ax.legend(handles=handles, loc=loc, fontsize=7, framealpha=0.6)


def _draw_boxes_cam(ax, boxes: np.ndarray, colours, P: np.ndarray, style: str = "-",
                    labels=None) -> None:  # fmt: skip
    if len(boxes) == 0:
        return
    corners = box_corners_cam(boxes)  # [N, 8, 3]
    for k in range(len(boxes)):
        if np.any(corners[k, :, 2] <= 0.1):
            continue
        uv, _ = project_points(P, corners[k])
        for a, b in BOX_EDGES:
            ax.plot([uv[a, 0], uv[b, 0]], [uv[a, 1], uv[b, 1]], style, color=colours[k],
                    linewidth=1.2)  # fmt: skip
        if labels is not None:
            top = int(np.argmin(uv[:, 1]))
            ax.text(uv[top, 0], uv[top, 1] - 1, labels[k], color=colours[k], fontsize=6,
                    ha="center", va="bottom", clip_on=True)  # fmt: skip


def _draw_boxes_bev(ax, boxes_lidar: np.ndarray, colours, style: str = "-") -> None:
    if len(boxes_lidar) == 0:
        return
    corners = box_corners_lidar(boxes_lidar)[:, :4, :2]  # [N, 4, (x, y)]
    for k in range(len(boxes_lidar)):
        c = np.vstack([corners[k], corners[k][:1]])
        ax.plot(c[:, 1], c[:, 0], style, color=colours[k], linewidth=1.2)
        front = corners[k][[0, 3]].mean(0)  # the +length face
        centre = corners[k].mean(0)
        ax.plot([centre[1], front[1]], [centre[0], front[0]], style, color=colours[k],
                linewidth=1.0)  # fmt: skip


def _class_name(classes: list[str], label) -> str:
    """The class name of a 0-based label; ``"?"`` outside ``classes``."""
    return classes[int(label)] if 0 <= int(label) < len(classes) else "?"


@dataclass
class _Frame:
    """What the pictures of one frame draw: the input image and its projection, the
    detections (as written to the KITTI file and as the model's LiDAR boxes), the
    ground truth, the rendered maps and the grid they live on."""

    frame_id: str
    image: np.ndarray  # [in_h, in_w, 3] in [0, 1]
    in_h: int
    in_w: int
    P2: np.ndarray  # [3, 4]
    classes: list[str]
    min_score: float
    boxes_cam: np.ndarray  # [N, 7] camera boxes of the KITTI lines
    names_cam: list[str]
    scores_cam: np.ndarray  # [N] the scores the KITTI lines give
    boxes_lidar: np.ndarray  # [M, 7] the model's boxes
    names_lidar: list[str]
    scores_lidar: Any  # [M] the model's scores
    detections_2d: Optional[dict[str, Any]]  # the 2D head's boxes, scores, labels
    gt_cam: Optional[np.ndarray]  # [G, 7]; None without labels
    gt_lidar: Optional[np.ndarray]  # [G, 7]
    gt_2d: Optional[np.ndarray]  # [G, 4] x1, y1, x2, y2
    density: Optional[np.ndarray]  # [nx, ny] density summed over height
    depth: Optional[np.ndarray]  # [in_h, in_w] metres
    rgb: Optional[np.ndarray]  # [in_h, in_w, 3]
    voxel: Any  # cfg.model.voxel
    depth_range: tuple[float, float]  # cfg.model.frustum near, far

    @property
    def many(self) -> bool:
        """Several classes: each drawn box is labelled "class score"."""
        return len(self.classes) > 1

    @property
    def wide(self) -> tuple[float, float]:
        """Figure size (inches) of the image-shaped pictures: 6 to 12 wide."""
        aspect = self.in_w / max(self.in_h, 1)
        w = min(12.0, max(6.0, 2.2 * aspect))
        return (w, w / aspect + 0.6)

    @property
    def bev_size(self) -> tuple[float, float]:
        """Figure size (inches) of the bird's-eye pictures: 6 wide, the grid's aspect."""
        v = self.voxel
        return (6, 6 * (v.x[1] - v.x[0]) / (v.y[1] - v.y[0]))

    @property
    def bev_extent(self) -> tuple[float, float, float, float]:
        """``imshow`` extent of the density: (y_min, y_max, x_min, x_max) metres."""
        v = self.voxel
        return (v.y[0], v.y[1], v.x[0], v.x[1])


def _camera_detections(frame_id: str, det: dict[str, Any], classes, camera):
    """The detections as the KITTI file has them: camera boxes [N, 7] (x, y, z, h, w,
    l, ry), names and the written scores."""
    lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"], classes, camera)
    anno = parse_label_lines(lines, f"<detections of {frame_id}>")
    boxes = np.concatenate([anno["location"], anno["dimensions"],
                            anno["rotation_y"][:, None]], axis=1)  # fmt: skip
    return boxes, [str(n) for n in anno["name"]], anno["score"]


def _ground_truth(sample: dict[str, Any], index: int):
    """The first ``num_gt`` ground-truth boxes of item ``index``: camera [G, 7], LiDAR
    [G, 7] and 2D [G, 4] (the last None without ``gt_boxes_2d``); all None without labels."""
    if "num_gt" not in sample:
        return None, None, None
    n = int(sample["num_gt"][index])
    gt_cam = _np(sample["gt_boxes_cam"][index])[:n].astype(np.float64)
    gt_lidar = _np(sample["gt_boxes_lidar"][index])[:n].astype(np.float64)
    gt_2d = _np(sample["gt_boxes_2d"][index])[:n] if "gt_boxes_2d" in sample else None
    return gt_cam, gt_lidar, gt_2d


def _gather_frame(frame_id: str, sample: dict[str, Any], output: dict[str, Any], cfg,
                  index: int, min_score: float) -> _Frame:  # fmt: skip
    """Item ``index`` of the batch ``sample`` and the model's ``output`` as a
    :class:`_Frame` (the image and the rendered maps cut to the input shape)."""
    camera = sample["camera"][index]
    in_h, in_w = (int(v) for v in _np(camera.input_shape))

    def item(key: str):
        return _np(output[key][index]) if output.get(key) is not None else None

    classes = list(cfg.data.classes)
    det = output["detections"][index]
    boxes_cam, names_cam, scores_cam = _camera_detections(frame_id, det, cfg.data.classes,
                                                          camera)  # fmt: skip
    gt_cam, gt_lidar, gt_2d = _ground_truth(sample, index)
    depth, rgb = item("depth"), item("rgb")
    d2 = output.get("detections_2d")
    return _Frame(
        frame_id=frame_id,
        image=_np(sample["image_raw"][index]).transpose(1, 2, 0)[:in_h, :in_w].clip(0, 1),
        in_h=in_h, in_w=in_w, P2=_np(camera.P2).astype(np.float64), classes=classes,
        min_score=min_score, boxes_cam=boxes_cam, names_cam=names_cam, scores_cam=scores_cam,
        boxes_lidar=_np(det["boxes_lidar"]).reshape(-1, 7).astype(np.float64),
        names_lidar=[_class_name(classes, c) for c in _np(det["labels"]).reshape(-1)],
        scores_lidar=det["scores"], detections_2d=None if d2 is None else d2[index],
        gt_cam=gt_cam, gt_lidar=gt_lidar, gt_2d=gt_2d, density=item("bev_density"),
        depth=None if depth is None else depth[:in_h, :in_w],
        rgb=None if rgb is None else rgb.transpose(1, 2, 0)[:in_h, :in_w].clip(0, 1),
        voxel=cfg.model.voxel,
        depth_range=(cfg.model.frustum.near, cfg.model.frustum.far),
    )  # fmt: skip


def _finish_image_axes(fig, ax, plt, f: _Frame, style: _ScoreStyle, has_gt: bool,
                       what: str) -> None:  # fmt: skip
    """Input-image axes: pixel limits, no axes, legend, score colour bar, title."""
    ax.set_xlim(0, f.in_w - 1)
    ax.set_ylim(f.in_h - 1, 0)
    ax.set_axis_off()
    _legend(ax, plt, has_gt)
    style.colour_bar(fig, ax, fraction=0.025, pad=0.01)
    ax.set_title(f"{f.frame_id}: {what}{style.title()};\nground truth dashed", fontsize=9)


def _boxes_picture(plt, f: _Frame):
    """The 3D boxes (projected corners) on the input image, ground truth dashed."""
    fig, ax = plt.subplots(figsize=f.wide)
    ax.imshow(f.image)
    if f.gt_cam is not None:
        _draw_boxes_cam(ax, f.gt_cam, [GT_COLOUR] * len(f.gt_cam), f.P2, style="--")
    st = _ScoreStyle(f.scores_cam, f.min_score)
    k = st.keep
    _draw_boxes_cam(ax, f.boxes_cam[k], [st.colour(i) for i in k], f.P2,
                    labels=[st.label(i, f.names_cam[i]) for i in k] if f.many else None)
    _finish_image_axes(fig, ax, plt, f, st, f.gt_cam is not None, "")
    return fig


def _boxes_2d_picture(plt, f: _Frame):
    """The 2D auxiliary head's boxes on the input image (None when the head is off)."""
    if f.detections_2d is None:
        return None
    d2 = f.detections_2d
    fig, ax = plt.subplots(figsize=f.wide)
    ax.imshow(f.image)
    for x1, y1, x2, y2 in f.gt_2d if f.gt_2d is not None else []:
        ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False,
                                   ls="--", lw=1.0, ec=GT_COLOUR))  # fmt: skip
    st = _ScoreStyle(d2["scores"], f.min_score)
    boxes2, labels2 = _np(d2["boxes"]).reshape(-1, 4), _np(d2["labels"]).reshape(-1)
    for i in st.keep:
        x1, y1, x2, y2 = boxes2[i]
        ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.2,
                                   ec=st.colour(i)))  # fmt: skip
        if f.many:
            ax.text(x1, y1, st.label(i, _class_name(f.classes, labels2[i])),
                    color=st.colour(i), fontsize=6, va="bottom", clip_on=True)  # fmt: skip
    _finish_image_axes(fig, ax, plt, f, st, f.gt_2d is not None, "2D auxiliary head, ")
    return fig


def _bev_picture(plt, f: _Frame):
    """Bird's-eye view of the LiDAR boxes over the log density (gray), ground truth
    dashed; forward up, left to the left."""
    v = f.voxel
    fig, ax = plt.subplots(figsize=f.bev_size)
    if f.density is not None:
        ax.imshow(np.log1p(np.maximum(f.density, 0)).T, origin="lower", extent=f.bev_extent,
                  cmap="gray", aspect="equal", interpolation="nearest")  # fmt: skip
    if f.gt_lidar is not None:
        _draw_boxes_bev(ax, f.gt_lidar, [GT_COLOUR] * len(f.gt_lidar), style="--")
    st = _ScoreStyle(f.scores_lidar, f.min_score)
    bl, k = f.boxes_lidar, st.keep
    _draw_boxes_bev(ax, bl[k], [st.colour(i) for i in k])
    for i in k if f.many else []:
        x, y = bl[i, 0], bl[i, 1]
        ax.text(y, x + 0.5 * bl[i, 3] + 0.3, st.label(i, f.names_lidar[i]),
                color=st.colour(i), fontsize=6, ha="center", va="bottom",
                clip_on=True)  # fmt: skip
    ax.set_xlim(v.y[1], v.y[0])
    ax.set_ylim(v.x[0], v.x[1])
    ax.set_xlabel("left (m)")
    ax.set_ylabel("forward (m)")
    _legend(ax, plt, f.gt_lidar is not None, loc="upper right")
    st.colour_bar(fig, ax, fraction=0.04, pad=0.02)
    ax.set_title(f"bird's-eye view: {st.title()};\nground truth dashed", fontsize=9)
    return fig


def _depth_picture(plt, f: _Frame):
    """The rendered depth, turbo over [near, far] with a colour bar (None without it)."""
    if f.depth is None:
        return None
    fig, ax = plt.subplots(figsize=f.wide)
    near, far = f.depth_range
    im = ax.imshow(f.depth, cmap="turbo", vmin=near, vmax=far)
    fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01, label="depth (m)")
    ax.set_axis_off()
    ax.set_title("rendered depth")
    return fig


def _rgb_picture(plt, f: _Frame):
    """The rendered RGB (None without it)."""
    if f.rgb is None:
        return None
    fig, ax = plt.subplots(figsize=f.wide)
    ax.imshow(f.rgb)
    ax.set_axis_off()
    ax.set_title("rendered RGB")
    return fig


def _density_picture(plt, f: _Frame):
    """The density summed over height, log(1 + d) in magma (the paper's Fig. 6 view;
    None without it)."""
    if f.density is None:
        return None
    v = f.voxel
    fig, ax = plt.subplots(figsize=f.bev_size)
    im = ax.imshow(np.log1p(np.maximum(f.density, 0)).T, origin="lower", extent=f.bev_extent,
                   cmap="magma", aspect="equal", interpolation="bilinear")  # fmt: skip
    fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02, label="log(1 + density summed over z)")
    ax.set_xlim(v.y[1], v.y[0])
    ax.set_xlabel("left (m)")
    ax.set_ylabel("forward (m)")
    ax.set_title("predicted density (bird's-eye view)")
    return fig


_PICTURES = {"boxes": _boxes_picture, "boxes_2d": _boxes_2d_picture, "bev": _bev_picture,
             "depth": _depth_picture, "rgb": _rgb_picture, "density": _density_picture}


def save_frame_pictures(
    out_dir: str | Path,
    frame_id: str,
    sample: dict[str, Any],
    output: dict[str, Any],
    cfg,
    index: int = 0,
    dpi: int = 110,
    min_score: Optional[float] = None,
) -> dict[str, str]:
    """Write the pictures of batch item ``index`` (``sample`` = the batch given to the
    model, ``output`` = its eval-mode output): ``boxes``, ``bev``, ``depth``, ``rgb``,
    ``density``, and ``boxes_2d`` when the 2D auxiliary head is on; returns
    ``{kind: path}``. Detections with a score below ``min_score`` (default
    :data:`DRAW_SCORE`) are not drawn."""
    min_score = DRAW_SCORE if min_score is None else float(min_score)
    plt = _plt()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frame = _gather_frame(frame_id, sample, output, cfg, index, min_score)
    paths: dict[str, str] = {}
    for kind, draw in _PICTURES.items():
        fig = draw(plt, frame)
        if fig is None:
            continue
        path = out_dir / f"{frame_id}_{kind}.png"
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        paths[kind] = str(path)
    return paths


def loss_curve(log_path: str | Path, out_png: str | Path, title: Optional[str] = None) -> bool:
    """Plot the loss and its terms per step from ``log.jsonl``; False when it has no steps."""
    import json

    plt = _plt()
    steps, series = [], {}
    for line in Path(log_path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "eval" in rec or "loss" not in rec:
            continue
        steps.append(rec["step"])
        for k, v in rec.items():
            skip = k in ("step", "epoch", "lr", "seconds", "grad_norm")
            if skip or not isinstance(v, (int, float)):
                continue
            series.setdefault(k, []).append((rec["step"], v))
    if not steps:
        return False
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, pts in series.items():
        xs, ys = zip(*pts)
        ax.plot(xs, ys, label=k, linewidth=2.0 if k == "loss" else 1.0)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if all(y > 0 for pts in series.values() for _, y in pts):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(title or "training loss")
    fig.savefig(out_png, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return True
