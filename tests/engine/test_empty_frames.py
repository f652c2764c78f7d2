"""Training re-draws frames without GT of the configured classes (data.skip_empty)."""

from __future__ import annotations

import pytest
import torch
from conftest import write_config

from mononerd.engine.empty_frames import RedrawEmpty


class _Frames(torch.utils.data.Dataset):
    def __init__(self, counts):
        self.counts = counts
        self.frame_ids = [f"{i:06d}" for i in range(len(counts))]

    def __len__(self):
        return len(self.counts)

    def __getitem__(self, i):
        return {"frame_id": self.frame_ids[i], "gt_classes": torch.ones(self.counts[i])}


def test_empty_frames_are_redrawn_reproducibly():
    base = _Frames([2, 0, 1, 0, 0, 3])
    ds = RedrawEmpty(base, seed=5)
    assert len(ds) == 6 and ds.frame_ids == base.frame_ids
    for i in (0, 2, 5):
        assert ds[i]["frame_id"] == base.frame_ids[i]          # untouched
    got = [ds[i]["frame_id"] for i in range(6)]
    assert all(len(ds[i]["gt_classes"]) > 0 for i in range(6))
    assert got == [RedrawEmpty(base, seed=5)[i]["frame_id"] for i in range(6)]
    other = [RedrawEmpty(base, seed=6)[i]["frame_id"] for i in (1, 3, 4)]
    draws = {RedrawEmpty(base, seed=s)[1]["frame_id"] for s in range(40)}
    assert draws == {"000000", "000002", "000005"} and other  # uniform over frames with GT


def test_a_split_without_ground_truth_is_an_error():
    with pytest.raises(ValueError, match="without ground truth.*data.skip_empty"):
        RedrawEmpty(_Frames([0, 0, 0]), seed=0, name="split 'train'")[1]


def test_build_dataset_switch(synth_root, tmp_path):
    from mononerd.config import load_config
    from mononerd.engine.datasets import build_dataset

    cfg = load_config(write_config(tmp_path / "c.yaml", synth_root))
    assert cfg.data.skip_empty
    assert isinstance(build_dataset(cfg, "train", training=True), RedrawEmpty)
    assert not isinstance(build_dataset(cfg, "val"), RedrawEmpty)
    off = load_config(write_config(tmp_path / "c.yaml", synth_root), **{"data.skip_empty": False})
    assert not isinstance(build_dataset(off, "train", training=True), RedrawEmpty)
