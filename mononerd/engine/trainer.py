"""Training (``mononerd train``): one process on a CPU or GPU, or DDP under ``torchrun``.

The loop: AdamW (``cfg.train.betas``, ``weight_decay``) with the paper's schedule
(:mod:`mononerd.engine.schedule`, a function of the global step), optional
gradient clipping (``cfg.train.grad_clip``), a seeded data order per epoch
(:mod:`mononerd.engine.datasets`), a tqdm bar with the running loss.

Files in ``RUN_DIR``:

- ``last.pt`` after every epoch and at the end (also when stopped by
  ``max_steps``, Ctrl-C or SIGTERM); ``epoch_N.pt`` every ``cfg.train.checkpoint_every``
  epochs, the newest ``keep_checkpoints`` kept (:mod:`mononerd.engine.checkpoint`);
  a resumed run writes the ``epoch_N.pt`` of its checkpoint when a kill lost it.
- ``.lock``: one job at a time holds the folder (``flock``, released by the kernel
  when the job ends, also when it is killed); a second job on it stops with an error
  before touching anything. The temporary files of killed saves are removed at start.
- ``log.jsonl``: one JSON object a line: per logged step ``{"step", "epoch",
  "lr", "loss", <each loss term>, "grad_norm", "seconds"}`` (``step`` = steps done,
  ``seconds`` = the step's wall time); per evaluation ``{"eval": <eval-kitti
  layout>, "depth_mae", "step", "epoch"}``. TensorBoard events in ``tb/`` when
  tensorboard is installed.
- ``eval/``: the latest evaluation (:func:`mononerd.engine.evaluate.evaluate_model`).

Faults: a non-finite loss or gradient norm stops the run with
:class:`TrainingDiverged` ("training diverged at step N") before the optimizer
step, and a checkpoint is only written when every weight and optimizer moment is
finite, so a diverged run leaves the last good ``last.pt``. SIGTERM is handled as
Ctrl-C (``last.pt`` saved at the current step, then :class:`mononerd.cli.Interrupted`);
a second Ctrl-C / SIGTERM during that save abandons it (the previous ``last.pt``
stays). A failed write (full disk) raises :class:`mononerd.fileio.WriteError`.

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
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional, Union

import torch
from tqdm import tqdm

from mononerd.cli import CommandError, Interrupted, reports_errors
from mononerd.config import Config, config_diff, config_to_dict, load_config
from mononerd.data.kitti import collate_kitti
from mononerd.engine.checkpoint import (
    CheckpointError,
    check_unlocked,
    clean_temporary_files,
    copy_checkpoint,
    get_rng_state,
    load_checkpoint,
    load_weights,
    lock_run_dir,
    non_finite,
    prune_checkpoints,
    require,
    save_checkpoint,
    set_rng_state,
)
from mononerd.engine.datasets import (
    DataError,
    build_dataset,
    epoch_batches,
    order_generator,
    prepare_data,
    seed_worker,
    to_device,
)
from mononerd.engine.distributed import init_distributed
from mononerd.engine.evaluate import evaluate_model
from mononerd.engine.model import (
    build_model,
    build_teacher,
    check_input_size,
    input_minimum,
    resolve_device,
    seed_everything,
    teacher_factory,
)
from mononerd.engine.schedule import LRSchedule
from mononerd.eval.kitti import format_results
from mononerd.fileio import atomic_write, output_dir, write_error

__all__ = ["TrainingDiverged", "configure_parser", "run_cli", "train"]


class TrainingDiverged(CommandError):
    """The loss, the gradients or the weights became non-finite; nothing non-finite
    was written over the last checkpoint."""


class RunLog:
    """``log.jsonl`` (+ TensorBoard when installed); only rank 0 has one."""

    def __init__(self, run_dir: Path, keep_until: Optional[int], tensorboard: bool = True):
        self.path = run_dir / "log.jsonl"
        if keep_until is None:
            atomic_write(self.path, "")
        elif self.path.is_file():  # resumed: drop what a killed run logged after its checkpoint
            kept = []
            for line in self.path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", 0) <= keep_until:
                        kept.append(line + "\n")
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
            atomic_write(self.path, "".join(kept))  # a failed write keeps the old log
        self.file = open(self.path, "a", encoding="utf-8")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:
                self.tb = None

    def write(self, record: dict) -> None:
        try:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()
        except OSError as exc:
            raise write_error(self.path, exc, "writing the log") from None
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
        try:
            self.file.close()
        except OSError:  # the write that failed was reported
            pass
        if self.tb is not None:
            self.tb.close()


def _grad_norm(params: list[torch.Tensor]) -> float:
    grads = [p.grad.detach() for p in params if p.grad is not None]
    if not grads:
        return 0.0
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float())
                                                       for g in grads])))  # fmt: skip


def _on_main(dist, fn: Callable[[], Any], error: type = CommandError) -> Any:
    """``fn()`` on rank 0 (its result there, None on the others); an error on rank 0 is
    raised on every rank (as ``error`` with its message on the others)."""
    msg = None
    result = None
    if dist.is_main:
        try:
            result = fn()
        except Exception as exc:
            if not dist.enabled:
                raise
            msg = f"{type(exc).__name__}: {exc}"
            err = exc
    msg = dist.broadcast(msg)
    if msg is not None:
        if dist.is_main:
            raise err
        raise error(msg)
    return result


def _check_data(cfg: Config, splits: list[str], dist, progress: bool) -> None:
    """prepare_data on rank 0 (it may generate the synthetic set), then on the others;
    an error on rank 0 is raised on every rank."""
    _on_main(dist, lambda: prepare_data(cfg, splits, progress=progress), DataError)
    if not dist.is_main:
        prepare_data(cfg, splits, progress=False, generate=False)


def _check_run_dir(run_dir: Path, resume: bool, overwrite: bool, held: bool = False) -> None:
    """The folder fits the request (``resume``: it holds a run; else it holds none unless
    ``overwrite``) and, unless this process ``held`` it, no other job holds it."""
    if not held:
        check_unlocked(run_dir)
    last = run_dir / "last.pt"
    if resume and not last.is_file():
        raise CheckpointError(f"{last}: nothing to resume (no checkpoint in {run_dir})")
    if not resume and not overwrite and last.is_file():
        raise ValueError(f"{run_dir} already holds a run ({last}); pass --resume to continue "
                         f"it or choose another --out")  # fmt: skip


def _hold_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> int:
    """Create and lock ``run_dir`` (checked again under the lock), remove the temporary
    files of killed saves; returns the lock's file descriptor."""
    output_dir(run_dir, "--out")
    fd = lock_run_dir(run_dir)
    try:
        _check_run_dir(run_dir, resume, overwrite, held=True)
        clean_temporary_files(run_dir)
    except BaseException:
        os.close(fd)
        raise
    return fd


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises :class:`Interrupted` (a ``KeyboardInterrupt``) in the main thread
    while the block runs, so that it is handled as Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _diverged(step: int, what: str, tc, last: Path, saved_at: Optional[int]) -> TrainingDiverged:
    kept = (f"{last} (step {saved_at}) is the last good checkpoint" if saved_at is not None
            else "no checkpoint was written")  # fmt: skip
    clip = f"train.grad_clip (now {tc.grad_clip})" if tc.grad_clip else "a train.grad_clip"
    return TrainingDiverged(
        f"training diverged at step {step}: {what}; {kept}. Try a lower train.lr "
        f"(now {tc.lr:g}) or {clip}, then start again (or --resume from a good checkpoint)")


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
    Ctrl-C (and SIGTERM, under :func:`run_cli`) saves ``last.pt`` and re-raises;
    a diverged run raises :class:`TrainingDiverged`. ``teacher_factory``: ``cfg -> nn.Module``
    (or ``"module:name"``), the LiDAR teacher of feature imitation
    (``model.loss.imitation > 0``; :func:`mononerd.engine.model.build_teacher`).
    """
    tc = cfg.train
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / cfg.name
    workers = tc.workers if workers is None else workers
    _check_arguments(tc, max_steps, workers)
    _check_run_dir(run_dir, resume, overwrite)
    dist = init_distributed(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    lock = None
    try:
        dev = resolve_device(device, dist.local_rank)
        lock = _on_main(dist, lambda: _hold_run_dir(run_dir, resume, overwrite))
        if deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        run = _Run(cfg, run_dir, dist, dev, _loader_workers(cfg, workers, dist), progress)
        _setup_data(run, evaluate, max_steps)
        _setup_model(run, model_factory, teacher_factory)
        if model_factory is None and not resume and dist.is_main:
            _warn_pretrained(cfg)
        if resume:
            _resume(run)
        _wrap_ddp(run)
        _setup_folder(run, resume, tensorboard)
        _fit(run, evaluate)
        return _finish(run, evaluate)
    finally:
        torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)
        if lock is not None:
            os.close(lock)
        dist.close()


class _Run:
    """One training run: the data, the model and its optimizer, the global ``step``,
    the run folder and its log (rank 0); :meth:`checkpoint` and :meth:`evaluate`
    write ``last.pt`` / ``epoch_N.pt`` and the evaluation. Built by :func:`train`."""

    def __init__(self, cfg: Config, run_dir: Path, dist, dev: torch.device, workers: int,
                 progress: bool):  # fmt: skip
        self.cfg, self.tc, self.dist, self.dev = cfg, cfg.train, dist, dev
        self.run_dir, self.last = run_dir, run_dir / "last.pt"
        self.workers, self.progress = workers, progress
        self.step = 0
        self.saved_at: Optional[int] = None  # the step last.pt holds (None: none written)
        self.order_state: dict[str, Any] = {}  # the data order of the current epoch
        self.log: Optional[RunLog] = None
        self.result: dict[str, Any] = {}
        self.ema: Optional[float] = None  # the running loss of the bar
        self.eval_seconds = 0.0
        self.evaluated_at: Optional[int] = None
        self.epoch_saved_at: Optional[int] = None

    def diverged(self, step: int, what: str) -> TrainingDiverged:
        return _diverged(step, what, self.tc, self.last, self.saved_at)

    def checkpoint(self, epoch_file: Optional[int] = None) -> None:
        """``last.pt`` at the current step (and ``epoch_<epoch_file>.pt``); every rank
        checks that the weights and optimizer moments are finite first."""
        bad = non_finite({"model": self.model.state_dict(),
                          "optimizer": self.optimizer.state_dict()["state"]})  # fmt: skip
        if bad:
            raise self.diverged(self.step, f"non-finite values in {', '.join(bad[:3])}")
        rng = self.dist.gather(get_rng_state())
        if not self.dist.is_main:
            return
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.schedule.state_dict(),
            "step": self.step,
            "epoch": self.step // self.spe,
            "rng": {"ranks": rng, "data_order": dict(self.order_state)},
            "config": config_to_dict(self.cfg),
            "world_size": self.dist.world_size,
        }
        save_checkpoint(state, self.last)
        self.saved_at = self.step
        if epoch_file is not None:
            copy_checkpoint(self.last, self.run_dir / f"epoch_{epoch_file}.pt")
            prune_checkpoints(self.run_dir, self.tc.keep_checkpoints)

    def evaluate(self) -> None:
        """Evaluate on the val split (rank 0) into ``RUN_DIR/eval`` and log it."""
        if self.dist.is_main:
            res = evaluate_model(self.model, self.cfg, self.cfg.data.val_split,
                                 self.run_dir / "eval", self.dev, workers=self.workers,
                                 progress=self.progress, dataset=self.val_ds,
                                 checkpoint=str(self.last))  # fmt: skip
            self.result["eval"] = res
            self.log.write({"eval": res["kitti"], "depth_mae": res["depth_mae"],
                            "step": self.step, "epoch": self.step // self.spe})  # fmt: skip
        self.dist.barrier()


def _check_arguments(tc, max_steps: Optional[int], workers: int) -> None:
    if max_steps is not None and max_steps < 0:
        raise ValueError("max_steps must be >= 0")
    if tc.epochs < 1:
        raise ValueError(f"train.epochs must be >= 1 (--epochs), got {tc.epochs}")
    if workers < 0:
        raise ValueError(f"train.workers must be >= 0 (--workers), got {workers}")


def _loader_workers(cfg: Config, workers: int, dist) -> int:
    """``workers``, or 0 (said on stderr) with ``data.cache``: the cache lives in this process."""
    if cfg.data.cache and workers:
        if dist.is_main:
            print(f"data.cache keeps the samples in this process: --workers {workers} "
                  f"ignored, loading in the main process", file=sys.stderr)  # fmt: skip
        return 0
    return workers


def _setup_data(run: _Run, evaluate: bool, max_steps: Optional[int]) -> None:
    """Check the data, build the datasets; the steps per epoch, in all, and where to stop."""
    cfg = run.cfg
    splits = [cfg.data.train_split] + ([cfg.data.val_split] if evaluate else [])
    _check_data(cfg, splits, run.dist, run.progress)
    run.train_ds = build_dataset(cfg, cfg.data.train_split, training=True)
    run.val_ds = build_dataset(cfg, cfg.data.val_split) if evaluate and run.dist.is_main else None
    if len(run.train_ds) == 0:
        raise ValueError(f"split {cfg.data.train_split!r} of {cfg.data.root} is empty")
    n, B, W = len(run.train_ds), run.tc.batch_size, run.dist.world_size
    run.spe = len(epoch_batches(n, B, order_generator(0, 0), 0, W))  # ceil(ceil(n/W)/B)
    run.total = run.tc.epochs * run.spe
    run.stop = run.total if max_steps is None else min(run.total, max_steps)


def _setup_model(run: _Run, model_factory, teacher_factory) -> None:
    """The (teacher and) model from ``cfg.train.seed``, AdamW, the schedule; then every
    rank's RNGs seeded with ``seed + rank``."""
    cfg, tc, dev = run.cfg, run.tc, run.dev
    teacher = None
    if cfg.model.loss.imitation:
        if teacher_factory is None:
            raise ValueError("model.loss.imitation > 0 needs a LiDAR teacher: pass "
                             "--teacher-ckpt RUN/last.pt (a run of the built-in LiDAR teacher, "
                             "e.g. configs/kitti_teacher.yaml) or --teacher MODULE:NAME (a "
                             "factory cfg -> nn.Module)")
        seed_everything(tc.seed)
        teacher = build_teacher(cfg, teacher_factory, dev)
    run.model = build_model(cfg, model_factory, tc.seed, teacher=teacher).to(dev)
    run.params = [p for p in run.model.parameters() if p.requires_grad]
    run.minimum = input_minimum(run.model)
    run.optimizer = torch.optim.AdamW(run.params, lr=tc.lr, betas=tuple(tc.betas),
                                      weight_decay=tc.weight_decay)  # fmt: skip
    run.schedule = LRSchedule(run.optimizer, tc, run.spe)
    seed_everything(tc.seed + run.dist.rank)


def _warn_pretrained(cfg: Config) -> None:
    """Say so when the authors' backbone starts without its ImageNet weights."""
    from mononerd.models.pretrained import pretrained_warning

    if msg := pretrained_warning(cfg):
        print(f"warning: {msg}", file=sys.stderr)


def _wrap_ddp(run: _Run) -> None:
    """``run.net``: the model, or its DDP wrapper under torchrun (it broadcasts rank 0's
    weights); with ``train.sync_bn`` its batch norms synchronised first."""
    run.net = run.model
    if run.dist.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        if run.tc.sync_bn:
            from mononerd.models.sync_batchnorm import convert_sync_batchnorm

            convert_sync_batchnorm(run.model)  # same parameters and state-dict keys
        run.net = DDP(run.model, device_ids=[run.dev.index] if run.dev.type == "cuda" else None,
                      find_unused_parameters=True)  # fmt: skip


def _resume(run: _Run) -> None:
    """Weights, optimizer, schedule, step and RNG states from ``last.pt``."""
    last, dist = run.last, run.dist
    state = load_checkpoint(last, map_location="cpu")
    require(state, ["optimizer", "scheduler", "step", "rng", "config"], last, "resume")
    now, saved = config_to_dict(run.cfg), state["config"]
    diff = config_diff(now, saved, only_in_a=False)
    newer = sorted(set(config_diff(now, saved)) - set(diff))  # options newer than the file
    if newer and dist.is_main:
        print(f"resume: {last} predates the options {', '.join(newer)}; they take this "
              "config's values", file=sys.stderr)  # fmt: skip
    model_diff = [k for k in diff if k.startswith("model.")]
    if model_diff:
        raise ValueError(f"{last}: the config's model differs from the checkpoint's "
                         f"({', '.join(model_diff)})")  # fmt: skip
    if diff and dist.is_main:
        print(f"resume: config differs from the checkpoint's in {', '.join(diff)}",
              file=sys.stderr)  # fmt: skip
    load_weights(run.model, state["model"], last)
    try:
        run.optimizer.load_state_dict(state["optimizer"])
        run.schedule.load_state_dict(state["scheduler"])
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{last}: its optimizer state does not fit the model's "
                              f"parameters ({exc})") from None  # fmt: skip
    run.step = run.saved_at = int(state["step"])
    ranks = state["rng"]["ranks"]
    if len(ranks) == dist.world_size:
        set_rng_state(ranks[dist.rank])
    else:
        if dist.is_main:
            print(f"resume: {len(ranks)} process(es) saved the RNG states, {dist.world_size} "
                  f"run now; reseeding", file=sys.stderr)  # fmt: skip
        seed_everything(run.tc.seed + dist.rank + 1000003 * run.step)


def _setup_folder(run: _Run, resume: bool, tensorboard: bool) -> None:
    """Rank 0: a fresh run drops old ``epoch_N.pt``; a resumed one writes the
    ``epoch_N.pt`` of ``last.pt`` that a kill lost; then the log."""
    run.result = {"run_dir": str(run.run_dir), "steps_per_epoch": run.spe,
                  "total_steps": run.total, "eval": None, "interrupted": False,
                  "checkpoint": str(run.last)}  # fmt: skip
    if not run.dist.is_main:
        return
    if not resume:
        for p in run.run_dir.glob("epoch_*.pt"):
            p.unlink()
    else:
        done, rest = divmod(run.step, run.spe)
        every = run.tc.checkpoint_every
        epoch_file = run.run_dir / f"epoch_{done}.pt"
        if rest == 0 and done and every > 0 and done % every == 0 and not epoch_file.is_file():
            copy_checkpoint(run.last, epoch_file)
            prune_checkpoints(run.run_dir, run.tc.keep_checkpoints)
    run.log = RunLog(run.run_dir, run.step if resume else None, tensorboard)


def _epoch_loader(run: _Run, epoch: int, skip: int) -> torch.utils.data.DataLoader:
    """The batches of ``epoch`` from its ``skip``-th on, up to the stop step."""
    tc = run.tc
    gen = order_generator(tc.seed, epoch)
    run.order_state = {"seed": tc.seed, "epoch": epoch, "generator": gen.get_state()}
    batches = epoch_batches(len(run.train_ds), tc.batch_size, gen, run.dist.rank,
                            run.dist.world_size)  # fmt: skip
    todo = batches[skip : skip + (run.stop - run.step)]
    return torch.utils.data.DataLoader(
        run.train_ds, batch_sampler=todo, collate_fn=collate_kitti, num_workers=run.workers,
        worker_init_fn=seed_worker, pin_memory=run.dev.type == "cuda",
        generator=torch.Generator().manual_seed(tc.seed * 1000 + epoch),
    )  # fmt: skip


def _fit(run: _Run, evaluate: bool) -> None:
    """The loop: the epochs' batches from the current step to the stop step, the epoch
    ends; Ctrl-C / SIGTERM save ``last.pt`` (:func:`_save_interrupted`) and re-raise."""
    bar = tqdm(total=run.stop, initial=min(run.step, run.stop), desc=f"train {run.cfg.name}",
               unit="step", disable=not (run.progress and run.dist.is_main),
               dynamic_ncols=True)  # fmt: skip
    run.t_loop = time.perf_counter()
    try:
        while run.step < run.stop:
            epoch, skip = divmod(run.step, run.spe)
            loader = _epoch_loader(run, epoch, skip)
            run.net.train()
            for batch in loader:
                _train_step(run, batch, epoch, bar)
                bar.update()
            if run.step % run.spe == 0:
                _end_epoch(run, evaluate)
    except KeyboardInterrupt as exc:
        run.result["interrupted"] = True
        bar.close()
        _save_interrupted(exc, run)
        raise
    finally:
        bar.close()
        if run.log is not None and run.result["interrupted"]:
            run.log.close()


def _train_step(run: _Run, batch: dict, epoch: int, bar) -> None:
    """One optimizer step; a non-finite loss or gradient norm raises
    :class:`TrainingDiverged` before the weights change."""
    tc, dist, step = run.tc, run.dist, run.step
    t0 = time.perf_counter()
    lr = run.schedule.set_step(step)
    check_input_size(run.minimum, batch)
    try:
        out = run.net(to_device(batch, run.dev))
    except ValueError as exc:  # an op refusing inf/NaN inputs
        if "finite" not in str(exc):
            raise
        raise run.diverged(step + 1, f"the forward pass met non-finite values ({exc})") from None
    loss = out["loss"]
    # one host sync (as the log's float(loss)); under DDP the non-finite gradients of one
    # rank reach every rank, so all of them stop at the gradient check below
    bad_loss = not bool(torch.isfinite(loss.detach()).all())
    if bad_loss and not dist.enabled:
        terms = {k: float(v) for k, v in out.get("losses", {}).items()}
        raise run.diverged(step + 1, f"the loss is {float(loss.detach())} (terms: {terms})")
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if tc.grad_clip is not None:
        gnorm = float(torch.nn.utils.clip_grad_norm_(run.params, tc.grad_clip))
    else:
        gnorm = _grad_norm(run.params)
    if bad_loss or not math.isfinite(gnorm):  # no step: the weights stay good
        raise run.diverged(step + 1, f"the loss is {float(loss.detach())}, the gradient norm "
                                     f"{gnorm}")  # fmt: skip
    run.optimizer.step()
    run.step = step = step + 1
    seconds = time.perf_counter() - t0
    if step % max(1, tc.log_every) == 0 or step == run.stop:
        vals = {"loss": float(loss.detach())}
        vals.update({k: float(v) for k, v in out.get("losses", {}).items()})
        vals = dist.mean(vals)
        if dist.is_main:
            run.log.write({"step": step, "epoch": epoch, "lr": lr, **vals, "grad_norm": gnorm,
                           "seconds": seconds})  # fmt: skip
        run.ema = vals["loss"] if run.ema is None else 0.9 * run.ema + 0.1 * vals["loss"]
        bar.set_postfix(loss=f"{run.ema:.4f}", lr=f"{lr:.2e}", refresh=False)


def _end_epoch(run: _Run, evaluate: bool) -> None:
    """``last.pt`` (and ``epoch_N.pt`` every ``checkpoint_every``); an evaluation every
    ``eval_every`` epochs."""
    done, tc = run.step // run.spe, run.tc
    every = tc.checkpoint_every
    run.checkpoint(done if every > 0 and done % every == 0 else None)
    run.epoch_saved_at = run.step
    if evaluate and tc.eval_every > 0 and done % tc.eval_every == 0:
        t_eval = time.perf_counter()
        run.evaluate()
        run.eval_seconds += time.perf_counter() - t_eval
        run.evaluated_at = run.step


def _finish(run: _Run, evaluate: bool) -> dict:
    """``last.pt`` at the stop step (unless an epoch end just wrote it), the final
    evaluation and its table; the result of :func:`train`."""
    if run.epoch_saved_at != run.step:
        run.checkpoint()
    train_seconds = time.perf_counter() - run.t_loop - run.eval_seconds
    if evaluate and run.evaluated_at != run.step:
        run.evaluate()
    res = run.result["eval"]
    if run.dist.is_main and res is not None:
        if res["kitti"] is not None:
            sys.stdout.write(format_results(res["kitti"]))
        if res["depth_mae"] is not None:
            print(f"depth MAE (rendered vs LiDAR, {run.cfg.data.val_split}): "
                  f"{res['depth_mae']:.3f} m")  # fmt: skip
    if run.log is not None:
        run.log.close()
    run.result.update(step=run.step, epoch=run.step // run.spe, seconds=train_seconds)
    return run.result


def _save_interrupted(exc: KeyboardInterrupt, run: _Run) -> None:
    """The save of a Ctrl-C / SIGTERM: ``last.pt`` at the current step; a second interrupt
    during it abandons the save (the previous file stays) and re-raises the first."""
    main = run.dist.is_main
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if main else (lambda m: None)
    why = f"terminated ({exc.args[0]})" if isinstance(exc, Interrupted) else "interrupted"
    say(f"\n{why} at step {run.step}: saving {run.last} (press Ctrl-C again to give up the "
        f"save)")
    try:
        run.checkpoint()
    except KeyboardInterrupt:
        held = run.saved_at
        say(f"interrupted again: the save was abandoned; {run.last} "
            + (f"still holds step {held}" if held is not None else "was not written"))
        raise exc from None
    say(f"saved {run.last} at step {run.step}; continue with --resume")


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


@reports_errors("train")
def run_cli(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, **config_overrides(args))
    with _sigterm_as_interrupt():
        res = train(cfg, args.out, resume=args.resume, max_steps=args.max_steps,
                    device=args.device, workers=args.workers, model_factory=args.model,
                    progress=not args.quiet, evaluate=not args.no_eval,
                    overwrite=args.overwrite,
                    teacher_factory=teacher_factory(args.teacher, args.teacher_ckpt))
    print(f"trained to step {res['step']} ({res['seconds']:.1f} s of training); "
          f"checkpoint {res['checkpoint']}")
    return 0
