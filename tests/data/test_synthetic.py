"""Tests of the synthetic KITTI-format generator (mononerd.data.synthetic)."""

from __future__ import annotations

import argparse
import filecmp

import numpy as np
import pytest

from mononerd.data import synthetic as S
from mononerd.data.kitti_format import read_calib, read_label_file, read_split_file, read_velodyne
from mononerd.geometry import (
    box_corners_cam,
    boxes_to_2d,
    project_points,
    ry_to_alpha,
    velo_to_rect,
)

TINY = S.SyntheticConfig(size=(96, 320), lidar_azimuths=720)


@pytest.fixture(scope="module")
def frames():
    return [S.render_frame(i, seed=7, config=TINY) for i in range(6)]


def test_render_is_deterministic(frames):
    again = S.render_frame(2, seed=7, config=TINY)
    ref = frames[2]
    for key in ("image_2", "image_3", "depth_2", "ids_2", "points"):
        np.testing.assert_array_equal(getattr(again, key), getattr(ref, key))
    other = S.render_frame(2, seed=8, config=TINY)
    assert not np.array_equal(other.image_2, ref.image_2)


def test_frame_contents(frames):
    for fr in frames:
        H, W = TINY.size
        assert fr.image_2.shape == (H, W, 3) and fr.image_2.dtype == np.uint8
        assert fr.image_3.shape == (H, W, 3)
        assert not np.array_equal(fr.image_2, fr.image_3)  # a stereo pair
        assert fr.points.dtype == np.float32 and fr.points.shape[1] == 4
        assert fr.points.shape[0] > 10000
        assert np.isin(fr.anno["occluded"], [-1, 0, 1, 2]).all()
        assert set(fr.anno["name"]) <= {"Car", "Van", "Pedestrian", "Cyclist", "DontCare"}
        assert (fr.ids_2 == S.SKY).any() and (fr.ids_2 == S.GROUND).any()
    names = np.concatenate([fr.anno["name"] for fr in frames])
    assert (names == "Car").sum() >= 6


def test_labels_match_the_projected_boxes(frames):
    """2D boxes = projected 3D corners clipped; alpha, truncation as documented."""
    H, W = TINY.size
    checked = 0
    for fr in frames:
        a = fr.anno
        for k, row in enumerate(fr.label_of_object):
            if row < 0 or a["name"][row] == "DontCare":
                continue
            box3d = np.r_[a["location"][row], a["dimensions"][row], a["rotation_y"][row]]
            np.testing.assert_allclose(box3d[:6], fr.boxes[k, :6])
            clipped, ok = boxes_to_2d(fr.calib.P2, box3d, (H, W))
            np.testing.assert_allclose(a["bbox"][row], clipped, atol=1e-9)
            uv, _ = project_points(fr.calib.P2, box_corners_cam(box3d))
            inside = (
                (uv.min(0) >= 0).all() and (uv[:, 0].max() <= W - 1) and (uv[:, 1].max() <= H - 1)
            )
            if inside:
                assert a["truncated"][row] == 0.0
            else:
                assert a["truncated"][row] > 0.0
            x, z = a["location"][row, 0], a["location"][row, 2]
            assert a["alpha"][row] == pytest.approx(float(ry_to_alpha(a["rotation_y"][row], x, z)))
            # every visible pixel of the object lies inside its 2D box
            vv, uu = np.nonzero(fr.ids_2 == k)
            assert vv.size > 0
            x1, y1, x2, y2 = a["bbox"][row]
            assert uu.min() >= np.floor(x1) - 1 and uu.max() <= np.ceil(x2) + 1
            assert vv.min() >= np.floor(y1) - 1 and vv.max() <= np.ceil(y2) + 1
            checked += 1
    assert checked >= 10


def test_unoccluded_silhouettes_fill_their_boxes():
    cfg = S.SyntheticConfig(size=(188, 621), lidar_azimuths=360, buildings=(0, 0))
    ious = []
    for i in range(4):
        fr = S.render_frame(i, seed=3, config=cfg)
        for k, row in enumerate(fr.label_of_object):
            if row < 0 or fr.anno["name"][row] == "DontCare":
                continue
            if fr.anno["occluded"][row] != 0 or fr.anno["truncated"][row] > 0:
                continue
            vv, uu = np.nonzero(fr.ids_2 == k)
            if vv.size < 30:
                continue
            x1, y1, x2, y2 = fr.anno["bbox"][row]
            sx1, sy1, sx2, sy2 = uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5
            iw = min(x2, sx2) - max(x1, sx1)
            ih = min(y2, sy2) - max(y1, sy1)
            inter = max(iw, 0) * max(ih, 0)
            ious.append(inter / ((x2 - x1) * (y2 - y1) + (sx2 - sx1) * (sy2 - sy1) - inter))
    assert len(ious) >= 5
    assert np.median(ious) > 0.75 and min(ious) > 0.4


def test_occlusion_levels_follow_visibility(frames):
    levels = []
    for fr in frames:
        for k, row in enumerate(fr.label_of_object):
            if row < 0 or fr.anno["name"][row] == "DontCare":
                continue
            occ, frac = fr.anno["occluded"][row], fr.visible_fraction[k]
            assert occ == (0 if frac >= 0.95 else 1 if frac >= 0.5 else 2)
            levels.append(occ)
            if occ > 0:
                # something else is seen inside the object's 2D box
                x1, y1, x2, y2 = np.round(fr.anno["bbox"][row]).astype(int)
                patch = fr.ids_2[y1 : y2 + 1, x1 : x2 + 1]
                assert ((patch >= 0) & (patch != k) | (patch == S.STATIC)).any()
    assert 0 in levels and (1 in levels or 2 in levels)


def test_lidar_depth_matches_rendered_depth(frames):
    rel_errors = []
    for fr in frames:
        rect = velo_to_rect(fr.points, fr.calib.R0_rect, fr.calib.Tr_velo_to_cam)
        uv, z = project_points(fr.calib.P2, rect[:, :3])
        H, W = TINY.size
        with np.errstate(invalid="ignore"):
            col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
            ok = (z > 2) & (z < 60) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        rendered = fr.depth_2[row[ok].astype(int), col[ok].astype(int)]
        rel_errors.append(np.abs(rendered - z[ok]) / z[ok])
    err = np.concatenate(rel_errors)
    assert err.size > 2000
    assert np.median(err) < 0.01
    assert (err < 0.05).mean() > 0.9


def test_lidar_is_in_the_velodyne_frame(frames):
    fr = frames[0]
    pts = fr.points
    # the scanner sits ~1.73 m above the ground: near ground returns have z ~ -1.73
    near = (np.hypot(pts[:, 0], pts[:, 1]) < 15) & (pts[:, 2] < -1.0)
    ground_y = float(np.median(fr.anno["location"][fr.anno["name"] != "DontCare", 1]))
    assert np.median(pts[near, 2]) == pytest.approx(-(ground_y + 0.076), abs=0.05)
    # 360 degrees: points behind the car too
    assert (pts[:, 0] < -5).sum() > 100
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1


def test_make_synthetic_layout_and_determinism(tmp_path):
    a = S.make_synthetic(tmp_path / "a", frames=4, seed=1, config=TINY, workers=1, progress=False)
    b = S.make_synthetic(tmp_path / "b", frames=4, seed=1, config=TINY, workers=2, progress=False)
    assert a["frames"] == b["frames"] == 4 and a["objects"] == b["objects"]
    for sub in ("image_2", "image_3", "calib", "label_2", "velodyne"):
        names = sorted(p.name for p in (tmp_path / "a" / "training" / sub).iterdir())
        assert len(names) == 4
        match, mismatch, errors = filecmp.cmpfiles(
            tmp_path / "a" / "training" / sub,
            tmp_path / "b" / "training" / sub,
            names,
            shallow=False,
        )
        assert not mismatch and not errors
    train = [i for i, _ in read_split_file(tmp_path / "a" / "ImageSets" / "train.txt")]
    val = [i for i, _ in read_split_file(tmp_path / "a" / "ImageSets" / "val.txt")]
    assert train == ["000000", "000001"] and val == ["000002", "000003"]
    # the files read back
    root = tmp_path / "a" / "training"
    calib = read_calib(root / "calib" / "000001.txt")
    fr = S.render_frame(1, seed=1, config=TINY)
    np.testing.assert_allclose(calib.P2, fr.calib.P2, rtol=1e-10)
    np.testing.assert_array_equal(read_velodyne(root / "velodyne" / "000001.bin"), fr.points)
    anno = read_label_file(root / "label_2" / "000001.txt")
    np.testing.assert_allclose(anno["bbox"], fr.anno["bbox"], atol=0.006)
    from PIL import Image

    np.testing.assert_array_equal(
        np.asarray(Image.open(root / "image_2" / "000001.png")), fr.image_2
    )


def test_ensure_synthetic_reuses(tmp_path):
    root = S.ensure_synthetic(tmp_path / "s", frames=2, seed=0, size=(64, 200), progress=False)
    stamp = (root / "training" / "image_2" / "000000.png").stat().st_mtime_ns
    S.ensure_synthetic(tmp_path / "s", frames=2, seed=0, size=(64, 200), progress=False)
    assert (root / "training" / "image_2" / "000000.png").stat().st_mtime_ns == stamp


def test_cli(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    S.configure_parser(parser)
    args = parser.parse_args(
        ["--out", str(tmp_path), "--frames", "2", "--seed", "3", "--size", "64x200", "--quiet"]
    )
    assert S.run_cli(args) == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    assert len(list((tmp_path / "training" / "image_2").iterdir())) == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", str(tmp_path), "--size", "abc"])
    args = parser.parse_args(["--out", str(tmp_path), "--small"])
    assert args.small


def _one_car(ry: float, z: float = 10.0):
    """The colour buffer [3, H, W] (before haze) and ids of one car at (0, 1.65, z),
    heading ry, seen by a KITTI-like camera at 96 x 320."""
    rng = np.random.default_rng(0)
    scene = S._make_scene(rng, S.SyntheticConfig(objects=(0, 0), buildings=(0, 0)))
    box = np.array([0.0, scene.ground_y, z, 1.5, 1.6, 3.9, ry])
    parts = S._object_prims("Car", box, rng)
    scene.prims = S._Prims(
        centre=np.array([p[0] for p in parts]), ry=np.full(len(parts), ry),
        half=np.array([p[1] for p in parts]), albedo=np.array([p[2] for p in parts]),
        texture=np.array([p[3] for p in parts]), owner=np.zeros(len(parts), int))  # fmt: skip
    calib = S._camera(rng, (96, 320))
    origin, dirs = S._pixel_rays(calib.P2, (96, 320))
    regions = S._image_regions(scene, calib.P2, (96, 320))
    colour, _, ids, _, _ = S._cast(scene, origin, dirs, regions)
    return colour, ids


def _pixels_of(colour: np.ndarray, rgb) -> int:
    return int((np.abs(colour - np.float32(rgb)[:, None, None]).max(0) < 1e-6).sum())


@pytest.mark.parametrize("turn", [0.0, 0.3, -0.4])
def test_cars_show_their_front_and_back(turn):
    """A car's front (its heading, +e_l) has head lights and a light windscreen, its
    back tail lights and a dark rear window: the heading is visible over the full turn."""
    facing, _ = _one_car(np.pi / 2 + turn)  # heading -z: towards the camera
    away, ids = _one_car(-np.pi / 2 + turn)  # heading +z: away from it
    assert (ids == 0).sum() > 150
    assert _pixels_of(facing, S._HEAD_LIGHT) >= 4 and _pixels_of(facing, S._TAIL_LIGHT) == 0
    assert _pixels_of(away, S._TAIL_LIGHT) >= 4 and _pixels_of(away, S._HEAD_LIGHT) == 0
    assert _pixels_of(away, S._REAR_WINDOW) >= 4 and _pixels_of(facing, S._REAR_WINDOW) == 0
    assert _pixels_of(away, S._PLATE) >= 1 and _pixels_of(facing, S._GRILLE) >= 1


def test_an_older_generators_dataset_is_made_again(tmp_path, monkeypatch):
    root = S.ensure_synthetic(tmp_path / "s", frames=1, seed=0, size=(64, 200), progress=False)
    before = (root / S.MARKER).read_text()
    assert f"version={S.GENERATOR_VERSION}" in before
    monkeypatch.setattr(S, "GENERATOR_VERSION", S.GENERATOR_VERSION + 1)
    calls = []
    monkeypatch.setattr(S, "make_synthetic", lambda *a, **k: calls.append(a))
    S.ensure_synthetic(tmp_path / "s", frames=1, seed=0, size=(64, 200), progress=False)
    assert len(calls) == 1
