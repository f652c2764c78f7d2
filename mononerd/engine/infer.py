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

from mononerd.cli import reports_errors
from mononerd.config import Config
from mononerd.fileio import atomic_write, output_dir

__all__ = ["configure_parser", "infer_frames", "predict", "run_cli", "sample_from_files"]


def sample_from_files(image: str | Path, calib: str | Path, cfg: Config,
                      frame_id: Optional[str] = None) -> dict:  # fmt: skip
    """A :class:`KittiDataset`-like sample of one image file and its calib file."""
    from mononerd.data.kitti import build_sample, read_image
    from mononerd.data.kitti_format import read_calib
    from mononerd.engine.datasets import preprocess_config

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
    from mononerd.engine.datasets import to_device
    from mononerd.engine.model import check_input_size, input_minimum

    check_input_size(input_minimum(model), batch)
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
    from mononerd.data.kitti_output import kitti_lines
    from mononerd.engine.pictures import save_frame_pictures

    out_dir = output_dir(out_dir, None)
    done: dict[str, dict] = {}
    for sample in samples:
        batch = collate_kitti([sample])
        out = predict(model, batch, device)
        fid = sample["frame_id"]
        det = out["detections"][0]
        lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"], cfg.data.classes,
                            batch["camera"][0])
        txt = out_dir / f"{fid}.txt"
        atomic_write(txt, "".join(ln + "\n" for ln in lines), fsync=False)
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


@reports_errors("infer")
def run_cli(args: argparse.Namespace) -> int:
    from mononerd.engine.datasets import build_dataset
    from mononerd.engine.model import load_trained_model, resolve_device

    if (args.image is None) == (args.data is None):
        print("mononerd infer: error: give --image IMG --calib CALIB, or --data DIR [--ids ...]",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.image is not None and args.calib is None:
        print("mononerd infer: error: --image needs --calib", file=sys.stderr)
        return 2
    device = resolve_device(args.device)
    output_dir(args.out)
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
    for fid, info in done.items():
        print(f"{fid}: {info['detections']} detections -> {info['txt']}")
    print(f"pictures and detections in {args.out}")
    return 0
