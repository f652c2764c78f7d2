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
    camera = sample["camera"][index]
    in_h, in_w = (int(v) for v in _np(camera.input_shape))
    image = _np(sample["image_raw"][index]).transpose(1, 2, 0)[:in_h, :in_w].clip(0, 1)
    P2 = _np(camera.P2).astype(np.float64)
    det = output["detections"][index]
    lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"], cfg.data.classes,
                        camera)
    anno = parse_label_lines(lines, f"<detections of {frame_id}>")
    boxes_cam = np.concatenate([anno["location"], anno["dimensions"],
                                anno["rotation_y"][:, None]], axis=1)  # fmt: skip
    names = [str(n) for n in anno["name"]]
    classes = list(cfg.data.classes)
    many = len(classes) > 1
    img_style = _ScoreStyle(anno["score"], min_score)
    bl = _np(det["boxes_lidar"]).reshape(-1, 7).astype(np.float64)
    bl_names = [classes[int(c)] if 0 <= int(c) < len(classes) else "?"
                for c in _np(det["labels"]).reshape(-1)]  # fmt: skip
    bev_style = _ScoreStyle(det["scores"], min_score)
    gt_cam = gt_lidar = None
    if "num_gt" in sample:
        n = int(sample["num_gt"][index])
        gt_cam = _np(sample["gt_boxes_cam"][index])[:n].astype(np.float64)
        gt_lidar = _np(sample["gt_boxes_lidar"][index])[:n].astype(np.float64)
    paths: dict[str, str] = {}
    aspect = in_w / max(in_h, 1)
    wide = (min(12.0, max(6.0, 2.2 * aspect)), min(12.0, max(6.0, 2.2 * aspect)) / aspect + 0.6)

    def save(fig, kind: str) -> None:
        p = out_dir / f"{frame_id}_{kind}.png"
        fig.savefig(p, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        paths[kind] = str(p)

    # 3D boxes on the image
    fig, ax = plt.subplots(figsize=wide)
    ax.imshow(image)
    if gt_cam is not None:
        _draw_boxes_cam(ax, gt_cam, [GT_COLOUR] * len(gt_cam), P2, style="--")
    k = img_style.keep
    _draw_boxes_cam(ax, boxes_cam[k], [img_style.colour(i) for i in k], P2,
                    labels=[img_style.label(i, names[i]) for i in k] if many else None)
    ax.set_xlim(0, in_w - 1)
    ax.set_ylim(in_h - 1, 0)
    ax.set_axis_off()
    _legend(ax, plt, gt_cam is not None)
    img_style.colour_bar(fig, ax, fraction=0.025, pad=0.01)
    ax.set_title(f"{frame_id}: {img_style.title()};\nground truth dashed", fontsize=9)
    save(fig, "boxes")

    # 2D detections of the auxiliary head (when it is on)
    if output.get("detections_2d") is not None:
        d2 = output["detections_2d"][index]
        fig, ax = plt.subplots(figsize=wide)
        ax.imshow(image)
        has_gt = "gt_boxes_2d" in sample and "num_gt" in sample
        if has_gt:
            n = int(sample["num_gt"][index])
            for x1, y1, x2, y2 in _np(sample["gt_boxes_2d"][index])[:n]:
                ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False,
                                           ls="--", lw=1.0, ec=GT_COLOUR))
        st = _ScoreStyle(d2["scores"], min_score)
        boxes2, labels2 = _np(d2["boxes"]).reshape(-1, 4), _np(d2["labels"]).reshape(-1)
        for i in st.keep:
            x1, y1, x2, y2 = boxes2[i]
            name = classes[int(labels2[i])] if 0 <= int(labels2[i]) < len(classes) else "?"
            ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.2,
                                       ec=st.colour(i)))
            if many:
                ax.text(x1, y1, st.label(i, name), color=st.colour(i), fontsize=6,
                        va="bottom", clip_on=True)  # fmt: skip
        ax.set_xlim(0, in_w - 1)
        ax.set_ylim(in_h - 1, 0)
        ax.set_axis_off()
        _legend(ax, plt, has_gt)
        st.colour_bar(fig, ax, fraction=0.025, pad=0.01)
        ax.set_title(f"{frame_id}: 2D auxiliary head, {st.title()};\nground truth dashed",
                     fontsize=9)  # fmt: skip
        save(fig, "boxes_2d")

    # BEV: boxes over the density
    v = cfg.model.voxel
    extent = (v.y[0], v.y[1], v.x[0], v.x[1])
    dens = _np(output["bev_density"][index]) if output.get("bev_density") is not None else None
    fig, ax = plt.subplots(figsize=(6, 6 * (v.x[1] - v.x[0]) / (v.y[1] - v.y[0])))
    if dens is not None:
        ax.imshow(np.log1p(np.maximum(dens, 0)).T, origin="lower", extent=extent, cmap="gray",
                  aspect="equal", interpolation="nearest")  # fmt: skip
    if gt_lidar is not None:
        _draw_boxes_bev(ax, gt_lidar, [GT_COLOUR] * len(gt_lidar), style="--")
    k = bev_style.keep
    _draw_boxes_bev(ax, bl[k], [bev_style.colour(i) for i in k])
    for i in k if many else []:
        x, y = bl[i, 0], bl[i, 1]
        ax.text(y, x + 0.5 * bl[i, 3] + 0.3, bev_style.label(i, bl_names[i]),
                color=bev_style.colour(i), fontsize=6, ha="center", va="bottom",
                clip_on=True)  # fmt: skip
    ax.set_xlim(v.y[1], v.y[0])
    ax.set_ylim(v.x[0], v.x[1])
    ax.set_xlabel("left (m)")
    ax.set_ylabel("forward (m)")
    _legend(ax, plt, gt_lidar is not None, loc="upper right")
    bev_style.colour_bar(fig, ax, fraction=0.04, pad=0.02)
    ax.set_title(f"bird's-eye view: {bev_style.title()};\nground truth dashed", fontsize=9)
    save(fig, "bev")

    # rendered depth
    if output.get("depth") is not None:
        depth = _np(output["depth"][index])[:in_h, :in_w]
        fig, ax = plt.subplots(figsize=wide)
        im = ax.imshow(depth, cmap="turbo", vmin=cfg.model.frustum.near,
                       vmax=cfg.model.frustum.far)  # fmt: skip
        fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01, label="depth (m)")
        ax.set_axis_off()
        ax.set_title("rendered depth")
        save(fig, "depth")

    # rendered RGB
    if output.get("rgb") is not None:
        rgb = _np(output["rgb"][index]).transpose(1, 2, 0)[:in_h, :in_w].clip(0, 1)
        fig, ax = plt.subplots(figsize=wide)
        ax.imshow(rgb)
        ax.set_axis_off()
        ax.set_title("rendered RGB")
        save(fig, "rgb")

    # density (paper Fig. 6 style)
    if dens is not None:
        fig, ax = plt.subplots(figsize=(6, 6 * (v.x[1] - v.x[0]) / (v.y[1] - v.y[0])))
        im = ax.imshow(np.log1p(np.maximum(dens, 0)).T, origin="lower", extent=extent,
                       cmap="magma", aspect="equal", interpolation="bilinear")  # fmt: skip
        fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02, label="log(1 + density summed over z)")
        ax.set_xlim(v.y[1], v.y[0])
        ax.set_xlabel("left (m)")
        ax.set_ylabel("forward (m)")
        ax.set_title("predicted density (bird's-eye view)")
        save(fig, "density")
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
