"""Inference on single images or dataset frames (``mononerd infer``).

For each frame: ``OUT/<id>.txt`` with the detections as KITTI label lines
(with scores, in the original image's camera frame) and the pictures of
:mod:`mononerd.engine.pictures`. A single image + its KITTI calib file becomes a
dataset-like sample through the dataset's own preprocessing
(:func:`mononerd.data.kitti.build_sample`); no LiDAR or labels are needed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

import torch

from mononerd.config import Config

__all__ = ["configure_parser", "infer_frames", "predict", "run_cli", "sample_from_files"]


def sample_from_files(image: str | Path, calib: str | Path, cfg: Config,
                      frame_id: Optional[str] = None) -> dict:  # fmt: skip
    """A :class:`KittiDataset`-like sample of one image file and its calib file."""
    from mononerd.data.kitti import build_sample, read_image
    from mononerd.data.kitti_format import read_calib
    from mononerd.engine.data import preprocess_config

    return build_sample(
        frame_id or Path(image).stem,
        read_image(image),
        read_calib(calib),
        preprocess=preprocess_config(cfg),
        classes=cfg.data.classes,
        paths={"image_2": Path(image), "calib": Path(calib)},
    )


def predict(model: torch.nn.Module, batch: dict, device="cpu") -> dict:
    """The model's eval-mode output on a collated batch (RNG states untouched)."""
    from mononerd.engine.data import to_device

    was = model.training
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        model.eval()
        try:
            return model(to_device(batch, device))
        finally:
            model.train(was)


def infer_frames(
    model: torch.nn.Module,
    cfg: Config,
    samples: Sequence[dict],
    out_dir: str | Path,
    device="cpu",
    pictures: bool = True,
    min_score: Optional[float] = None,
) -> dict[str, dict]:
    """Run ``model`` on each sample, write ``OUT/<id>.txt`` (every detection) and the
    pictures (detections with score >= ``min_score``, default
    :data:`mononerd.engine.pictures.DRAW_SCORE`); returns ``{frame_id: {"txt": path,
    "pictures": {kind: path}, "detections": n}}``."""
    from mononerd.data.kitti import collate_kitti
    from mononerd.engine.pictures import save_frame_pictures

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    done: dict[str, dict] = {}
    for sample in samples:
        batch = collate_kitti([sample])
        out = predict(model, batch, device)
        fid = sample["frame_id"]
        lines = [str(ln) for ln in out["detections"][0]["kitti_lines"]]
        txt = out_dir / f"{fid}.txt"
        txt.write_text("".join(ln + "\n" for ln in lines))
        pics = (save_frame_pictures(out_dir, fid, batch, out, cfg, min_score=min_score)
                if pictures else {})  # fmt: skip
        done[fid] = {"txt": str(txt), "pictures": pics, "detections": len(lines)}
    return done


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", required=True, help="checkpoint (its config is used)")
    parser.add_argument("--image", default=None, help="an image (with --calib)")
    parser.add_argument("--calib", default=None, help="the image's KITTI calib file")
    parser.add_argument("--data", default=None, help="a KITTI-format folder (with --ids)")
    parser.add_argument("--ids", nargs="+", default=None,
                        help="frame ids of --data (default: the first 4 of --split)")
    parser.add_argument("--split", default=None, help="split of --data (default: data.val_split)")
    parser.add_argument("--out", default="mononerd-infer", help="output folder (%(default)s)")
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"))
    parser.add_argument("--no-pictures", action="store_true", help="only the KITTI files")
    parser.add_argument("--min-score", type=float, default=None,
                        help="lowest score drawn in the pictures (default 0.3; the KITTI "
                             "files keep every detection)")  # fmt: skip
    parser.add_argument("--model", default=None, metavar="MODULE:NAME",
                        help="model factory (default: mononerd.models:MonoNeRD)")  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    from mononerd.data.kitti_format import KittiFormatError
    from mononerd.engine.checkpoint import CheckpointError
    from mononerd.engine.data import build_dataset
    from mononerd.engine.evaluate import default_device, load_trained_model

    if (args.image is None) == (args.data is None):
        print("mononerd infer: error: give --image IMG --calib CALIB, or --data DIR [--ids ...]",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.image is not None and args.calib is None:
        print("mononerd infer: error: --image needs --calib", file=sys.stderr)
        return 2
    device = args.device or default_device()
    try:
        model, cfg, _ = load_trained_model(args.ckpt, None, device, args.model)
        if args.image is not None:
            samples = [sample_from_files(args.image, args.calib, cfg)]
        else:
            cfg.data.root = args.data
            split = args.split or cfg.data.val_split
            ds = build_dataset(cfg, split, ids=args.ids)
            if args.ids is None:
                ds.frames = ds.frames[:4]
            samples = [ds[i] for i in range(len(ds))]
        done = infer_frames(model, cfg, samples, args.out, device, not args.no_pictures,
                            args.min_score)  # fmt: skip
    except (KittiFormatError, CheckpointError, FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mononerd infer: error: {exc}", file=sys.stderr)
        return 1
    for fid, info in done.items():
        print(f"{fid}: {info['detections']} detections -> {info['txt']}")
    print(f"pictures and detections in {args.out}")
    return 0
