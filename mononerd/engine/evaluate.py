"""Evaluation of a model on a split (``mononerd eval``).

:func:`evaluate_model` runs the model in eval mode over a split, writes one
KITTI-format detection file per frame (``OUT/data/<id>.txt``, the detections as
:func:`mononerd.data.kitti_output.kitti_lines`), scores them with the official KITTI protocol
(:func:`mononerd.eval.kitti.evaluate`) and measures ``depth_mae``: the mean
|rendered depth - LiDAR depth| (metres) over all pixels of the split that have a
LiDAR depth in the depth range (``model.frustum.near .. far``).

Files written in ``OUT``: ``data/<id>.txt``; ``metrics.json``: exactly the
``mononerd eval-kitti --json`` layout (``{"Car": {"3d": {"R40": {"easy": ..}}},
"Car@loose": ...}``); ``summary.json``: ``{"kitti": <that layout>, "depth_mae":
m, "frames": n, "split": ..., "checkpoint": ...}`` (``depth_mae`` is kept out of
``metrics.json`` so that file stays readable by everything that reads eval-kitti's).
On a split converted by ``mononerd convert-waymo`` the Waymo AP / APH are added
(:mod:`mononerd.engine.waymo_eval`): ``metrics.json`` is then ``mononerd eval-waymo
--json``'s layout and ``summary.json`` has it as ``"waymo"``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from mononerd.cli import reports_errors
from mononerd.config import Config, config_diff, config_to_dict, load_config
from mononerd.data.kitti import collate_kitti, frame_dir
from mononerd.data.kitti_format import parse_label_lines
from mononerd.data.kitti_output import kitti_detections
from mononerd.engine.datasets import build_dataset, prepare_data, to_device
from mononerd.engine.model import (
    check_input_size,
    default_device,
    input_minimum,
    load_trained_model,
    resolve_device,
)
from mononerd.engine.waymo_eval import format_waymo, waymo_result
from mononerd.eval.kitti import evaluate, format_results, load_annos
from mononerd.fileio import atomic_write, output_dir

__all__ = ["configure_parser", "default_device", "evaluate_checkpoint", "evaluate_model",
           "load_trained_model", "run_cli"]


def _write_json(path: Path, data: Any) -> None:
    atomic_write(path, json.dumps(data, indent=2) + "\n")


def evaluate_model(
    model: torch.nn.Module,
    cfg: Config,
    split: Optional[str] = None,
    out_dir: Optional[str | Path] = None,
    device: str | torch.device = "cpu",
    batch_size: Optional[int] = None,
    workers: int = 0,
    progress: bool = False,
    dataset=None,
    checkpoint: Optional[str] = None,
) -> dict:
    """Evaluate ``model`` on ``split`` (default ``cfg.data.val_split``).

    Returns ``{"kitti": eval-kitti layout (None without labels), "depth_mae": metres
    (None without LiDAR), "frames": n, "split": split, "seconds": s, "out_dir": ...}``.
    The RNG states and the model's train/eval mode are left as they were.
    """
    split = split or cfg.data.val_split
    ds = dataset if dataset is not None else build_dataset(cfg, split)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size or cfg.train.batch_size,
        shuffle=False,
        num_workers=workers,
        collate_fn=collate_kitti,
        generator=torch.Generator().manual_seed(0),
    )
    det_dir = None
    if out_dir is not None:
        out_dir = Path(out_dir)
        det_dir = output_dir(output_dir(out_dir, None) / "data", None)
    t0 = time.perf_counter()
    depth = _DepthError(cfg.model.frustum.near, cfg.model.frustum.far)
    bar = tqdm(loader, desc=f"eval {split}", unit="batch", disable=not progress, leave=False)
    ids, dt_annos, exact = _predict(model, bar, device, cfg.data.classes, det_dir, depth)
    result = {
        "kitti": _score(cfg, split, ids, dt_annos),
        "depth_mae": depth.mae,
        "frames": len(ids),
        "split": split,
        "seconds": time.perf_counter() - t0,
        "out_dir": str(out_dir) if out_dir is not None else None,
    }
    waymo = waymo_result(cfg, ids, dt_annos, out_dir, exact, split) if split != "test" else None
    if waymo is not None:
        result["waymo"] = waymo
    if out_dir is not None:
        _write_results(out_dir, result, checkpoint)
    return result


class _DepthError:
    """The mean |rendered - LiDAR depth| over the pixels with a LiDAR depth in (near, far)."""

    def __init__(self, near: float, far: float):
        self.near, self.far = near, far
        self.abs_sum, self.count = 0.0, 0

    def add(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        """``pred`` [B, H, W] (any device), ``gt`` [B, H', W'] on the CPU (the common
        top-left part is compared)."""
        pred = pred.detach().float().cpu()
        h, w = min(pred.shape[1], gt.shape[1]), min(pred.shape[2], gt.shape[2])
        pred, gt = pred[:, :h, :w], gt[:, :h, :w]
        mask = (gt > self.near) & (gt < self.far)
        self.abs_sum += float((pred[mask].double() - gt[mask].double()).abs().sum())
        self.count += int(mask.sum())

    @property
    def mae(self) -> Optional[float]:
        return self.abs_sum / self.count if self.count else None


def _predict(model: torch.nn.Module, batches, device, classes: Sequence[str],
             det_dir: Optional[Path], depth: _DepthError
             ) -> tuple[list[str], list[dict], list[dict]]:
    """The model's detections of each frame: ids, annotations (the parsed KITTI lines;
    label ``k`` is ``classes[k]``), written to ``det_dir/<id>.txt``, and the same
    detections unrounded (float64 camera boxes and scores,
    :func:`mononerd.data.kitti_output.kitti_detections`); the depth error accumulated.
    RNG states and the train/eval mode are restored."""
    ids: list[str] = []
    dt_annos: list[dict] = []
    exact: list[dict] = []
    was_training = model.training
    np_state, py_state = np.random.get_state(), random.getstate()
    devices = [torch.device(device).index or 0] if str(device).startswith("cuda") else []
    minimum = input_minimum(model)
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        model.eval()
        try:
            for batch in batches:
                check_input_size(minimum, batch)
                out = model(to_device(batch, device))
                for i, fid in enumerate(batch["frame_id"]):
                    det = out["detections"][i]
                    lines, unrounded = kitti_detections(det["boxes_lidar"], det["scores"],
                                                        det["labels"], classes,
                                                        batch["camera"][i])  # fmt: skip
                    ids.append(fid)
                    dt_annos.append(parse_label_lines(lines, f"<detections of {fid}>"))
                    exact.append(unrounded)
                    if det_dir is not None:
                        atomic_write(det_dir / f"{fid}.txt", "".join(ln + "\n" for ln in lines),
                                     fsync=False)  # fmt: skip
                if "depth" in batch and out.get("depth") is not None:
                    depth.add(out["depth"], batch["depth"])
        finally:
            model.train(was_training)
            np.random.set_state(np_state)
            random.setstate(py_state)
    return ids, dt_annos, exact


def _score(cfg: Config, split: str, ids: list[str], dt_annos: list[dict]) -> Optional[dict]:
    """The official KITTI APs of the detections against the split's labels (None for
    the test split or without labels)."""
    label_dir = frame_dir(cfg.data.root, split, "label_2")
    if not label_dir.is_dir() or not ids:
        return None
    return evaluate(load_annos(label_dir, ids), dt_annos, classes=cfg.data.classes)


def _write_results(out_dir: Path, result: dict, checkpoint: Optional[str]) -> None:
    """``metrics.json`` (with labels: the Waymo metrics where there are, else KITTI's)
    and ``summary.json``."""
    waymo = result.get("waymo")
    if result["kitti"] is not None or waymo is not None:
        _write_json(out_dir / "metrics.json", result["kitti"] if waymo is None else waymo)
    summary = {k: result[k] for k in ("kitti", "depth_mae", "frames", "split")}
    summary.update({"waymo": waymo} if waymo is not None else {})
    summary["checkpoint"] = checkpoint
    _write_json(out_dir / "summary.json", summary)


def evaluate_checkpoint(
    ckpt: str | Path,
    cfg: Optional[Config] = None,
    split: Optional[str] = None,
    out_dir: Optional[str | Path] = None,
    device: str | torch.device = "cpu",
    model_factory=None,
    workers: int = 0,
    progress: bool = False,
) -> dict:
    """:func:`evaluate_model` of the model in checkpoint ``ckpt`` (its stored config
    unless ``cfg``); the data is checked first (:func:`prepare_data`)."""
    device = resolve_device(device)
    model, cfg, state = load_trained_model(ckpt, cfg, device, model_factory)
    diff = [k for k in config_diff(config_to_dict(cfg), state.get("config", {}))
            if not k.startswith("train.") and k != "data.root"]  # fmt: skip
    if diff:
        print(f"eval: the config differs from the checkpoint's in {', '.join(diff)}",
              file=sys.stderr)  # fmt: skip
    split = split or cfg.data.val_split
    prepare_data(cfg, [split], progress=progress)
    return evaluate_model(model, cfg, split, out_dir, device, workers=workers,
                          progress=progress, checkpoint=str(ckpt))  # fmt: skip


# ---------------------------------------------------------------------------
# command line: mononerd eval
# ---------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="config file or shipped config name")
    parser.add_argument("--ckpt", required=True, help="checkpoint (e.g. RUN_DIR/last.pt)")
    parser.add_argument("--data", default=None, help="dataset folder (overrides data.root)")
    parser.add_argument("--split", default=None, help="split to evaluate (default: data.val_split)")
    parser.add_argument("--out", default=None,
                        help="output folder (default: next to the checkpoint, eval_<split>)")
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"))
    parser.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    parser.add_argument("--model", default=None, metavar="MODULE:NAME",
                        help="model factory (default: mononerd.models:MonoNeRD)")  # fmt: skip


@reports_errors("eval")
def run_cli(args: argparse.Namespace) -> int:
    overrides = {"data.root": args.data} if args.data else {}
    cfg = load_config(args.config, **overrides)
    split = args.split or cfg.data.val_split
    out = Path(args.out) if args.out else Path(args.ckpt).parent / f"eval_{split}"
    workers = cfg.train.workers if args.workers is None else args.workers
    res = evaluate_checkpoint(args.ckpt, cfg, split, out, args.device or default_device(),
                              args.model, workers=workers, progress=True)  # fmt: skip
    if res["kitti"] is not None:
        sys.stdout.write(format_results(res["kitti"]))
    if res.get("waymo") is not None:  # a converted Waymo split (mononerd.engine.waymo_eval)
        sys.stdout.write(format_waymo(res["waymo"]))
    if res["depth_mae"] is not None:
        print(f"depth MAE (rendered vs LiDAR, {res['frames']} frames): {res['depth_mae']:.3f} m")
    print(f"detections in {out / 'data'}, metrics in {out / 'metrics.json'}")
    return 0
