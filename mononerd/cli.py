"""The ``mononerd`` command line.

Each subcommand lives in the module that owns the work; that module defines
``configure_parser(parser)`` and ``run_cli(args) -> int``. This file lists them,
so adding a command is one line in ``COMMANDS``, and holds the one error report of
every command (:func:`reports_errors`): a wrong input, a failed write or a
diverged run is one line ``mononerd CMD: error: ...`` on stderr and exit status 1;
Ctrl-C exits with 130, SIGTERM with 143 (:class:`Interrupted`).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import signal
import sys
from typing import Callable, Optional, Sequence

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("mononerd.cli", "report the available backends; --params CONFIG: parameter counts"),
    "bench": ("mononerd.benchmarks", "run the benchmarks (kernels, boxes, the detector)"),
    "make-synthetic": ("mononerd.data.synthetic", "write a synthetic KITTI-format dataset"),
    "eval-kitti": ("mononerd.eval.kitti", "official KITTI 3D detection evaluation (AP R40/R11)"),
    "eval-waymo": ("mononerd.eval.waymo", "official Waymo 3D detection metrics (AP/APH, L1/L2)"),
    "convert-waymo": ("mononerd.data.waymo", "Waymo Open Dataset segments -> the KITTI layout"),
    "train": ("mononerd.engine.trainer", "train a config (checkpoints, resume, torchrun DDP)"),
    "eval": ("mononerd.engine.evaluate", "evaluate a checkpoint on a split (KITTI APs, depth)"),
    "infer": ("mononerd.engine.infer", "detections and pictures for images or dataset frames"),
    "demo": ("mononerd.engine.demo", "synthetic data -> train -> evaluate -> HTML report"),
}


class CommandError(Exception):
    """An error a command reports as one line (no traceback): the message says what
    went wrong and what to do."""


class Interrupted(KeyboardInterrupt):
    """A signal that stops a command as Ctrl-C does (SIGTERM); ``exit_code`` = 128 + signal."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)
        self.exit_code = 128 + int(signum)


def _user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions a command reports in one line: bad input (``ValueError``: the
    project's ``KittiFormatError``, ``CheckpointError``, ``DataError``), files not
    found, failed writes (:class:`mononerd.fileio.WriteError`, any ``OSError``: its
    text names the path), factories that do not import, and :class:`CommandError`."""
    return (CommandError, ValueError, OSError, ImportError)


def reports_errors(command: str) -> Callable:
    """Decorator of a command's ``run_cli``: the errors of :func:`_user_errors` print
    ``mononerd COMMAND: error: MESSAGE`` on stderr and return 1; Ctrl-C returns 130,
    an :class:`Interrupted` signal its ``exit_code`` (both after the command's own
    message, without a traceback)."""

    def wrap(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        @functools.wraps(run)
        def run_cli(args: argparse.Namespace) -> int:
            try:
                return run(args)
            except KeyboardInterrupt as exc:
                return getattr(exc, "exit_code", 130)
            except _user_errors() as exc:
                print(f"mononerd {command}: error: {exc}", file=sys.stderr)
                return 1

        return run_cli

    return wrap


def configure_parser(parser: argparse.ArgumentParser) -> None:  # the `info` command
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--params", metavar="CONFIG", default=None,
                        help="print the trainable parameters per component of CONFIG's model")


def run_cli(args: argparse.Namespace) -> int:  # the `info` command
    if args.params:
        import torch

        from mononerd.config import load_config
        from mononerd.engine.model import build_model, count_model_parameters

        with torch.device("meta"):  # shapes only: no memory, no init time
            info = count_model_parameters(build_model(load_config(args.params), pretrained=False))
    else:
        from mononerd.ops import backends

        info = backends()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for key, value in info.items():
            print(f"{key:18s} {value:,}" if isinstance(value, int) and not isinstance(
                value, bool) else f"{key:18s} {value}")
    return 0


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(prog="mononerd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules: dict[str, object] = {}
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.configure_parser(p)
        modules[name] = module
    return parser, modules


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    return int(modules[args.command].run_cli(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
