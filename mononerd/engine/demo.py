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

``--recipe full`` runs the paper's whole recipe on the same data (:data:`FULL_RECIPE`):
it trains the built-in LiDAR teacher (``synthetic_teacher``) into ``teacher/``, then
two students for the same number of steps: ``run/`` without the teacher and
``run_full/`` with the feature imitation of that teacher and the 2D auxiliary head
(the authors' loss weights, 1.0 each). The report shows the untrained model, both
students and the teacher side by side; ``metrics.json`` adds ``"recipe": "full"``,
``"full": {"trained", "depth_mae", "train_seconds", "steps"}`` (the student with the
teacher) and ``"teacher": {"trained", "train_seconds", "steps"}``; ``pictures_full/``
and ``loss_full.png`` are the second student's.
"""

from __future__ import annotations

import argparse
import contextlib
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
from mononerd.engine.model import (
    build_model,
    checkpoint_teacher,
    load_trained_model,
    resolve_device,
)
from mononerd.engine.pictures import loss_curve
from mononerd.engine.trainer import train
from mononerd.eval.kitti import format_results
from mononerd.fileio import atomic_write, output_dir

__all__ = ["FULL_RECIPE", "QUICK_OVERRIDES", "RECIPES", "configure_parser", "run_demo",
           "run_cli"]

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

RECIPES = ("plain", "full")
# ``demo --recipe full``: the teacher's config, the schedules (dotted-key overrides; the
# epochs and LR decays make the three trainings fit the demo's time on 2 CPU cores,
# measured in the README) and the second student's switches (the authors' weights).
# ``--epochs`` replaces the epochs of all three (the decays then scale with it) and
# ``--quick`` the schedules (QUICK_OVERRIDES).
FULL_RECIPE: dict[str, Any] = {
    "teacher": "synthetic_teacher",
    "teacher_schedule": {"train.epochs": 12, "train.decay_epochs": [10]},
    "student_schedule": {"train.epochs": 15, "train.decay_epochs": [12]},
    "student_full": {"model.loss.imitation": 1.0, "model.loss.aux_2d": 1.0},
}


def demo_config(config: str = "synthetic", quick: bool = False, data: Optional[str] = None,
                epochs: Optional[int] = None, seed: Optional[int] = None,
                overrides: Optional[dict] = None,
                schedule: Optional[dict] = None) -> Config:  # fmt: skip
    """The demo's config: ``config`` + ``schedule`` (unless ``quick``) + the quick
    overrides + the command-line flags + ``overrides``. With ``epochs`` and a schedule,
    the schedule's decay epochs scale by ``epochs / schedule epochs``."""
    base = load_config(config)
    over: dict[str, Any] = {}
    if schedule and not quick:
        over.update(schedule)
        if epochs is not None and "train.decay_epochs" in schedule:
            ratio = epochs / schedule["train.epochs"]
            over["train.decay_epochs"] = [max(1, round(e * ratio))
                                          for e in schedule["train.decay_epochs"]]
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
        out[name] = {m: table[m]["R40"]["moderate"] for m in ("bbox", "bev", "3d", "aos")
                     if m in table}
    return out


def _fmt(v: Optional[float], unit: str = "") -> str:
    return "n/a" if v is None else f"{v:.2f}{unit}"


def _columns(metrics: dict) -> list[tuple[str, dict, Optional[float]]]:
    """The report's columns: (title, headline AP, depth MAE) of the untrained model, the
    student(s) and, in the full recipe, the teacher."""
    dm = metrics.get("depth_mae", {})
    full = metrics.get("full")
    cols = [("untrained", _headline(metrics.get("untrained")), dm.get("untrained")),
            ("trained" if not full else "student", _headline(metrics.get("trained")),
             dm.get("trained"))]  # fmt: skip
    if full:
        cols.append(("student + imitation + 2D head", _headline(full.get("trained")),
                     full.get("depth_mae")))  # fmt: skip
        cols.append(("LiDAR teacher", _headline(metrics["teacher"].get("trained")), None))
    return cols


def _picture_rows(pictures: dict[str, dict], out: Path, title: str) -> list[str]:
    e = html.escape
    rows = []
    for fid, info in pictures.items():
        imgs = "".join(
            f'<figure><img src="{e(_rel(p, out))}" alt="{e(kind)}"><figcaption>{e(kind)}'
            f"</figcaption></figure>"
            for kind, p in info["pictures"].items()
        )
        rows.append(f'<h3>frame {e(fid)}{e(title)} ({info["detections"]} detections, '
                    f'<a href="{e(_rel(info["txt"], out))}">KITTI file</a>)</h3>'
                    f'<div class="row">{imgs}</div>')  # fmt: skip
    return rows


def write_index(out: Path, metrics: dict, pictures: dict[str, dict[str, dict]],
                losses: dict[str, bool]) -> Path:  # fmt: skip
    """``index.html``: the numbers, the loss curve(s), the AP table and the pictures.
    ``pictures`` / ``losses``: by file suffix, ``""`` for the (first) student and
    ``"_full"`` for the full recipe's second one."""
    e = html.escape
    cols = _columns(metrics)
    head = "".join(f"<th>{e(t)}</th>" for t, _, _ in cols)
    rows = []
    for cls in cols[1][1] or cols[0][1]:
        for m in ("bev", "3d", "bbox", "aos"):
            cells = [_fmt(ap.get(cls, {}).get(m)) for _, ap, _ in cols]
            cells[1:] = [f"<b>{c}</b>" for c in cells[1:]]
            rows.append(f"<tr><td>{e(cls)}</td><td>{m}</td>"
                        + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    rows.append("<tr><td colspan=2>depth MAE (m, rendered vs LiDAR)</td>"
                + "".join(f"<td>{_fmt(d)}</td>" for _, _, d in cols) + "</tr>")
    titles = {"": "", "_full": " (student + imitation + 2D head)"}
    pics = [r for key, p in pictures.items() for r in _picture_rows(p, out, titles[key])]
    curves = "".join(f'<img src="loss{key}.png" alt="loss curve{e(titles[key])}">'
                     for key, ok in losses.items() if ok)  # fmt: skip
    table = (out / "ap_table.txt").read_text() if (out / "ap_table.txt").is_file() else ""
    full = metrics.get("full")
    recipe = ""
    if full:
        recipe = (f"<p>The full recipe: the LiDAR teacher trained {metrics['teacher']['steps']}"
                  f" steps in {metrics['teacher']['train_seconds']:.1f} s; the student with "
                  f"its imitation and the 2D head {full['steps']} steps in "
                  f"{full['train_seconds']:.1f} s (<a href=\"run_full/log.jsonl\">"
                  f"run_full/log.jsonl</a>).</p>")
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
{recipe}
<h2>Moderate AP<sub>R40</sub> and depth error</h2>
<p>BEV / 3D IoU of the strict overlaps: 0.7 for Car (0.5 for Pedestrian and Cyclist); of
the loose overlaps: 0.5 (0.25). The 2D bbox overlap is 0.7 (0.5) in both; AOS is the 2D
AP weighted by (1 + cos(heading error)) / 2 at that overlap.</p>
<table><tr><th>class</th><th>metric</th>{head}</tr>
{"".join(rows)}</table>
<h2>Training loss</h2>
{curves or "<p>(no steps logged)</p>"}
<h2>Predictions on val frames</h2>
{"".join(pics) or "<p>(none)</p>"}
<h2>Official AP tables</h2>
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
    recipe: str = "plain",
) -> dict:
    """The whole demo (see the module docs); returns the content of ``metrics.json``
    plus ``"report"`` (the path of ``index.html``). ``recipe``: ``"plain"`` (one
    student) or ``"full"`` (teacher, then both students; ``model_factory`` builds the
    students, the teacher is the built-in one)."""
    if recipe not in RECIPES:
        raise ValueError(f"recipe must be one of {RECIPES} (--recipe), got {recipe!r}")
    t_start = time.perf_counter()
    out = output_dir(out)
    full = recipe == "full"
    schedule = FULL_RECIPE["student_schedule"] if full else None
    cfg = demo_config(config, quick, data, epochs, seed, overrides, schedule)
    device = str(resolve_device(device))
    workers = cfg.train.workers if workers is None else workers
    say = print if progress else (lambda *a, **k: None)
    say(f"[demo] config {cfg.name} ({cfg.source}), data {cfg.data.root}, device {device}"
        + (", the full recipe (teacher, then two students)" if full else ""))
    phases: dict[str, float] = {}
    with _timed(phases, "data"):
        prepare_data(cfg, [cfg.data.train_split, cfg.data.val_split], progress=progress)

    say("[demo] evaluating the untrained model on val")
    with _timed(phases, "untrained"):
        model = build_model(cfg, model_factory, cfg.train.seed).to(device)
        untrained = evaluate_model(model, cfg, cfg.data.val_split, out / "untrained", device,
                                   workers=workers, progress=progress)  # fmt: skip
        del model
    common = dict(max_steps=max_steps, device=device, workers=workers, progress=progress,
                  evaluate=True, overwrite=True)  # fmt: skip
    teacher = None
    if full:
        tcfg = demo_config(FULL_RECIPE["teacher"], quick, str(cfg.data.root), epochs, seed,
                           None, FULL_RECIPE["teacher_schedule"])  # fmt: skip
        say(f"[demo] training the LiDAR teacher ({tcfg.name})")
        with _timed(phases, "teacher"):
            teacher = train(tcfg, out / "teacher", **common)

    say("[demo] training" + (" the student without the teacher" if full else ""))
    with _timed(phases, "student"):
        res = train(cfg, out / "run", model_factory=model_factory, **common)
    res_full = None
    if full:
        fcfg = demo_config(config, quick, str(cfg.data.root), epochs, seed,
                           {**(overrides or {}), **FULL_RECIPE["student_full"]}, schedule)
        say("[demo] training the student with the teacher's imitation and the 2D head")
        with _timed(phases, "student_full"):
            res_full = train(fcfg, out / "run_full", model_factory=model_factory,
                             teacher_factory=checkpoint_teacher(out / "teacher" / "last.pt"),
                             **common)  # fmt: skip

    say("[demo] pictures")
    count = QUICK_PICTURES if quick else PICTURES
    with _timed(phases, "pictures"):
        pictures = {"": _pictures(cfg, out / "run", out / "pictures", device, model_factory,
                                  count)}  # fmt: skip
        losses = {"": loss_curve(out / "run" / "log.jsonl", out / "loss.png",
                                 f"training loss ({cfg.name})")}  # fmt: skip
        if full:
            pictures["_full"] = _pictures(fcfg, out / "run_full", out / "pictures_full",
                                          device, model_factory, count)  # fmt: skip
            losses["_full"] = loss_curve(out / "run_full" / "log.jsonl", out / "loss_full.png",
                                         f"training loss ({cfg.name}, with the teacher)")
    metrics = _metrics(cfg, res, untrained, device, quick)
    if full:
        metrics.update(_full_metrics(res_full, teacher))
    metrics["phase_seconds"] = phases
    metrics["total_seconds"] = time.perf_counter() - t_start
    index = _write_report(out, metrics, res["eval"], untrained, pictures, losses,
                          res_full and res_full["eval"])  # fmt: skip
    say(f"[demo] done in {metrics['total_seconds']:.0f} s; report: {index.resolve()}")
    return {**metrics, "report": str(index)}


@contextlib.contextmanager
def _timed(phases: dict[str, float], name: str):
    """``with _timed(phases, name):`` adds the block's wall time (s) to ``phases[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        phases[name] = phases.get(name, 0.0) + time.perf_counter() - t0


def _pictures(cfg: Config, run: Path, folder: Path, device: str, model_factory,
              count: int) -> dict:  # fmt: skip
    """The pictures and KITTI files of the first ``count`` val frames, by ``run``'s model."""
    model, _, _ = load_trained_model(run / "last.pt", cfg, device, model_factory)
    val = build_dataset(cfg, cfg.data.val_split)
    k = min(len(val), count)
    return infer_frames(model, cfg, [val[i] for i in range(k)], folder, device)


def _full_metrics(res_full: dict, teacher: dict) -> dict:
    """The full recipe's keys of ``metrics.json`` (see the module docs)."""
    ev = res_full["eval"]
    return {
        "recipe": "full",
        "full": {"trained": ev["kitti"], "depth_mae": ev["depth_mae"],
                 "train_seconds": res_full["seconds"], "steps": res_full["step"]},
        "teacher": {"trained": teacher["eval"]["kitti"], "train_seconds": teacher["seconds"],
                    "steps": teacher["step"]},
    }  # fmt: skip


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
        "recipe": "plain",
    }


def _write_report(out: Path, metrics: dict, trained: dict, untrained: dict, pictures: dict,
                  losses: dict, trained_full: Optional[dict] = None) -> Path:  # fmt: skip
    """``ap_table.txt``, ``metrics.json`` and ``index.html``; returns the latter."""
    tables = [("trained" if trained_full is None else "student", trained),
              ("student + imitation + 2D head", trained_full), ("untrained", untrained)]
    if trained_full is not None:
        tables.insert(2, ("LiDAR teacher", {"kitti": metrics["teacher"]["trained"]}))
    text = "\n".join(f"# {title}\n" + (format_results(res["kitti"]) if res["kitti"] else "")
                     for title, res in tables if res is not None)  # fmt: skip
    atomic_write(out / "ap_table.txt", text)
    atomic_write(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return write_index(out, metrics, pictures, losses)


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
    parser.add_argument("--recipe", default="plain", choices=RECIPES,
                        help="plain: one student; full: the LiDAR teacher, then the student "
                             "without and with its imitation and the 2D head (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")  # fmt: skip


@reports_errors("demo")
def run_cli(args: argparse.Namespace) -> int:
    run_demo(args.out, args.quick, args.config, args.data, args.device, args.epochs,
             args.max_steps, args.seed, args.workers, args.model, not args.quiet,
             recipe=args.recipe)  # fmt: skip
    return 0
