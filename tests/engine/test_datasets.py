"""The run's datasets (mononerd.engine.datasets): the layout taken from mononerd.data.kitti,
the config's preprocessing and synthetic options passed on without a hand-made copy."""

from __future__ import annotations

import dataclasses
import shutil

import pytest

from mononerd.config import DataConfig, SyntheticDataConfig, load_config
from mononerd.data.kitti import PreprocessConfig
from mononerd.engine.datasets import DataError, ensure_data, prepare_data, preprocess_config


def test_every_split_needs_its_own_folder(tiny_cfg, data_copy):
    """``train`` reads training/ and ``test`` testing/, also when asked together (a copy
    of the layout once checked only testing/ as soon as "test" was among the splits)."""
    cfg = tiny_cfg(root=data_copy, synthetic=False)
    sets = data_copy / "ImageSets"
    shutil.copy(sets / "val.txt", sets / "test.txt")
    shutil.copytree(data_copy / "training", data_copy / "testing")
    prepare_data(cfg, ["train", "test"], progress=False, generate=False)
    shutil.rmtree(data_copy / "training")
    with pytest.raises(DataError, match=r"no training/ folder for split 'train'"):
        prepare_data(cfg, ["train", "test"], progress=False, generate=False)


def test_preprocessing_comes_from_the_data_section_by_name():
    shared = {f.name for f in dataclasses.fields(PreprocessConfig)} & {
        f.name for f in dataclasses.fields(DataConfig)}
    assert shared == {"scale", "crop_height", "max_width", "pad_multiple", "fov_points"}
    # the same defaults, but for fov_points: a run keeps the authors' FOV points, the
    # reader on its own every point
    for name in shared - {"fov_points"}:
        assert getattr(DataConfig(), name) == getattr(PreprocessConfig(), name), name
    assert DataConfig().fov_points and not PreprocessConfig().fov_points
    cfg = load_config("kitti", **{"data.scale": 0.5, "data.crop_height": None,
                                  "data.max_width": 960, "data.pad_multiple": 16,
                                  "data.fov_points": False, "model.frustum.far": 40.0})
    assert preprocess_config(cfg) == PreprocessConfig(
        scale=0.5, crop_height=None, max_width=960, pad_multiple=16, fov_points=False,
        depth_range=(2.0, 40.0))


def test_synthetic_options_are_passed_as_set(tmp_path, monkeypatch):
    import mononerd.data.synthetic as synthetic

    calls = []
    monkeypatch.setattr(synthetic, "ensure_synthetic", lambda root, **kw: calls.append(kw))
    cfg = load_config("kitti", **{"data.root": str(tmp_path / "d")})
    cfg.data.synthetic = SyntheticDataConfig(frames=3, size=[96, 320], pedestrians=False)
    ensure_data(cfg, progress=False)
    assert calls == [{"frames": 3, "seed": 0, "size": (96, 320), "pedestrians": False,
                      "progress": False}]
    fields = {f.name for f in dataclasses.fields(synthetic.SyntheticConfig)}
    assert {f.name for f in dataclasses.fields(SyntheticDataConfig)} - fields == {"frames",
                                                                                  "seed"}
