"""Training (``mononerd train``): one process on a CPU or GPU, or DDP under ``torchrun``.

The loop: AdamW (``cfg.train.betas``, ``weight_decay``) with the paper's schedule
(:mod:`mononerd.engine.schedule`, a function of the global step), optional
gradient clipping (``cfg.train.grad_clip``), a seeded data order per epoch
(:mod:`mononerd.engine.data`), a tqdm bar with the running loss.

Files in ``RUN_DIR``:

- ``last.pt`` after every epoch and at the end (also when stopped by
  ``max_steps`` or Ctrl-C); ``epoch_N.pt`` every ``cfg.train.checkpoint_every``
  epochs, the newest ``keep_checkpoints`` kept (:mod:`mononerd.engine.checkpoint`).
- ``log.jsonl``: one JSON object a line: per logged step ``{"step", "epoch",
  "lr", "loss", <each loss term>, "grad_norm", "seconds"}`` (``step`` = steps done,
  ``seconds`` = the step's wall time); per evaluation ``{"eval": <eval-kitti
  layout>, "depth_mae", "step", "epoch"}``. TensorBoard events in ``tb/`` when
  tensorboard is installed.
- ``eval/``: the latest evaluation (:func:`mononerd.engine.evaluate.evaluate_model`).

Exactness: ``resume`` restores weights, optimizer, step, the RNG states of every
rank and the data-order generator, and skips the batches of the current epoch
already seen; on the CPU a run of 2N steps and a run of N steps resumed to 2N
give bitwise-identical weights. ``max_steps`` stops at that global step without
changing the schedule (set by ``epochs``).

Distributed (``torchrun --nproc_per_node N -m mononerd train ...``): DDP with
``gloo`` on the CPU and ``nccl`` on GPUs; rank r seeds its RNGs with ``seed + r``
(the authors' 666 + rank) after building the model (DDP broadcasts rank 0's
initial weights); ``cfg.train.batch_size`` is per process. N processes of
batch B give the gradients of one process of batch N*B when the model's loss
is a **mean over the samples of the batch** (DDP averages the ranks' gradients);
a loss normalised by a batch-wide count (e.g. positives over the whole batch)
breaks this equality; batch norm keeps it with ``train.sync_bn`` (the default:
:func:`mononerd.models.sync_batchnorm.convert_sync_batchnorm` before the DDP wrap).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional, Union

import torch

from mononerd.config import Config, config_to_dict, load_config

__all__ = ["configure_parser", "run_cli", "train"]


class RunLog:
    """``log.jsonl`` (+ TensorBoard when installed); only rank 0 has one."""

    def __init__(self, run_dir: Path, keep_until: Optional[int], tensorboard: bool = True):
        self.path = run_dir / "log.jsonl"
        if keep_until is None:
            self.path.write_text("")
        elif self.path.is_file():  # resumed: drop what a killed run logged after its checkpoint
            kept = []
            for line in self.path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", 0) <= keep_until:
                        kept.append(line + "\n")
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
            self.path.write_text("".join(kept))
        self.file = open(self.path, "a", encoding="utf-8")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:
                self.tb = None

    def write(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is None:
            return
        step = record.get("step", 0)
        if "eval" in record:
            for cls, table in (record["eval"] or {}).items():
                for metric in ("bev", "3d"):
                    for diff, v in table[metric]["R40"].items():
                        self.tb.add_scalar(f"eval/{cls}/{metric}_R40_{diff}", v, step)
            if record.get("depth_mae") is not None:
                self.tb.add_scalar("eval/depth_mae", record["depth_mae"], step)
        else:
            for k, v in record.items():
                if k not in ("step", "epoch") and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"train/{k}", v, step)

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def _resolve_device(device: Optional[str], local_rank: int) -> torch.device:
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("--device cuda but CUDA is not available")
        return torch.device("cuda", local_rank if device == "cuda" else torch.device(device).index)
    return torch.device(device)


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if a == b else [prefix]


def _grad_norm(params: list[torch.Tensor]) -> float:
    grads = [p.grad.detach() for p in params if p.grad is not None]
    if not grads:
        return 0.0
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float())
                                                       for g in grads])))  # fmt: skip


def _check_data(cfg: Config, splits: list[str], dist, progress: bool) -> None:
    """prepare_data on rank 0 (it may generate the synthetic set), then on the others;
    an error on rank 0 is raised on every rank."""
    from mononerd.engine.data import DataError, prepare_data

    msg = None
    if dist.is_main:
        try:
            prepare_data(cfg, splits, progress=progress)
        except Exception as exc:
            if not dist.enabled:
                raise
            msg = f"{type(exc).__name__}: {exc}"
            err = exc
    msg = dist.broadcast(msg)
    if msg is not None:
        if dist.is_main:
            raise err
        raise DataError(msg)
    if not dist.is_main:
        prepare_data(cfg, splits, progress=False, generate=False)


def train(
    cfg: Config,
    run_dir: Union[str, Path, None] = None,
    resume: bool = False,
    max_steps: Optional[int] = None,
    device: Optional[str] = None,
    workers: Optional[int] = None,
    model_factory=None,
    progress: bool = True,
    evaluate: bool = True,
    overwrite: bool = False,
    deterministic: bool = True,
    tensorboard: bool = True,
    teacher_factory=None,
) -> dict:
    """Train ``cfg`` into ``run_dir`` (default ``runs/<cfg.name>``); see the module docs.

    ``evaluate``: evaluate on the val split every ``cfg.train.eval_every`` epochs
    and at the end of the run. ``overwrite``: start afresh in a folder holding a
    run (else that is an error unless ``resume``). Returns ``{"run_dir", "step",
    "epoch", "steps_per_epoch", "total_steps", "seconds" (wall time of the
    training loop and checkpoints, without evaluation), "eval" (the last
    :func:`evaluate_model` result or None), "checkpoint", "interrupted"}``.
    Ctrl-C saves ``last.pt`` and re-raises. ``teacher_factory``: ``cfg -> nn.Module``
    (or ``"module:name"``), the LiDAR teacher of feature imitation
    (``model.loss.imitation > 0``; :func:`mononerd.engine.model.build_teacher`).
    """
    from tqdm import tqdm

    from mononerd.data.kitti import collate_kitti
    from mononerd.engine.checkpoint import (
        CheckpointError,
        copy_checkpoint,
        get_rng_state,
        load_checkpoint,
        prune_checkpoints,
        save_checkpoint,
        set_rng_state,
    )
    from mononerd.engine.data import (
        build_dataset,
        epoch_batches,
        order_generator,
        seed_worker,
        to_device,
    )
    from mononerd.engine.distributed import init_distributed
    from mononerd.engine.evaluate import evaluate_model
    from mononerd.engine.model import build_model, build_teacher, seed_everything
    from mononerd.engine.schedule import LRSchedule
    from mononerd.eval.kitti import format_results

    tc = cfg.train
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / cfg.name
    workers = tc.workers if workers is None else workers
    if cfg.data.cache:
        workers = 0  # the in-memory cache lives in this process
    if max_steps is not None and max_steps < 0:
        raise ValueError("max_steps must be >= 0")
    last = run_dir / "last.pt"
    if resume and not last.is_file():
        raise CheckpointError(f"{last}: nothing to resume (no checkpoint in {run_dir})")
    if not resume and not overwrite and last.is_file():
        raise ValueError(f"{run_dir} already holds a run ({last}); pass --resume to continue "
                         f"it or choose another --out")  # fmt: skip

    dist = init_distributed(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        dev = _resolve_device(device, dist.local_rank)
        if deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        splits = [cfg.data.train_split] + ([cfg.data.val_split] if evaluate else [])
        _check_data(cfg, splits, dist, progress)
        train_ds = build_dataset(cfg, cfg.data.train_split, training=True)
        val_ds = build_dataset(cfg, cfg.data.val_split) if evaluate and dist.is_main else None
        if len(train_ds) == 0:
            raise ValueError(f"split {cfg.data.train_split!r} of {cfg.data.root} is empty")
        n, B, W = len(train_ds), tc.batch_size, dist.world_size
        spe = len(epoch_batches(n, B, order_generator(0, 0), 0, W))  # ceil(ceil(n/W)/B)
        total = tc.epochs * spe
        stop = total if max_steps is None else min(total, max_steps)

        teacher = None
        if cfg.model.loss.imitation:
            if teacher_factory is None:
                raise ValueError("model.loss.imitation > 0 needs a LiDAR teacher: pass "
                                 "--teacher-ckpt RUN/last.pt (the built-in teacher, trained "
                                 "with mononerd train on a model.kind: lidar_teacher config "
                                 "such as kitti_teacher) or --teacher MODULE:NAME (a factory "
                                 "cfg -> nn.Module)")
            seed_everything(tc.seed)
            teacher = build_teacher(cfg, teacher_factory, dev)
        model = build_model(cfg, model_factory, tc.seed, teacher=teacher).to(dev)
        if model_factory is None and not resume and dist.is_main:
            from mononerd.models.pretrained import pretrained_warning

            if msg := pretrained_warning(cfg):
                print(f"warning: {msg}", file=sys.stderr)
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=tc.lr, betas=tuple(tc.betas),
                                      weight_decay=tc.weight_decay)  # fmt: skip
        schedule = LRSchedule(optimizer, tc, spe)
        seed_everything(tc.seed + dist.rank)
        step = 0
        if resume:
            state = load_checkpoint(last, map_location="cpu")
            diff = _diff_keys(config_to_dict(cfg), state.get("config", {}))
            model_diff = [k for k in diff if k.startswith("model.")]
            if model_diff:
                raise ValueError(f"{last}: the config's model differs from the checkpoint's "
                                 f"({', '.join(model_diff)})")  # fmt: skip
            if diff and dist.is_main:
                print(f"resume: config differs from the checkpoint's in {', '.join(diff)}",
                      file=sys.stderr)  # fmt: skip
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["scheduler"])
            step = int(state["step"])
            ranks = state["rng"]["ranks"]
            if len(ranks) == W:
                set_rng_state(ranks[dist.rank])
            else:
                if dist.is_main:
                    print(f"resume: {len(ranks)} process(es) saved the RNG states, {W} run now; "
                          f"reseeding", file=sys.stderr)  # fmt: skip
                seed_everything(tc.seed + dist.rank + 1000003 * step)
        net = model
        if dist.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            if tc.sync_bn:
                from mononerd.models.sync_batchnorm import convert_sync_batchnorm

                convert_sync_batchnorm(model)  # same parameters and state-dict keys
            net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                      find_unused_parameters=True)  # fmt: skip

        log = None
        if dist.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            if not resume:
                for p in run_dir.glob("epoch_*.pt"):
                    p.unlink()
            log = RunLog(run_dir, step if resume else None, tensorboard)
        result: dict[str, Any] = {"run_dir": str(run_dir), "steps_per_epoch": spe,
                                  "total_steps": total, "eval": None, "interrupted": False,
                                  "checkpoint": str(last)}  # fmt: skip
        order_state: dict[str, Any] = {}

        def checkpoint(epoch_file: Optional[int] = None) -> None:
            rng = dist.gather(get_rng_state())
            if not dist.is_main:
                return
            state = {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": schedule.state_dict(),
                "step": step,
                "epoch": step // spe,
                "rng": {"ranks": rng, "data_order": dict(order_state)},
                "config": config_to_dict(cfg),
                "world_size": W,
            }
            save_checkpoint(state, last)
            if epoch_file is not None:
                copy_checkpoint(last, run_dir / f"epoch_{epoch_file}.pt")
                prune_checkpoints(run_dir, tc.keep_checkpoints)

        def run_eval() -> None:
            if dist.is_main:
                res = evaluate_model(model, cfg, cfg.data.val_split, run_dir / "eval", dev,
                                     workers=workers, progress=progress, dataset=val_ds,
                                     checkpoint=str(last))  # fmt: skip
                result["eval"] = res
                log.write({"eval": res["kitti"], "depth_mae": res["depth_mae"], "step": step,
                           "epoch": step // spe})  # fmt: skip
            dist.barrier()

        bar = tqdm(total=stop, initial=min(step, stop), desc=f"train {cfg.name}", unit="step",
                   disable=not (progress and dist.is_main), dynamic_ncols=True)  # fmt: skip
        ema = None
        eval_seconds = 0.0
        t_loop = time.perf_counter()
        evaluated_at = saved_at = None
        try:
            while step < stop:
                epoch, skip = divmod(step, spe)
                gen = order_generator(tc.seed, epoch)
                order_state = {"seed": tc.seed, "epoch": epoch, "generator": gen.get_state()}
                batches = epoch_batches(n, B, gen, dist.rank, W)
                todo = batches[skip : skip + (stop - step)]
                loader = torch.utils.data.DataLoader(
                    train_ds, batch_sampler=todo, collate_fn=collate_kitti, num_workers=workers,
                    worker_init_fn=seed_worker, pin_memory=dev.type == "cuda",
                    generator=torch.Generator().manual_seed(tc.seed * 1000 + epoch),
                )  # fmt: skip
                net.train()
                for batch in loader:
                    t0 = time.perf_counter()
                    lr = schedule.set_step(step)
                    out = net(to_device(batch, dev))
                    loss = out["loss"]
                    if not torch.isfinite(loss.detach()).all():
                        terms = {k: float(v) for k, v in out.get("losses", {}).items()}
                        raise FloatingPointError(f"loss is {float(loss)} at step {step} "
                                                 f"(terms: {terms})")  # fmt: skip
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if tc.grad_clip is not None:
                        gnorm = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
                    else:
                        gnorm = _grad_norm(params)
                    optimizer.step()
                    step += 1
                    seconds = time.perf_counter() - t0
                    if step % max(1, tc.log_every) == 0 or step == stop:
                        vals = {"loss": float(loss.detach())}
                        vals.update({k: float(v) for k, v in out.get("losses", {}).items()})
                        vals = dist.mean(vals)
                        if dist.is_main:
                            rec = {"step": step, "epoch": epoch, "lr": lr, **vals,
                                   "grad_norm": gnorm, "seconds": seconds}  # fmt: skip
                            log.write(rec)
                        ema = vals["loss"] if ema is None else 0.9 * ema + 0.1 * vals["loss"]
                        bar.set_postfix(loss=f"{ema:.4f}", lr=f"{lr:.2e}", refresh=False)
                    bar.update()
                if step % spe == 0:  # an epoch completed
                    done = step // spe
                    every = tc.checkpoint_every
                    checkpoint(done if every > 0 and done % every == 0 else None)
                    saved_at = step
                    if evaluate and tc.eval_every > 0 and done % tc.eval_every == 0:
                        t_eval = time.perf_counter()
                        run_eval()
                        eval_seconds += time.perf_counter() - t_eval
                        evaluated_at = step
        except KeyboardInterrupt:
            result["interrupted"] = True
            bar.close()
            if dist.is_main:
                print(f"\ninterrupted at step {step}: saving {last}", file=sys.stderr)
            checkpoint()
            raise
        finally:
            bar.close()
            if log is not None and result["interrupted"]:
                log.close()
        if saved_at != step:
            checkpoint()
        train_seconds = time.perf_counter() - t_loop - eval_seconds
        if evaluate and evaluated_at != step:
            run_eval()
        if dist.is_main and result["eval"] is not None:
            res = result["eval"]
            if res["kitti"] is not None:
                sys.stdout.write(format_results(res["kitti"]))
            if res["depth_mae"] is not None:
                print(f"depth MAE (rendered vs LiDAR, {cfg.data.val_split}): "
                      f"{res['depth_mae']:.3f} m")  # fmt: skip
        if log is not None:
            log.close()
        result.update(step=step, epoch=step // spe, seconds=train_seconds)
        return result
    finally:
        torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)
        dist.close()


# ---------------------------------------------------------------------------
# command line: mononerd train
# ---------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="config file or shipped config name (e.g. synthetic)")
    parser.add_argument("--data", default=None, help="dataset folder (overrides data.root)")
    parser.add_argument("--out", default=None, metavar="RUN_DIR",
                        help="run folder for checkpoints and logs (default: runs/<name>)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    parser.add_argument("--overwrite", action="store_true",
                        help="start afresh in a RUN_DIR that holds a run")
    parser.add_argument("--epochs", type=int, default=None, help="overrides train.epochs")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop at this global step (the schedule is unchanged)")
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"))
    parser.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    parser.add_argument("--seed", type=int, default=None, help="overrides train.seed")
    parser.add_argument("--no-eval", action="store_true", help="no evaluation on val")
    parser.add_argument("--model", default=None, metavar="MODULE:NAME",
                        help="model factory (default: mononerd.models:MonoNeRD)")
    parser.add_argument("--teacher", default=None, metavar="MODULE:NAME",
                        help="LiDAR teacher factory (cfg -> nn.Module with its weights "
                             "loaded) for feature imitation (model.loss.imitation > 0)")
    parser.add_argument("--teacher-ckpt", default=None, metavar="CKPT",
                        help="the built-in LiDAR teacher's checkpoint (RUN/last.pt of a "
                             "model.kind: lidar_teacher run) for feature imitation")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")  # fmt: skip


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if getattr(args, "data", None):
        out["data.root"] = args.data
    if getattr(args, "epochs", None) is not None:
        out["train.epochs"] = args.epochs
    if getattr(args, "seed", None) is not None:
        out["train.seed"] = args.seed
    return out


def run_cli(args: argparse.Namespace) -> int:
    from mononerd.data.kitti_format import KittiFormatError
    from mononerd.engine.checkpoint import CheckpointError
    from mononerd.engine.model import teacher_factory

    try:
        cfg = load_config(args.config, **config_overrides(args))
        res = train(cfg, args.out, resume=args.resume, max_steps=args.max_steps,
                    device=args.device, workers=args.workers, model_factory=args.model,
                    progress=not args.quiet, evaluate=not args.no_eval,
                    overwrite=args.overwrite,
                    teacher_factory=teacher_factory(args.teacher, args.teacher_ckpt))
    except KeyboardInterrupt:
        return 130
    except (KittiFormatError, CheckpointError, FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mononerd train: error: {exc}", file=sys.stderr)
        return 1
    print(f"trained to step {res['step']} ({res['seconds']:.1f} s of training); "
          f"checkpoint {res['checkpoint']}")
    return 0

