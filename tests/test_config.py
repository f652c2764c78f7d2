"""Typed configs (mononerd.config): the shipped files load, bad keys and values are errors."""

from __future__ import annotations

import pytest

from mononerd.config import config_to_dict, load_config, shipped_configs


def test_shipped_configs_load():
    names = shipped_configs()
    for want in ("kitti", "waymo", "synthetic", "ablations/table3_a", "ablations/table3_g",
                 "ablations/table4_cat"):
        assert want in names
    for name in names:
        cfg = load_config(name)
        assert cfg.source.endswith(".yaml")
    k = load_config("kitti")
    fr = k.model.frustum
    assert (fr.num_planes, fr.near, fr.far) == (72, 2.0, 59.6)
    assert (k.model.voxel.x, k.model.voxel.y, k.model.voxel.z) == ((2.0, 59.6), (-30.4, 30.4),
                                                                   (-3.0, 1.0))
    assert k.data.classes == ("Car", "Pedestrian", "Cyclist")
    w = load_config("waymo")
    assert w.model.voxel.y == (-25.6, 25.6) and w.model.frustum.num_planes == 72  # from base
    assert load_config("ablations/table4_cat").model.frustum.lifting == "cat"
    a = load_config("ablations/table3_a")
    assert not a.model.fields.enabled and a.model.loss.sdf == 0.0


def test_config_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    for text, match in [
        ("base: kitti\nmodel:\n  frustum:\n    num_plane: 3\n",
         r"bad\.yaml.*unknown key 'model\.frustum\.num_plane'"),
        ("model:\n  frustum:\n    num_planes: many\n",
         r"model\.frustum\.num_planes must be an integer"),
        ("model:\n  ops_backend: gpu\n", r"ops_backend must be one of auto, torch, cpp, triton"),
        ("train:\n  betas: [0.9]\n", r"train\.betas must be a list of 2 items"),
    ]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_config(bad)
    with pytest.raises(FileNotFoundError, match="nonexistent"):
        load_config("nonexistent")
    # overrides and a relative base
    (tmp_path / "child.yaml").write_text("base: ./parent.yaml\ntrain: {epochs: 3}\n")
    (tmp_path / "parent.yaml").write_text("base: kitti\ntrain: {lr: 0.5}\n")
    cfg = load_config(tmp_path / "child.yaml", **{"train.seed": 4})
    assert (cfg.train.epochs, cfg.train.lr, cfg.train.seed) == (3, 0.5, 4)
    # a config round-trips through its dict (checkpoints store it)
    from mononerd.config import config_from_dict
    assert config_from_dict(config_to_dict(cfg)) == cfg
