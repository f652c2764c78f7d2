"""Pictures of one frame's prediction (matplotlib, Agg backend; PNG files).

- ``<id>_boxes.png``: the predicted 3D boxes (projected corners, a colour per
  class) on the input image, ground truth dashed when the frame has labels;
- ``<id>_bev.png``: bird's-eye view of the boxes over the predicted density;
- ``<id>_depth.png``: the rendered depth map (colour-mapped, with a colour bar);
- ``<id>_rgb.png``: the rendered RGB;
- ``<id>_density.png``: the predicted density summed over height (``bev_density``,
  the paper's Fig. 6 view), log-scaled, with a colour bar.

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

__all__ = ["CLASS_COLOURS", "loss_curve", "save_frame_pictures"]

CLASS_COLOURS = {"Car": "#ff3b30", "Van": "#ff9500", "Pedestrian": "#34c759",
                 "Person_sitting": "#30d158", "Cyclist": "#0a84ff", "Truck": "#bf5af2"}  # fmt: skip


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _colour(name: str) -> str:
    return CLASS_COLOURS.get(name, "#ffd60a")


def _np(x) -> np.ndarray:
    try:
        import torch

        if isinstance(x, torch.Tensor):
            return x.detach().float().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(x)


def _draw_boxes_cam(ax, boxes: np.ndarray, names, P: np.ndarray, style: str = "-") -> None:
    if len(boxes) == 0:
        return
    corners = box_corners_cam(boxes)  # [N, 8, 3]
    for k in range(len(boxes)):
        if np.any(corners[k, :, 2] <= 0.1):
            continue
        uv, _ = project_points(P, corners[k])
        for a, b in BOX_EDGES:
            ax.plot([uv[a, 0], uv[b, 0]], [uv[a, 1], uv[b, 1]], style, color=_colour(names[k]),
                    linewidth=1.2)  # fmt: skip


def _draw_boxes_bev(ax, boxes_lidar: np.ndarray, names, style: str = "-") -> None:
    if len(boxes_lidar) == 0:
        return
    corners = box_corners_lidar(boxes_lidar)[:, :4, :2]  # [N, 4, (x, y)]
    for k in range(len(boxes_lidar)):
        c = np.vstack([corners[k], corners[k][:1]])
        ax.plot(c[:, 1], c[:, 0], style, color=_colour(names[k]), linewidth=1.2)
        front = corners[k][[0, 3]].mean(0)  # the +length face
        centre = corners[k].mean(0)
        ax.plot([centre[1], front[1]], [centre[0], front[0]], style, color=_colour(names[k]),
                linewidth=1.0)  # fmt: skip


def save_frame_pictures(
    out_dir: str | Path,
    frame_id: str,
    sample: dict[str, Any],
    output: dict[str, Any],
    cfg,
    index: int = 0,
    dpi: int = 110,
) -> dict[str, str]:
    """Write the pictures of batch item ``index`` (``sample`` = the batch given to the
    model, ``output`` = its eval-mode output): ``boxes``, ``bev``, ``depth``, ``rgb``,
    ``density``, and ``boxes_2d`` when the 2D auxiliary head is on; returns
    ``{kind: path}``."""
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
    bl = _np(det["boxes_lidar"]).reshape(-1, 7).astype(np.float64)
    bl_names = [classes[int(c)] if 0 <= int(c) < len(classes) else "?"
                for c in _np(det["labels"]).reshape(-1)]  # fmt: skip
    gt_cam = gt_lidar = None
    gt_names: list[str] = []
    if "num_gt" in sample:
        n = int(sample["num_gt"][index])
        gt_cam = _np(sample["gt_boxes_cam"][index])[:n].astype(np.float64)
        gt_lidar = _np(sample["gt_boxes_lidar"][index])[:n].astype(np.float64)
        gt_names = list(sample["gt_names"][index])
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
        _draw_boxes_cam(ax, gt_cam, gt_names, P2, style="--")
    _draw_boxes_cam(ax, boxes_cam, names, P2)
    ax.set_xlim(0, in_w - 1)
    ax.set_ylim(in_h - 1, 0)
    ax.set_axis_off()
    ax.set_title(f"{frame_id}: {len(names)} detections (solid), ground truth dashed")
    save(fig, "boxes")

    # 2D detections of the auxiliary head (when it is on)
    if output.get("detections_2d") is not None:
        d2 = output["detections_2d"][index]
        fig, ax = plt.subplots(figsize=wide)
        ax.imshow(image)
        if "gt_boxes_2d" in sample and "num_gt" in sample:
            n = int(sample["num_gt"][index])
            for x1, y1, x2, y2 in _np(sample["gt_boxes_2d"][index])[:n]:
                ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False,
                                           ls="--", lw=1.0, ec="white"))
        for (x1, y1, x2, y2), score, label in zip(_np(d2["boxes"]).reshape(-1, 4),
                                                  _np(d2["scores"]).reshape(-1),
                                                  _np(d2["labels"]).reshape(-1)):
            name = classes[int(label)] if 0 <= int(label) < len(classes) else "?"
            ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.2,
                                       ec=_colour(name)))
            ax.text(x1, y1, f"{score:.2f}", color=_colour(name), fontsize=6, va="bottom")
        ax.set_xlim(0, in_w - 1)
        ax.set_ylim(in_h - 1, 0)
        ax.set_axis_off()
        ax.set_title(f"{frame_id}: 2D auxiliary head, {len(_np(d2['scores']).reshape(-1))} "
                     f"detections (solid), ground truth dashed")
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
        _draw_boxes_bev(ax, gt_lidar, gt_names, style="--")
    _draw_boxes_bev(ax, bl, bl_names)
    ax.set_xlim(v.y[1], v.y[0])
    ax.set_ylim(v.x[0], v.x[1])
    ax.set_xlabel("left (m)")
    ax.set_ylabel("forward (m)")
    ax.set_title("bird's-eye view: detections (solid), ground truth (dashed)")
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
