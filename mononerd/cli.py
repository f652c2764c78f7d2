"""The ``mononerd`` command line.

Each subcommand lives in the module that owns the work; that module defines
``configure_parser(parser)`` and ``run_cli(args) -> int``. This file only lists
them, so adding a command is one line in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Optional, Sequence

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("mononerd.cli", "report the available backends; --params CONFIG: parameter counts"),
    "bench": ("mononerd.benchmarks", "run the benchmarks (kernels, boxes, the detector)"),
    "make-synthetic": ("mononerd.data.synthetic", "write a synthetic KITTI-format dataset"),
    "eval-kitti": ("mononerd.eval.kitti", "official KITTI 3D detection evaluation (AP R40/R11)"),
    "train": ("mononerd.engine.trainer", "train a config (checkpoints, resume, torchrun DDP)"),
    "eval": ("mononerd.engine.evaluate", "evaluate a checkpoint on a split (KITTI APs, depth)"),
    "infer": ("mononerd.engine.infer", "detections and pictures for images or dataset frames"),
    "demo": ("mononerd.engine.demo", "synthetic data -> train -> evaluate -> HTML report"),
}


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
            info = count_model_parameters(build_model(load_config(args.params)))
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
