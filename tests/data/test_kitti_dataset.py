"""Tests of the KITTI-format reader (mononerd.data.kitti, mononerd.data.kitti_format)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from mononerd.data import KittiDataset
from mononerd.data import synthetic as S
from mononerd.data.kitti import (
    PreprocessConfig,
    collate_kitti,
    kitti_difficulty,
    sparse_depth_map,
)
from mononerd.data.kitti_format import (
    KittiFormatError,
    parse_label_lines,
    read_calib,
    read_label_file,
)
from mononerd.geometry import boxes_cam_to_lidar, project_points, velo_to_rect

P2_LINE = (
    "P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
)
P3_LINE = (
    "P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03"
)
CALIB = "\n".join(
    [
        "P0: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0",
        "P1: 7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.728540e+02 0 0 0 1 0",
        P2_LINE,
        P3_LINE,
        "R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 "
        "-4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01",
        "Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 "
        "7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 "
        "-2.717806e-01",
        "Tr_imu_to_velo: 9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 "
        "9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.998881e-01 "
        "-7.997231e-01",
        "",
    ]
)
LABELS = [
    "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59",
    "Van 0.00 1 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57",
    "Person_sitting 0.30 1 -0.20 712.40 143.00 810.73 307.92 1.12 0.80 0.64 1.84 1.47 8.41 0.01",
    "Cyclist 0.00 0 1.82 800.0 150.0 840.0 230.0 1.74 0.60 1.76 6.0 1.60 20.0 2.10",
    "Truck 0.00 0 -1.0 100.0 150.0 300.0 250.0 3.0 2.5 10.0 -10.0 1.70 30.0 -1.5",
    "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10",
]


def _write_kitti(root, ids=("000000", "000001"), size=(375, 1242), split="train"):
    """A hand-written KITTI-format directory with small random images and scans."""
    base = root / "training"
    for sub in ("image_2", "image_3", "calib", "label_2", "velodyne"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for fid in ids:
        img = rng.integers(0, 256, size + (3,), dtype=np.uint8)
        Image.fromarray(img).save(base / "image_2" / f"{fid}.png", compress_level=1)
        Image.fromarray(img[:, ::-1]).save(base / "image_3" / f"{fid}.png", compress_level=1)
        (base / "calib" / f"{fid}.txt").write_text(CALIB)
        (base / "label_2" / f"{fid}.txt").write_text("\n".join(LABELS) + "\n")
        pts = np.concatenate(
            [rng.uniform([3, -20, -2], [70, 20, 1], (5000, 3)), rng.random((5000, 1))], 1
        ).astype(np.float32)
        pts.tofile(base / "velodyne" / f"{fid}.bin")
    (root / "ImageSets" / f"{split}.txt").write_text("".join(i + "\n" for i in ids))
    return base


# ---------------------------------------------------------------------------
# hand-written KITTI files
# ---------------------------------------------------------------------------
def test_full_size_sample(tmp_path):
    _write_kitti(tmp_path)
    ds = KittiDataset(tmp_path, "train", load_right=True)
    assert len(ds) == 2 and ds.frame_ids == ["000000", "000001"]
    s = ds[0]
    assert s["image"].shape == (3, 320, 1248) and s["image"].dtype == torch.float32
    assert s["image_raw"].shape == (3, 320, 1248) and s["image_right"].shape == (3, 320, 1248)
    assert s["camera"].crop.tolist() == [55, 0] and s["camera"].input_shape.tolist() == [320, 1242]
    assert s["camera"].image_shape.tolist() == [375, 1242]
    # the crop keeps the bottom rows: raw pixels equal the file's, padding is zero
    img = np.asarray(Image.open(tmp_path / "training" / "image_2" / "000000.png"))
    np.testing.assert_allclose(
        s["image_raw"][:, :, :1242].permute(1, 2, 0).numpy(), img[55:] / 255.0, atol=1e-6
    )
    assert s["image_raw"][:, :, 1242:].abs().max() == 0 and s["image"][:, :, 1242:].abs().max() == 0
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    torch.testing.assert_close((s["image"] * std + mean)[:, :, :1242], s["image_raw"][:, :, :1242])
    # P2 shifted by the crop: same projection minus the offset
    calib = read_calib(tmp_path / "training" / "calib" / "000000.txt")
    pts = np.array([[1.0, 1.5, 20.0], [-4.0, 0.5, 8.0]])
    uv0, _ = project_points(calib.P2, pts)
    uv1, _ = project_points(s["camera"].P2.double().numpy(), pts)
    np.testing.assert_allclose(uv1, uv0 - [0, 55], atol=1e-3)
    assert s["camera"].P3[0, 3] == pytest.approx(calib.P3[0, 3], rel=1e-6)


def test_classes_mapping_and_dontcare(tmp_path):
    _write_kitti(tmp_path)
    s = KittiDataset(tmp_path, "train", load_points=False)[0]
    # Van -> Car, Person_sitting -> Pedestrian, Truck dropped, DontCare as a 2D region
    assert s["gt_names"] == ["Car", "Car", "Pedestrian", "Cyclist"]
    assert s["gt_classes"].tolist() == [1, 1, 2, 3]
    assert s["gt_boxes_cam"].shape == (4, 7)
    anno = read_label_file(tmp_path / "training" / "label_2" / "000000.txt")
    keep = [0, 1, 2, 3]
    cam = np.concatenate([anno["location"], anno["dimensions"], anno["rotation_y"][:, None]], 1)
    np.testing.assert_allclose(s["gt_boxes_cam"].numpy(), cam[keep], rtol=1e-6)
    np.testing.assert_allclose(
        s["gt_boxes_lidar"].numpy(), boxes_cam_to_lidar(cam[keep]), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(s["gt_boxes_2d"].numpy(), anno["bbox"][keep] - [0, 55, 0, 55])
    np.testing.assert_allclose(s["dontcare_boxes_2d"].numpy(), [[503.89, 114.71, 590.61, 135.13]])
    assert s["gt_difficulty"].tolist() == [1, -1, 1, 0]  # heights 26.8, 21.6, 164.9, 80 px
    assert s["gt_occluded"].tolist() == [0, 1, 1, 0]
    # configurable: keep Van as its own class
    ds = KittiDataset(
        tmp_path, "train", classes=("Car", "Van"), class_map={"Van": "Van"}, load_points=False
    )
    assert ds[0]["gt_names"] == ["Car", "Van"] and ds[0]["gt_classes"].tolist() == [1, 2]


def test_points_and_sparse_depth(tmp_path):
    _write_kitti(tmp_path)
    s = KittiDataset(tmp_path, "train")[0]
    pts = np.fromfile(tmp_path / "training" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(s["points"].numpy(), pts)
    calib = read_calib(tmp_path / "training" / "calib" / "000000.txt")
    rect = velo_to_rect(pts, calib.R0_rect, calib.Tr_velo_to_cam)
    np.testing.assert_allclose(s["points_rect"].numpy(), rect, rtol=1e-5, atol=1e-4)
    depth = s["depth"].numpy()
    assert depth.shape == (320, 1248) and (depth > 0).sum() > 500
    assert depth[depth > 0].min() > 2.0 and depth.max() < 59.6
    assert (depth[:, 1242:] == 0).all()
    # every filled pixel holds the nearest point projecting there
    uv, z = project_points(s["camera"].P2.double().numpy(), rect[:, :3])
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
    ok = (z > 2) & (z < 59.6) & (col >= 0) & (col < 1242) & (row >= 0) & (row < 320)
    ref = np.zeros_like(depth)
    for r, c, d in sorted(
        zip(row[ok].astype(int), col[ok].astype(int), z[ok]), key=lambda t: -t[2]
    ):
        ref[r, c] = d
    np.testing.assert_allclose(depth, ref, rtol=1e-6)


def test_sparse_depth_rules():
    P = np.array([[10.0, 0, 5, 0], [0, 10.0, 5, 0], [0, 0, 1, 0]])
    pts = np.array(
        [
            [0.0, 0.0, 10.0],  # pixel (5, 5)
            [0.0, 0.0, 4.0],  # same pixel, nearer: wins
            [0.049, 0.0, 10.0],  # u = 5.049 -> column 5 as well, farther
            [0.051, 0.0, 10.0],  # u = 5.051 -> column 5 (rounds to nearest)
            [0.55, 0.0, 10.0],  # u = 5.55 -> column 6
            [0.0, 0.0, 2.0],  # depth 2: excluded (open interval)
            [0.0, 0.0, 59.6],  # excluded
            [0.0, 0.0, -3.0],  # behind
        ]
    )
    d = sparse_depth_map(pts, P, (8, 8))
    assert d[5, 5] == 4.0 and d[5, 6] == 10.0
    assert (d > 0).sum() == 2
    d = sparse_depth_map(pts, P, (8, 8), valid_shape=(8, 6))
    assert d[5, 6] == 0.0 and d[5, 5] == 4.0


def test_kitti_difficulty():
    bbox = np.array([[0, 0, 10, 50], [0, 0, 10, 30], [0, 0, 10, 30], [0, 0, 10, 20], [0, 0, 1, 41]])
    occ = np.array([0, 0, 2, 0, 3])
    trunc = np.array([0.0, 0.0, 0.4, 0.0, 0.0])
    assert kitti_difficulty(bbox, occ, trunc).tolist() == [0, 1, 2, -1, -1]


def test_collate_batches(tmp_path):
    root = tmp_path / "synth"
    S.make_synthetic(root, frames=4, seed=11, size=(96, 320), workers=1, progress=False)
    cfg = PreprocessConfig(crop_height=64, max_width=256)
    ds = KittiDataset(root, "train", preprocess=cfg, load_right=True)
    ds_val = KittiDataset(root, "val", preprocess=cfg)
    assert len(ds) == 2 and len(ds_val) == 2
    samples = [ds[0], ds[1]]
    assert samples[0]["camera"].crop.tolist() == [32, 32]
    batch = collate_kitti(samples)
    assert batch["image"].shape == (2, 3, 64, 256)
    assert batch["image_right_raw"].shape == (2, 3, 64, 256)
    assert batch["depth"].shape == (2, 64, 256)
    assert batch["camera"].P2.shape == (2, 3, 4) and batch["camera"].scale.tolist() == [1.0, 1.0]
    assert batch["camera"].P3.shape == (2, 3, 4) and batch["camera"].crop.shape == (2, 2)
    n = [s["gt_boxes_cam"].shape[0] for s in samples]
    assert batch["num_gt"].tolist() == n
    assert batch["gt_boxes_cam"].shape == (2, max(n), 7)
    for b in range(2):
        torch.testing.assert_close(batch["gt_boxes_cam"][b, : n[b]], samples[b]["gt_boxes_cam"])
        assert (batch["gt_classes"][b, n[b] :] == 0).all()
        assert batch["gt_mask"][b].sum() == n[b]
        p = samples[b]["points"].shape[0]
        assert batch["num_points"][b] == p and batch["points_mask"][b].sum() == p
        torch.testing.assert_close(batch["points"][b, :p], samples[b]["points"])
    assert batch["frame_id"] == ["000000", "000001"]
    assert batch["gt_names"] == [s["gt_names"] for s in samples]
    # through a DataLoader, B = 2, also from a worker process (the camera pickles)
    for workers in (0, 1):
        loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_kitti,
                                             num_workers=workers)
        (b0,) = list(loader)
        assert b0["image"].shape[0] == 2
        for name in ("P2", "P3", "crop", "scale", "image_shape", "input_shape"):
            torch.testing.assert_close(getattr(b0["camera"], name),
                                       getattr(batch["camera"], name))
    with pytest.raises(ValueError):
        collate_kitti([])


def test_synthetic_labels_through_the_reader(tmp_path):
    root = tmp_path / "synth"
    S.make_synthetic(root, frames=2, seed=4, size=(96, 320), workers=1, progress=False)
    ds = KittiDataset(root, "train", preprocess=PreprocessConfig(crop_height=None, max_width=None))
    s = ds[0]
    assert s["image"].shape == (3, 96, 320) and s["camera"].crop.tolist() == [0, 0]
    fr = S.render_frame(0, seed=4, config=S.SyntheticConfig(size=(96, 320)))
    np.testing.assert_allclose(
        s["image_raw"].permute(1, 2, 0).numpy(), fr.image_2 / 255.0, atol=1e-6
    )
    # the sparse depth agrees with the rendered depth where both exist
    d = s["depth"].numpy()
    m = d > 0
    rel = np.abs(d[m] - fr.depth_2[m]) / d[m]
    assert m.sum() > 300 and np.median(rel) < 0.01


def test_scale_for_waymo_like_sizes(tmp_path):
    _write_kitti(tmp_path, size=(128, 192))
    cfg = PreprocessConfig(scale=0.5, crop_height=48, max_width=80, pad_multiple=32)
    s = KittiDataset(tmp_path, "train", preprocess=cfg)[0]
    # 128 x 192 -> 64 x 96 -> bottom 48 rows, centre 80 columns -> padded 64 x 96
    assert s["camera"].input_shape.tolist() == [48, 80] and s["image"].shape == (3, 64, 96)
    assert s["camera"].crop.tolist() == [16, 8] and s["camera"].scale == 0.5
    calib = read_calib(tmp_path / "training" / "calib" / "000000.txt")
    pts = np.array([[1.0, 1.5, 20.0]])
    uv0, _ = project_points(calib.P2, pts)
    uv1, _ = project_points(s["camera"].P2.double().numpy(), pts)
    np.testing.assert_allclose(uv1, uv0 * 0.5 - [8, 16], atol=1e-3)


# ---------------------------------------------------------------------------
# bad data: errors name the file and the line
# ---------------------------------------------------------------------------
def test_missing_files_are_reported_with_split_line(tmp_path):
    base = _write_kitti(tmp_path, ids=("000000", "000001", "000002"))
    (base / "velodyne" / "000001.bin").unlink()
    with pytest.raises(
        KittiFormatError, match=r"train.txt:2: frame '000001': missing .*000001.bin"
    ):
        KittiDataset(tmp_path, "train")
    KittiDataset(tmp_path, "train", load_points=False)  # the scan is not needed
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n\n000009\n")
    with pytest.raises(KittiFormatError, match=r"train.txt:3: frame '000009'"):
        KittiDataset(tmp_path, "train", load_points=False)
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n000000\n")
    with pytest.raises(KittiFormatError, match=r"train.txt:2: duplicate id"):
        KittiDataset(tmp_path, "train")
    with pytest.raises(KittiFormatError, match=r"val.txt: file not found"):
        KittiDataset(tmp_path, "val")


def test_malformed_calib(tmp_path):
    base = _write_kitti(tmp_path)
    path = base / "calib" / "000000.txt"
    path.write_text(CALIB.replace(P2_LINE, P2_LINE.rsplit(" ", 2)[0]))
    with pytest.raises(KittiFormatError, match=r"000000.txt:3: P2 needs 12 numbers, found 10"):
        KittiDataset(tmp_path, "train")[0]
    path.write_text(CALIB.replace("R0_rect: 9.999239e-01", "R0_rect: abc"))
    with pytest.raises(KittiFormatError, match=r"000000.txt:5: R0_rect: 'abc' is not a number"):
        KittiDataset(tmp_path, "train")[0]
    path.write_text("\n".join(line for line in CALIB.splitlines() if not line.startswith("Tr_v")))
    with pytest.raises(KittiFormatError, match=r"000000.txt: missing Tr_velo_to_cam"):
        KittiDataset(tmp_path, "train")[0]
    path.write_text(CALIB + "garbage line\n")
    with pytest.raises(KittiFormatError, match=r"000000.txt:8: expected 'KEY: values'"):
        KittiDataset(tmp_path, "train")[0]


def test_malformed_labels(tmp_path):
    base = _write_kitti(tmp_path)
    path = base / "label_2" / "000001.txt"
    path.write_text(LABELS[0] + "\n" + LABELS[1][:40] + "\n")  # a truncated file
    ds = KittiDataset(tmp_path, "train", load_points=False)
    ds[0]
    with pytest.raises(KittiFormatError, match=r"000001.txt:2: expected 15 or 16 fields, found 8"):
        ds[1]
    path.write_text(LABELS[0].replace(" 0 ", " 0.5 ", 1) + "\n")
    with pytest.raises(KittiFormatError, match=r"000001.txt:1: occlusion '0.5' is not an integer"):
        ds[1]
    with pytest.raises(KittiFormatError, match=r"<x>:1: detection line without a score"):
        parse_label_lines([LABELS[0]], "<x>", require_score=True)
    anno = parse_label_lines([LABELS[0] + " 0.75", "", "   "], "<x>", require_score=True)
    assert anno["score"].tolist() == [0.75]


def test_truncated_binary_files(tmp_path):
    base = _write_kitti(tmp_path)
    velo = base / "velodyne" / "000000.bin"
    velo.write_bytes(velo.read_bytes()[:-6])
    with pytest.raises(KittiFormatError, match=r"000000.bin: size .* not a multiple of 16"):
        KittiDataset(tmp_path, "train")[0]
    img = base / "image_2" / "000001.png"
    img.write_bytes(img.read_bytes()[:5000])
    with pytest.raises(KittiFormatError, match=r"image_2/000001.png: cannot decode image"):
        KittiDataset(tmp_path, "train")[1]
    img.write_bytes(b"")
    with pytest.raises(KittiFormatError, match=r"000001.png: cannot decode image"):
        KittiDataset(tmp_path, "train")[1]


def test_test_split_without_labels(tmp_path):
    base = tmp_path / "testing"
    _write_kitti(tmp_path, ids=("000005",), split="test")
    (tmp_path / "training").rename(base)
    for p in (base / "label_2").iterdir():
        p.unlink()
    (base / "label_2").rmdir()
    ds = KittiDataset(tmp_path, "test")
    assert not ds.load_labels
    s = ds[0]
    assert s["gt_boxes_cam"].shape == (0, 7) and s["gt_names"] == []
    batch = collate_kitti([s, s])
    assert batch["gt_boxes_cam"].shape == (2, 0, 7) and batch["num_gt"].tolist() == [0, 0]


def test_format_error_pickles_and_crosses_dataloader_workers(tmp_path):
    import pickle

    err = pickle.loads(pickle.dumps(KittiFormatError("a/b.txt", "bad line", 3)))
    assert str(err) == "a/b.txt:3: bad line" and (err.path, err.line) == ("a/b.txt", 3)
    assert str(KittiFormatError("just a message")) == "just a message"
    base = _write_kitti(tmp_path)
    (base / "calib" / "000001.txt").write_text("P2: 1 2 3\n")
    loader = torch.utils.data.DataLoader(
        KittiDataset(tmp_path, "train", load_points=False), batch_size=1, num_workers=1,
        collate_fn=collate_kitti,
    )  # fmt: skip
    with pytest.raises(KittiFormatError, match=r"calib/000001.txt:1: P2 needs 12 numbers"):
        list(loader)


def test_fov_points_keeps_the_points_the_camera_sees(tmp_path):
    _write_kitti(tmp_path)
    full = KittiDataset(tmp_path, "train")[0]
    fov = KittiDataset(tmp_path, "train", preprocess=PreprocessConfig(fov_points=True))[0]
    uv, z = project_points(full["camera"].P2.double().numpy(),
                           full["points_rect"].double().numpy()[:, :3])
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
    keep = (z > 0) & (col >= 0) & (col < 1242) & (row >= 0) & (row < 320)
    assert 0 < keep.sum() < len(keep)
    np.testing.assert_array_equal(fov["points"].numpy(), full["points"].numpy()[keep])
    np.testing.assert_array_equal(fov["points_rect"].numpy(), full["points_rect"].numpy()[keep])
    np.testing.assert_array_equal(fov["depth"].numpy(), full["depth"].numpy())  # same map
