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
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from mononerd.config import Config, config_from_dict, load_config

__all__ = ["configure_parser", "evaluate_checkpoint", "evaluate_model", "run_cli"]


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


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
    from tqdm import tqdm

    from mononerd.data.kitti import collate_kitti, frame_dir
    from mononerd.data.kitti_format import parse_label_lines
    from mononerd.data.kitti_output import kitti_lines
    from mononerd.engine.datasets import build_dataset, to_device
    from mononerd.eval.kitti import evaluate, load_annos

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
        det_dir = out_dir / "data"
        det_dir.mkdir(parents=True, exist_ok=True)
    near, far = cfg.model.frustum.near, cfg.model.frustum.far
    ids: list[str] = []
    dt_annos: list[dict] = []
    abs_sum, count = 0.0, 0
    was_training = model.training
    np_state, py_state = np.random.get_state(), random.getstate()
    t0 = time.perf_counter()
    devices = [torch.device(device).index or 0] if str(device).startswith("cuda") else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        model.eval()
        try:
            for batch in tqdm(loader, desc=f"eval {split}", unit="batch", disable=not progress,
                              leave=False):  # fmt: skip
                out = model(to_device(batch, device))
                for i, fid in enumerate(batch["frame_id"]):
                    det = out["detections"][i]
                    lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"],
                                        cfg.data.classes, batch["camera"][i])
                    ids.append(fid)
                    dt_annos.append(parse_label_lines(lines, f"<detections of {fid}>"))
                    if det_dir is not None:
                        (det_dir / f"{fid}.txt").write_text("".join(ln + "\n" for ln in lines))
                if "depth" in batch and out.get("depth") is not None:
                    pred = out["depth"].detach().float().cpu()
                    gt = batch["depth"]
                    h, w = min(pred.shape[1], gt.shape[1]), min(pred.shape[2], gt.shape[2])
                    pred, gt = pred[:, :h, :w], gt[:, :h, :w]
                    mask = (gt > near) & (gt < far)
                    abs_sum += float((pred[mask].double() - gt[mask].double()).abs().sum())
                    count += int(mask.sum())
        finally:
            model.train(was_training)
            np.random.set_state(np_state)
            random.setstate(py_state)
    kitti = None
    label_dir = frame_dir(cfg.data.root, split, "label_2")
    if label_dir.is_dir() and ids:
        gt_annos = load_annos(label_dir, ids)
        kitti = evaluate(gt_annos, dt_annos, classes=cfg.data.classes)
    result = {
        "kitti": kitti,
        "depth_mae": abs_sum / count if count else None,
        "frames": len(ids),
        "split": split,
        "seconds": time.perf_counter() - t0,
        "out_dir": str(out_dir) if out_dir is not None else None,
    }
    if out_dir is not None:
        if kitti is not None:
            _write_json(out_dir / "metrics.json", kitti)
        summary = {k: result[k] for k in ("kitti", "depth_mae", "frames", "split")}
        summary["checkpoint"] = checkpoint
        _write_json(out_dir / "summary.json", summary)
    return result


def load_trained_model(
    ckpt: str | Path,
    cfg: Optional[Config] = None,
    device: str | torch.device = "cpu",
    model_factory=None,
) -> tuple[torch.nn.Module, Config, dict]:
    """(model with the checkpoint's weights on ``device``, config, checkpoint). The
    config is ``cfg`` if given, else the one stored in the checkpoint."""
    from mononerd.engine.checkpoint import load_checkpoint
    from mononerd.engine.model import build_model

    state = load_checkpoint(ckpt)
    if cfg is None:
        cfg = config_from_dict(state["config"], str(ckpt))
    model = build_model(cfg, model_factory)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise ValueError(f"{ckpt}: the weights do not fit the model of the config: {exc}") from None
    return model.to(device), cfg, state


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
    from mononerd.engine.datasets import prepare_data

    model, cfg, state = load_trained_model(ckpt, cfg, device, model_factory)
    from mononerd.config import config_to_dict
    from mononerd.engine.trainer import _diff_keys

    diff = [k for k in _diff_keys(config_to_dict(cfg), state.get("config", {}))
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
def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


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


def run_cli(args: argparse.Namespace) -> int:
    from mononerd.data.kitti_format import KittiFormatError
    from mononerd.engine.checkpoint import CheckpointError
    from mononerd.eval.kitti import format_results

    try:
        overrides = {"data.root": args.data} if args.data else {}
        cfg = load_config(args.config, **overrides)
        split = args.split or cfg.data.val_split
        out = Path(args.out) if args.out else Path(args.ckpt).parent / f"eval_{split}"
        workers = cfg.train.workers if args.workers is None else args.workers
        res = evaluate_checkpoint(args.ckpt, cfg, split, out, args.device or default_device(),
                                  args.model, workers=workers, progress=True)  # fmt: skip
    except (KittiFormatError, CheckpointError, FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mononerd eval: error: {exc}", file=sys.stderr)
        return 1
    if res["kitti"] is not None:
        sys.stdout.write(format_results(res["kitti"]))
    if res["depth_mae"] is not None:
        print(f"depth MAE (rendered vs LiDAR, {res['frames']} frames): {res['depth_mae']:.3f} m")
    print(f"detections in {out / 'data'}, metrics in {out / 'metrics.json'}")
    return 0
