"""mononerd convert-waymo: the synthetic scenes written as a Waymo segment (through the
official package) and converted back must be the generator's own KITTI output.

The tests that read or write segments need TensorFlow and ``waymo-open-dataset``
(skipped without them; run them in that environment: see the README); the geometry
and the missing-package message are tested everywhere."""

from __future__ import annotations

import json
import shutil
import struct
import sys

import numpy as np
import pytest

from mononerd.data.waymo import (
    camera_boxes_to_vehicle,
    kept_objects,
    projection_matrix,
    vehicle_boxes_to_camera,
)

SEED = 5
FRAMES = 3
CFG = dict(size=(96, 320), objects=(5, 8), pedestrians=True, lidar_azimuths=900)


def _tilted_camera():
    """A camera 2 m up, pitched 2 degrees down and turned 1.5 degrees left."""
    from mononerd.data.waymo import camera_from_vehicle

    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        R = np.eye(3)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        return R

    E = np.eye(4)
    E[:3, :3] = rot(2, np.deg2rad(1.5)) @ rot(1, np.deg2rad(2.0))
    E[:3, 3] = [1.5, 0.1, 2.0]
    return camera_from_vehicle(E)


# --------------------------------------------------------------------------- everywhere
def test_box_frames_round_trip_and_kitti_axes():
    T = _tilted_camera()
    rng = np.random.default_rng(0)
    boxes = np.stack([rng.uniform(5, 60, 20), rng.uniform(-10, 10, 20), rng.uniform(0.5, 1, 20),
                      rng.uniform(3, 5, 20), rng.uniform(1.5, 2, 20), rng.uniform(1.4, 2, 20),
                      rng.uniform(-np.pi, np.pi, 20)], 1)  # fmt: skip
    cam = vehicle_boxes_to_camera(boxes, T)
    back = camera_boxes_to_vehicle(cam, T)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)  # centre, sizes exact
    dh = (back[:, 6] - boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dh).max() < 1e-3  # second order in the 2-degree tilt
    # KITTI axes: a box straight ahead is at +z, one to the left at -x, the camera is
    # 2 m up so the box bottom is below it (+y); heading 0 (along x forward) is ry = -pi/2
    ahead = vehicle_boxes_to_camera([[20.0, 0.0, 0.8, 4, 2, 1.6, 0.0]], np.eye(4)[[1, 2, 0, 3]]
                                    * [[-1], [-1], [1], [1]])  # fmt: skip
    np.testing.assert_allclose(ahead[0], [0, 0.0, 20.0, 1.6, 2, 4, -np.pi / 2], atol=1e-12)
    left = vehicle_boxes_to_camera(boxes[:1] * [1, 0, 1, 1, 1, 1, 1] + [0, 5, 0, 0, 0, 0, 0], T)
    assert left[0, 0] < 0 and left[0, 1] > 0 and left[0, 2] > 0


def test_kept_objects_follow_the_protocol():
    T = _tilted_camera()
    P2 = projection_matrix([1000.0, 1000.0, 960.0, 640.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    boxes = np.array([[20, 0, 1, 4, 2, 1.6, 0]] * 6 + [[-20, 0, 1, 4, 2, 1.6, 0],
                                                      [20, 30, 1, 4, 2, 1.6, 0]], float)
    types = np.array([1, 2, 4, 0, 3, 1, 1, 1])  # vehicle, ped, cyclist, unknown, sign, ...
    points = np.array([10, 3, 1, 10, 10, 0, 10, 10])
    keep = kept_objects(types, boxes, points, T, P2, (1280, 1920))
    # unknown and sign types, 0 points, behind the camera, outside the image: dropped
    assert keep.tolist() == [True, True, True, False, False, False, False, False]


def test_missing_package_gives_a_clear_message(tmp_path, monkeypatch, capsys):
    from mononerd.cli import main

    seg = tmp_path / "segment.tfrecord"
    seg.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "tensorflow", None)  # import tensorflow -> ImportError
    assert main(["convert-waymo", str(seg), "--out", str(tmp_path / "o"), "--split", "val",
                 "--quiet"]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert "waymo-open-dataset" in err and "pip install waymo-open-dataset-tf-2-12-0" in err


# --------------------------------------------------------------------------- with the package
@pytest.fixture(scope="module")
def waymo_data(tmp_path_factory):
    """(segment, the generator's KITTI folder, the converted folder, rendered frames)."""
    pytest.importorskip("tensorflow")
    pytest.importorskip("waymo_open_dataset")
    from mononerd.data.synthetic import make_synthetic
    from mononerd.data.synthetic_waymo import write_segment
    from mononerd.data.waymo import convert_segments

    base = tmp_path_factory.mktemp("waymo")
    seg = base / "segment-synthetic_with_camera_labels.tfrecord"
    frames = write_segment(seg, FRAMES, SEED, name="synthetic", **CFG)
    kitti = base / "kitti"
    make_synthetic(kitti, FRAMES, SEED, workers=1, progress=False, **CFG)
    out = base / "converted"
    info = convert_segments([seg], out, "val", progress=False)
    assert info["converted"] == FRAMES and info["skipped"] == 0
    return seg, kitti, out, frames


def _vehicle_from_velo():
    from dataclasses import replace

    from mononerd.data.synthetic import SyntheticConfig
    from mononerd.data.synthetic_waymo import vehicle_from_velo

    return vehicle_from_velo(replace(SyntheticConfig(), **CFG))


def _ray_keys(points_velo):
    from mononerd.data.synthetic_waymo import _range_image

    _, rc = _range_image(points_velo.astype(np.float32), CFG["lidar_azimuths"])
    return rc[:, 0] * CFG["lidar_azimuths"] + rc[:, 1]


def test_conversion_gives_the_generators_scenes(waymo_data):
    from mononerd.data.kitti import read_image
    from mononerd.data.kitti_format import read_calib, read_label_file, read_velodyne
    from mononerd.data.synthetic_waymo import _points_in_boxes
    from mononerd.geometry import project_points, velo_to_rect

    seg, kitti, out, frames = waymo_data
    ids = (out / "ImageSets" / "val.txt").read_text().split()
    assert ids == [f"synthetic_{i:03d}" for i in range(FRAMES)]
    V = _vehicle_from_velo()
    n_compared = 0
    for i, fid in enumerate(ids):
        gen = f"{i:06d}"
        g_calib = read_calib(kitti / "training" / "calib" / f"{gen}.txt")
        c_calib = read_calib(out / "training" / "calib" / f"{fid}.txt")
        np.testing.assert_array_equal(c_calib.R0_rect, np.eye(3))
        # image: the JPEG of the generator's image
        g_img = read_image(kitti / "training" / "image_2" / f"{gen}.png").astype(float)
        c_img = read_image(out / "training" / "image_2" / f"{fid}.png").astype(float)
        # (JPEG's loss: a mean of about 2 levels, the cars' sharp lights included; another
        # frame's image would be off by tens)
        assert c_img.shape == g_img.shape and np.abs(c_img - g_img).mean() < 3.0
        # points: the same rays, in the vehicle frame
        g_pts = read_velodyne(kitti / "training" / "velodyne" / f"{gen}.bin").astype(np.float64)
        c_pts = read_velodyne(out / "training" / "velodyne" / f"{fid}.bin").astype(np.float64)
        assert c_pts.shape == g_pts.shape
        c_velo = c_pts.copy()
        c_velo[:, :3] = c_pts[:, :3] @ V[:3, :3]
        kg, kc = _ray_keys(g_pts), _ray_keys(c_velo)
        og, oc = np.argsort(kg), np.argsort(kc)
        np.testing.assert_array_equal(kg[og], kc[oc])
        np.testing.assert_allclose(c_velo[oc, :3], g_pts[og, :3], atol=2e-4)
        np.testing.assert_allclose(c_velo[oc, 3], g_pts[og, 3], atol=1e-6)
        # projection: P2 Tr of the converted calib = the generator's P2 R0 Tr (velodyne)
        g_veh = g_pts[:, :3] @ V[:3, :3].T
        uv_c, z_c = project_points(c_calib.P2, velo_to_rect(g_veh, c_calib.R0_rect,
                                                               c_calib.Tr_velo_to_cam))
        uv_g, _ = project_points(g_calib.P2, velo_to_rect(g_pts[:, :3], g_calib.R0_rect,
                                                             g_calib.Tr_velo_to_cam))
        front = z_c > 0.5
        assert front.sum() > 100
        np.testing.assert_allclose(uv_c[front], uv_g[front], atol=1e-6)
        # boxes: the converted labels are the generator's objects in the vehicle frame
        g_anno = read_label_file(kitti / "training" / "label_2" / f"{gen}.txt")
        c_anno = read_label_file(out / "training" / "label_2" / f"{fid}.txt")
        side = json.loads((out / "training" / "waymo" / f"{fid}.json").read_text())
        assert side["segment"] == "synthetic" and side["record"] == i and side["split"] == "val"
        assert len(side["objects"]) == len(c_anno["name"]) > 0

        def vehicle(anno, calib, V_inv):
            cam = np.concatenate([anno["location"], anno["dimensions"],
                                  anno["rotation_y"][:, None]], 1)
            return camera_boxes_to_vehicle(cam, calib.velo_to_rect() @ V_inv)

        c_boxes = vehicle(c_anno, c_calib, np.eye(4))
        scene = camera_boxes_to_vehicle(frames[i].boxes, g_calib.velo_to_rect() @
                                        np.linalg.inv(V))  # fmt: skip
        real = g_anno["name"] != "DontCare"
        g_boxes = vehicle({k: v[real] for k, v in g_anno.items()}, g_calib, np.linalg.inv(V))
        for j, o in enumerate(side["objects"]):
            k = int(np.argmin(np.linalg.norm(scene[:, :3] - c_boxes[j, :3], axis=1)))
            np.testing.assert_allclose(o["box"], scene[k], atol=1e-6)  # the label, exactly
            assert o["type"] == {"Car": "Vehicle", "Van": "Vehicle"}.get(
                frames[i].names[k], frames[i].names[k])
            assert c_anno["name"][j] == {"Vehicle": "Car"}.get(o["type"], o["type"])
            assert o["num_lidar_points_in_box"] > 0
            np.testing.assert_allclose(c_boxes[j, :6], scene[k, :6], atol=0.011)  # 2 decimals
            dh = (c_boxes[j, 6] - scene[k, 6] + np.pi) % (2 * np.pi) - np.pi
            assert abs(dh) < 0.006
        # every labelled generator object in the camera's view with LiDAR points is there
        counts = _points_in_boxes(c_pts, g_boxes)
        uv, depth = project_points(c_calib.P2, velo_to_rect(g_boxes[:, :3], np.eye(3),
                                                              c_calib.Tr_velo_to_cam))
        H, W = CFG["size"]
        seen = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        for k in np.flatnonzero(seen & (counts > 0)):
            d = np.linalg.norm(c_boxes[:, :3] - g_boxes[k, :3], axis=1)
            j = int(np.argmin(d))
            assert d[j] < 0.03
            np.testing.assert_allclose(c_anno["bbox"][j], g_anno["bbox"][real][k], atol=0.6)
            n_compared += 1
    assert n_compared >= 3


def test_resume_skips_converted_frames_and_redoes_unfinished_ones(waymo_data, tmp_path):
    from mononerd.data import waymo as wm

    seg, _, out0, _ = waymo_data
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    stamp = {p: p.stat().st_mtime_ns for p in (out / "training").rglob("*") if p.is_file()}
    info = wm.convert_segments([seg], out, "val", progress=False)
    assert info["converted"] == 0 and info["skipped"] == FRAMES  # the manifest: not even read
    (out / "segments" / f"{seg.stem}.json").unlink()
    (out / "training" / "waymo" / "synthetic_001.json").unlink()
    info = wm.convert_segments([seg], out, "val", progress=False)
    assert info["converted"] == 1 and info["skipped"] == FRAMES - 1
    for p, t in stamp.items():
        if "synthetic_001" not in p.name:
            assert p.stat().st_mtime_ns == t, p
    assert info["frames"] == [f"synthetic_{i:03d}" for i in range(FRAMES)]
    # a run killed while writing frame 2: nothing of it looks complete, the rerun does it
    (out / "segments" / f"{seg.stem}.json").unlink()
    for p in (out / "training").rglob("synthetic_002.*"):
        p.unlink()
    real = wm.atomic_write

    def dying(path, data, **kw):
        if path.name == "synthetic_002.json":
            raise KeyboardInterrupt
        return real(path, data, **kw)

    wm.atomic_write = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            wm.convert_segments([seg], out, "val", progress=False)
    finally:
        wm.atomic_write = real
    assert not (out / "training" / "waymo" / "synthetic_002.json").exists()
    assert not (out / "segments" / f"{seg.stem}.json").exists()
    assert not list(out.rglob(".*.tmp*"))
    info = wm.convert_segments([seg], out, "val", progress=False)
    assert info["converted"] == 1 and len(info["frames"]) == FRAMES


def test_every_and_split_conflicts(waymo_data, tmp_path, capsys):
    from mononerd.cli import main
    from mononerd.data.waymo import WaymoConversionError, convert_segments

    seg, _, out0, _ = waymo_data
    out = tmp_path / "every"
    assert main(["convert-waymo", str(seg), "--out", str(out), "--split", "train",
                 "--every", "2", "--quiet"]) == 0  # fmt: skip
    assert "2 frames converted" in capsys.readouterr().out
    assert (out / "ImageSets" / "train.txt").read_text().split() == ["synthetic_000",
                                                                      "synthetic_002"]
    with pytest.raises(WaymoConversionError, match="already converted .* as split 'val'"):
        convert_segments([seg], out0, "train", progress=False)


def _record_offsets(data: bytes) -> list[int]:
    offsets, pos = [], 0
    while pos < len(data):
        offsets.append(pos)
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        pos += 8 + 4 + n + 4
    return offsets


def test_corrupt_or_truncated_record_names_file_and_index(waymo_data, tmp_path):
    from mononerd.data.waymo import WaymoConversionError, convert_segments

    seg = waymo_data[0]
    data = seg.read_bytes()
    offsets = _record_offsets(data)
    bad = bytearray(data)
    bad[offsets[1] + 12 + 100] ^= 0xFF  # a byte of record 1's payload: its CRC fails
    corrupt = tmp_path / "corrupt.tfrecord"
    corrupt.write_bytes(bytes(bad))
    with pytest.raises(WaymoConversionError, match=r"corrupt\.tfrecord: record 1: corrupt"):
        convert_segments([corrupt], tmp_path / "o1", "val", progress=False)
    # record 0 is converted (a complete frame), but the segment is not finished: no
    # manifest, and no split file lists its frames
    assert (tmp_path / "o1" / "training" / "waymo" / "synthetic_000.json").is_file()
    assert not list((tmp_path / "o1" / "segments").iterdir())
    assert not (tmp_path / "o1" / "ImageSets" / "val.txt").exists()
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(data[: offsets[2] + 500])
    with pytest.raises(WaymoConversionError, match=r"cut\.tfrecord: record 2: .*truncated"):
        convert_segments([cut], tmp_path / "o2", "val", progress=False)
    junk = tmp_path / "junk.tfrecord"
    import tensorflow as tf

    with tf.io.TFRecordWriter(str(junk)) as w:
        w.write(b"\xff\xff\xff not a frame")
    with pytest.raises(WaymoConversionError, match=r"junk\.tfrecord: record 0: not a Waymo"):
        convert_segments([junk], tmp_path / "o3", "val", progress=False)


def test_segment_without_front_camera(tmp_path):
    pytest.importorskip("tensorflow")
    pytest.importorskip("waymo_open_dataset")
    from mononerd.data.synthetic_waymo import write_segment
    from mononerd.data.waymo import WaymoConversionError, convert_segments

    seg = tmp_path / "nofront.tfrecord"
    write_segment(seg, 1, SEED, frames_without_front=True, **CFG)
    with pytest.raises(WaymoConversionError, match=r"nofront\.tfrecord: record 0: no FRONT"):
        convert_segments([seg], tmp_path / "o", "val", progress=False)
    assert not list((tmp_path / "o" / "training" / "waymo").iterdir())
