"""Fixtures of the engine tests: a tiny synthetic dataset, a config for it and the
stand-in model (``stub_model.StubModel``)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from stub_model import StubModel  # noqa: E402

SYNTH = {"frames": 8, "seed": 3, "size": [160, 528], "objects": [4, 7], "pedestrians": True,
         "val_fraction": 0.5}  # fmt: skip


def write_config(path: Path, root: Path, synthetic: bool = True, **train) -> Path:
    """A config (base: kitti) for the tiny synthetic set at ``root``."""
    import yaml

    t = {"epochs": 2, "batch_size": 2, "lr": 0.01, "warmup_epochs": 0.5, "workers": 0,
         "eval_every": 0, "seed": 7, **train}  # fmt: skip
    cfg = {
        "base": str(Path(__file__).resolve().parents[2] / "configs" / "kitti.yaml"),
        "name": "tiny",
        "data": {"root": str(root), "crop_height": None,
                 "synthetic": dict(SYNTH) if synthetic else None},
        "train": t,
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """The tiny synthetic dataset, generated once (through the engine's ensure_data)."""
    from mononerd.config import load_config
    from mononerd.engine.datasets import ensure_data

    base = tmp_path_factory.mktemp("synth")
    root = base / "data"
    cfg = load_config(write_config(base / "cfg.yaml", root))
    ensure_data(cfg, progress=False)
    return root


@pytest.fixture
def data_copy(synth_root, tmp_path) -> Path:
    """A private copy of the dataset (for tests that break it)."""
    dst = tmp_path / "data"
    shutil.copytree(synth_root, dst)
    return dst


@pytest.fixture
def tiny_cfg(synth_root, tmp_path):
    """``make(**train_overrides)`` -> Config of the tiny set."""
    from mononerd.config import load_config

    def make(root=None, synthetic=True, **train):
        path = write_config(tmp_path / "cfg.yaml", root or synth_root, synthetic, **train)
        return load_config(path)

    return make


@pytest.fixture
def stub():
    return StubModel
