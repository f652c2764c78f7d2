"""``mononerd demo``: data -> untrained eval -> training -> eval -> a report folder.

With no arguments, on a fresh machine: generates the embedded synthetic dataset
(``configs/synthetic.yaml``'s ``data.synthetic``) if absent, evaluates the
untrained model on synthetic val, trains the ``synthetic`` config, evaluates it,
and writes ``mononerd-demo/`` (``--out``):

- ``metrics.json``: ``{"trained": <eval-kitti layout>, "untrained": <same>,
  "depth_mae": {"untrained": m, "trained": m} (metres, rendered depth vs LiDAR on
  val), "train_seconds": s, "steps": n, "config": ..., "device": ..., "quick": ...}``;
- ``loss.png`` (loss curve), ``ap_table.txt`` (the official AP tables),
  ``pictures/`` (:mod:`mononerd.engine.pictures` for a few val frames and their
  KITTI files), ``index.html`` (one static page showing all of it, relative paths);
- ``run/`` (the training run: checkpoints, ``log.jsonl``), ``untrained/`` and
  ``run/eval/`` (detection files and metrics of both evaluations).

``--quick`` applies :data:`QUICK_OVERRIDES` (fewer frames and steps) and uses a
separate data folder (``<data.root>-quick``) so the full dataset is not replaced.
"""

from __future__ import annotations

import argparse
import html
import json
import time
from pathlib import Path
from typing import Any, Optional

from mononerd.cli import reports_errors
from mononerd.config import Config, load_config
from mononerd.engine.datasets import build_dataset, prepare_data
from mononerd.engine.evaluate import evaluate_model
from mononerd.engine.infer import infer_frames
from mononerd.engine.model import build_model, load_trained_model, resolve_device
from mononerd.engine.pictures import loss_curve
from mononerd.engine.trainer import train
from mononerd.eval.kitti import format_results
from mononerd.fileio import atomic_write, output_dir

__all__ = ["QUICK_OVERRIDES", "configure_parser", "run_demo", "run_cli"]

# The quick demo (``mononerd demo --quick``): config overrides (dotted keys) on top of
# the config: 16 half-size frames, 2 epochs (12 steps): a smoke test of the whole
# pipeline with the real model.
# Keys under data.synthetic are dropped for configs without a synthetic dataset.
QUICK_OVERRIDES: dict[str, Any] = {
    "data.synthetic.frames": 16,
    "data.synthetic.val_fraction": 0.25,
    "data.synthetic.size": [188, 621],  # half KITTI size, read at twice the scale:
    "data.scale": 0.5,  # the same 96 x 320 input as the synthetic config, 4x faster to make
    "train.epochs": 2,
    "train.eval_every": 0,
    "train.checkpoint_every": 0,
}
QUICK_PICTURES = 2  # val frames drawn in the quick report (the full one draws PICTURES)
PICTURES = 4


def demo_config(config: str = "synthetic", quick: bool = False, data: Optional[str] = None,
                epochs: Optional[int] = None, seed: Optional[int] = None,
                overrides: Optional[dict] = None) -> Config:  # fmt: skip
    """The demo's config: ``config`` + the quick overrides + the command-line flags."""
    base = load_config(config)
    over: dict[str, Any] = {}
    if quick:
        over.update({k: v for k, v in QUICK_OVERRIDES.items()
                     if base.data.synthetic is not None or not k.startswith("data.synthetic.")})
        if data is None:
            over["data.root"] = str(Path(base.data.root)) + "-quick"
    if data is not None:
        over["data.root"] = data
    if epochs is not None:
        over["train.epochs"] = epochs
    if seed is not None:
        over["train.seed"] = seed
    over.update(overrides or {})
    return load_config(config, **over) if over else base


def _rel(path: str | Path, root: Path) -> str:
    return Path(path).resolve().relative_to(root.resolve()).as_posix()


def _headline(kitti: Optional[dict]) -> dict[str, dict[str, float]]:
    """{class (overlaps): {"bev": moderate AP_R40, "3d": ...}}, the strict and the loose
    overlap block of every class (Car: IoU 0.7 and 0.5)."""
    out = {}
    for cls, table in (kitti or {}).items():
        name = f"{cls[:-6]} (loose overlaps)" if cls.endswith("@loose") else f"{cls} (strict)"
        out[name] = {m: table[m]["R40"]["moderate"] for m in ("bbox", "bev", "3d")}
    return out


def _fmt(v: Optional[float], unit: str = "") -> str:
    return "n/a" if v is None else f"{v:.2f}{unit}"


def write_index(out: Path, metrics: dict, pictures: dict[str, dict], has_loss: bool) -> Path:
    """``index.html``: the numbers, the loss curve, the AP table and the pictures."""
    e = html.escape
    tr, un = _headline(metrics.get("trained")), _headline(metrics.get("untrained"))
    rows = []
    for cls in tr or un:
        for m in ("bev", "3d", "bbox"):
            rows.append(f"<tr><td>{e(cls)}</td><td>{m}</td>"
                        f"<td>{_fmt(un.get(cls, {}).get(m))}</td>"
                        f"<td><b>{_fmt(tr.get(cls, {}).get(m))}</b></td></tr>")  # fmt: skip
    dm = metrics.get("depth_mae", {})
    rows.append(f"<tr><td colspan=2>depth MAE (m, rendered vs LiDAR)</td>"
                f"<td>{_fmt(dm.get('untrained'))}</td><td><b>{_fmt(dm.get('trained'))}</b></td>"
                f"</tr>")  # fmt: skip
    pics = []
    for fid, info in pictures.items():
        imgs = "".join(
            f'<figure><img src="{e(_rel(p, out))}" alt="{e(kind)}"><figcaption>{e(kind)}'
            f"</figcaption></figure>"
            for kind, p in info["pictures"].items()
        )
        pics.append(f'<h3>frame {e(fid)} ({info["detections"]} detections, '
                    f'<a href="{e(_rel(info["txt"], out))}">KITTI file</a>)</h3>'
                    f'<div class="row">{imgs}</div>')  # fmt: skip
    table = (out / "ap_table.txt").read_text() if (out / "ap_table.txt").is_file() else ""
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>MonoNeRD demo</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1400px; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 4px 10px; }}
.row {{ display: flex; flex-wrap: wrap; gap: 8px; align-items: flex-start; }}
figure {{ margin: 0; }} figure img {{ max-height: 320px; max-width: 100%; }}
figcaption {{ font-size: 12px; color: #555; }}
pre {{ background: #f6f6f6; padding: 8px; font-size: 12px; }}
</style></head><body>
<h1>MonoNeRD demo: {e(str(metrics.get("config")))}</h1>
<p>{metrics.get("steps")} training steps in {metrics.get("train_seconds", 0):.1f} s on
{e(str(metrics.get("device")))}; validation: {metrics.get("val_frames")} frames.
Files: <a href="metrics.json">metrics.json</a>, <a href="ap_table.txt">ap_table.txt</a>,
<a href="run/log.jsonl">run/log.jsonl</a>.</p>
<h2>Moderate AP<sub>R40</sub> and depth error</h2>
<p>BEV / 3D IoU of the strict overlaps: 0.7 for Car (0.5 for Pedestrian and Cyclist); of
the loose overlaps: 0.5 (0.25). The 2D bbox overlap is 0.7 (0.5) in both.</p>
<table><tr><th>class</th><th>metric</th><th>untrained</th><th>trained</th></tr>
{"".join(rows)}</table>
<h2>Training loss</h2>
{'<img src="loss.png" alt="loss curve">' if has_loss else "<p>(no steps logged)</p>"}
<h2>Predictions on val frames</h2>
{"".join(pics) or "<p>(none)</p>"}
<h2>Official AP table (trained)</h2>
<pre>{e(table)}</pre>
</body></html>
"""
    path = out / "index.html"
    path.write_text(page)
    return path


def run_demo(
    out: str | Path = "mononerd-demo",
    quick: bool = False,
    config: str = "synthetic",
    data: Optional[str] = None,
    device: Optional[str] = None,
    epochs: Optional[int] = None,
    max_steps: Optional[int] = None,
    seed: Optional[int] = None,
    workers: Optional[int] = None,
    model_factory=None,
    progress: bool = True,
    overrides: Optional[dict] = None,
) -> dict:
    """The whole demo (see the module docs); returns the content of ``metrics.json``
    plus ``"report"`` (the path of ``index.html``)."""
    t_start = time.perf_counter()
    out = output_dir(out)
    cfg = demo_config(config, quick, data, epochs, seed, overrides)
    device = str(resolve_device(device))
    workers = cfg.train.workers if workers is None else workers
    say = print if progress else (lambda *a, **k: None)
    say(f"[demo] config {cfg.name} ({cfg.source}), data {cfg.data.root}, device {device}")
    prepare_data(cfg, [cfg.data.train_split, cfg.data.val_split], progress=progress)

    say("[demo] evaluating the untrained model on val")
    model = build_model(cfg, model_factory, cfg.train.seed).to(device)
    untrained = evaluate_model(model, cfg, cfg.data.val_split, out / "untrained", device,
                               workers=workers, progress=progress)  # fmt: skip
    del model

    say("[demo] training")
    res = train(cfg, out / "run", max_steps=max_steps, device=device, workers=workers,
                model_factory=model_factory, progress=progress, evaluate=True,
                overwrite=True)  # fmt: skip

    say("[demo] pictures")
    pictures = _pictures(cfg, out, device, model_factory, QUICK_PICTURES if quick else PICTURES)
    has_loss = loss_curve(out / "run" / "log.jsonl", out / "loss.png",
                          f"training loss ({cfg.name})")  # fmt: skip

    metrics = _metrics(cfg, res, untrained, device, quick)
    index = _write_report(out, metrics, res["eval"], untrained, pictures, has_loss)
    metrics["total_seconds"] = time.perf_counter() - t_start
    say(f"[demo] done in {metrics['total_seconds']:.0f} s; report: {index.resolve()}")
    return {**metrics, "report": str(index)}


def _pictures(cfg: Config, out: Path, device: str, model_factory, count: int) -> dict:
    """The pictures and KITTI files of the first ``count`` val frames, by the trained model."""
    model, _, _ = load_trained_model(out / "run" / "last.pt", cfg, device, model_factory)
    val = build_dataset(cfg, cfg.data.val_split)
    k = min(len(val), count)
    return infer_frames(model, cfg, [val[i] for i in range(k)], out / "pictures", device)


def _metrics(cfg: Config, res: dict, untrained: dict, device: str, quick: bool) -> dict:
    """The content of ``metrics.json`` (see the module docs)."""
    trained = res["eval"]
    return {
        "trained": trained["kitti"],
        "untrained": untrained["kitti"],
        "depth_mae": {"untrained": untrained["depth_mae"], "trained": trained["depth_mae"]},
        "train_seconds": res["seconds"],
        "steps": res["step"],
        "epochs": res["epoch"],
        "config": cfg.name,
        "config_source": cfg.source,
        "data": str(cfg.data.root),
        "val_frames": trained["frames"],
        "device": str(device),
        "quick": quick,
    }


def _write_report(out: Path, metrics: dict, trained: dict, untrained: dict, pictures: dict,
                  has_loss: bool) -> Path:  # fmt: skip
    """``ap_table.txt``, ``metrics.json`` and ``index.html``; returns the latter."""
    tables = ["# trained\n", format_results(trained["kitti"]) if trained["kitti"] else "",
              "\n# untrained\n", format_results(untrained["kitti"]) if untrained["kitti"] else ""]
    atomic_write(out / "ap_table.txt", "".join(tables))
    atomic_write(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return write_index(out, metrics, pictures, has_loss)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="mononerd-demo", help="report folder (%(default)s)")
    parser.add_argument("--quick", action="store_true",
                        help="the same pipeline on 16 small frames for 12 steps (seconds)")
    parser.add_argument("--config", default="synthetic", help="config (%(default)s)")
    parser.add_argument("--data", default=None, help="dataset folder (overrides data.root)")
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"))
    parser.add_argument("--epochs", type=int, default=None, help="overrides train.epochs")
    parser.add_argument("--max-steps", type=int, default=None, help="stop at this global step")
    parser.add_argument("--seed", type=int, default=None, help="overrides train.seed")
    parser.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    parser.add_argument("--model", default=None, metavar="MODULE:NAME",
                        help="model factory (default: mononerd.models:MonoNeRD)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")  # fmt: skip


@reports_errors("demo")
def run_cli(args: argparse.Namespace) -> int:
    run_demo(args.out, args.quick, args.config, args.data, args.device, args.epochs,
             args.max_steps, args.seed, args.workers, args.model, not args.quiet)  # fmt: skip
    return 0
