"""Tests of mononerd.geometry: frames, projection, corners and rotated IoU (vs shapely)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from mononerd import geometry as G

P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)


def _random_cam_boxes(rng, n):
    return np.stack(
        [
            rng.uniform(-10, 10, n),
            rng.uniform(1.0, 2.0, n),
            rng.uniform(5, 50, n),
            rng.uniform(0.5, 3, n),
            rng.uniform(0.3, 3, n),
            rng.uniform(0.3, 6, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )


def _shapely_rect(r):
    return Polygon(G.rect_corners(r))


def _shapely_overlap(ra, rb) -> float:
    """Intersection area by shapely with snap rounding to a 1e-12 grid: its default
    floating overlay can fail on nearly collinear edges (e.g. a square inside a rectangle
    with the same centre and yaw came out as two points, area 0)."""
    return _shapely_rect(ra).intersection(_shapely_rect(rb), grid_size=1e-12).area


# ---------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------
def test_box_frame_roundtrip_and_corners():
    rng = np.random.default_rng(0)
    cam = _random_cam_boxes(rng, 50)
    lidar = G.boxes_cam_to_lidar(cam)
    back = G.boxes_lidar_to_cam(lidar)
    np.testing.assert_allclose(back[:, :6], cam[:, :6], atol=1e-12)
    np.testing.assert_allclose(G.wrap_angle(back[:, 6] - cam[:, 6]), 0, atol=1e-12)
    # the same physical corners, in the same order
    c_cam = G.box_corners_cam(cam)
    c_lidar = G.box_corners_lidar(lidar)
    np.testing.assert_allclose(G.cam_to_lidar_points(c_cam), c_lidar, atol=1e-12)
    np.testing.assert_allclose(G.lidar_to_cam_points(c_lidar), c_cam, atol=1e-12)


def test_conventions():
    # ry = 0: length along camera +x, i.e. pseudo-LiDAR -y: heading -pi/2
    box = np.array([1.0, 1.65, 10.0, 1.5, 1.6, 4.0, 0.0])
    c = G.box_corners_cam(box)
    assert np.ptp(c[:, 0]) == pytest.approx(4.0) and np.ptp(c[:, 2]) == pytest.approx(1.6)
    assert c[:4, 1].tolist() == [1.65] * 4 and np.allclose(c[4:, 1], 0.15)
    lidar = G.boxes_cam_to_lidar(box)
    np.testing.assert_allclose(lidar, [10.0, -1.0, -0.9, 4.0, 1.6, 1.5, -np.pi / 2], atol=1e-12)
    # ry = pi/2: length axis (cos, -sin) = -z in the camera frame
    c = G.box_corners_cam(np.array([0, 0, 10, 1, 1, 4, np.pi / 2]))
    assert np.ptp(c[:, 2]) == pytest.approx(4.0)
    # alpha = ry - atan2(x, z)
    assert G.ry_to_alpha(0.3, 0.0, 10.0) == pytest.approx(0.3)
    assert G.ry_to_alpha(0.0, 10.0, 10.0) == pytest.approx(-np.pi / 4)
    a = G.ry_to_alpha(np.array([3.1, -3.1]), np.array([-5.0, 5.0]), np.array([1.0, 1.0]))
    assert np.all((a >= -np.pi) & (a < np.pi))
    np.testing.assert_allclose(G.alpha_to_ry(a, [-5.0, 5.0], [1.0, 1.0]), [3.1, -3.1], atol=1e-12)


def test_velo_rect_roundtrip():
    R0 = np.array(
        [[0.99992, 0.00984, -0.00745], [-0.00987, 0.99994, -0.00428], [0.0074, 0.00435, 0.99996]]
    )
    Tr = np.array(
        [
            [0.0075, -0.99997, -0.0006, -0.004],
            [0.0148, 0.0007, -0.9999, -0.076],
            [0.9999, 0.0075, 0.0148, -0.27],
        ]
    )
    pts = np.random.default_rng(1).normal(size=(20, 4)) * 10
    rect = G.velo_to_rect(pts, R0, Tr)
    assert np.allclose(rect[:, 3], pts[:, 3])
    # velodyne x forward is camera z forward
    assert G.velo_to_rect(np.array([[10.0, 0, 0]]), R0, Tr)[0, 2] > 9.0
    np.testing.assert_allclose(G.rect_to_velo(rect, R0, Tr), pts, atol=1e-9)


def test_project_unproject_and_crop():
    rng = np.random.default_rng(2)
    pts = np.stack([rng.uniform(-10, 10, 30), rng.uniform(-2, 2, 30), rng.uniform(2, 60, 30)], 1)
    uv, depth = G.project_points(P2, pts)
    np.testing.assert_array_equal(depth, pts[:, 2])
    np.testing.assert_allclose(G.unproject_points(P2, uv, depth), pts, atol=1e-9)
    Pc = G.crop_projection(P2, top=55.0, left=7.0)
    uv_c, _ = G.project_points(Pc, pts)
    np.testing.assert_allclose(uv_c, uv - [7.0, 55.0], atol=1e-9)
    Ps = G.crop_projection(P2, top=10.0, left=0.0, scale=0.5)
    np.testing.assert_allclose(G.project_points(Ps, pts)[0], uv * 0.5 - [0.0, 10.0], atol=1e-9)
    # behind the camera: nan
    uv_b, _ = G.project_points(P2, np.array([[0.0, 0.0, -5.0]]))
    assert np.isnan(uv_b).all()


def test_boxes_to_2d():
    box = np.array([[0.0, 1.65, 20.0, 1.5, 1.6, 4.0, 0.3], [30.0, 1.65, 10.0, 1.5, 1.6, 4.0, 0.0]])
    full, ok = G.boxes_to_2d(P2, box)
    uv, _ = G.project_points(P2, G.box_corners_cam(box[0]))
    np.testing.assert_allclose(full[0], [*uv.min(0), *uv.max(0)])
    clipped, ok = G.boxes_to_2d(P2, box, (375, 1242))
    assert ok.tolist() == [True, False]  # the second is right of the image
    behind, ok = G.boxes_to_2d(P2, np.array([0.0, 1.65, 0.5, 1.5, 1.6, 4.0, 0.0]))
    assert not ok and np.isnan(behind).all()


# ---------------------------------------------------------------------------
# 2D IoU
# ---------------------------------------------------------------------------
def test_iou_2d():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 0.0, 15.0, 10.0], [10.0, 0.0, 20.0, 10.0], [2.0, 2.0, 4.0, 4.0]])
    np.testing.assert_allclose(G.iou_2d(a, b), [[50 / 150, 0.0, 4 / 100]])
    np.testing.assert_allclose(G.iou_2d(b, a, criterion="a"), [[0.5], [0.0], [1.0]])
    assert G.iou_2d(np.zeros((3, 0, 4)), np.zeros((3, 2, 4))).shape == (3, 0, 2)


# ---------------------------------------------------------------------------
# rotated IoU
# ---------------------------------------------------------------------------
def test_rect_intersection_matches_shapely():
    rng = np.random.default_rng(3)
    n = 4000
    ra = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.2, 5, n),
                   rng.uniform(0.2, 3, n), rng.uniform(-7, 7, n)], 1)  # fmt: skip
    rb = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.2, 5, n),
                   rng.uniform(0.2, 3, n), rng.uniform(-7, 7, n)], 1)  # fmt: skip
    # include special configurations: shared centres, parallel and perpendicular pairs
    rb[:500, :2] = ra[:500, :2]
    rb[500:1000, 4] = ra[500:1000, 4]
    rb[1000:1500, 4] = ra[1000:1500, 4] + np.pi / 2
    got = G.rect_intersection_paired(ra, rb)
    ref = np.array([_shapely_overlap(a, b) for a, b in zip(ra, rb)])
    np.testing.assert_allclose(got, ref, atol=1e-9)
    assert (got > 0).mean() > 0.5


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(
    st.tuples(
        st.floats(-3, 3), st.floats(-3, 3), st.floats(0.1, 6), st.floats(0.1, 6), st.floats(-4, 4)
    ),
    st.tuples(
        st.floats(-3, 3), st.floats(-3, 3), st.floats(0.1, 6), st.floats(0.1, 6), st.floats(-4, 4)
    ),
)
def test_rect_intersection_property(a, b):
    ra, rb = np.array(a), np.array(b)
    got = float(G.rect_intersection_paired(ra, rb))
    ref = _shapely_overlap(ra, rb)
    # the function's tolerance: points within 1e-9 x the longest side of an edge count
    # as on it, so edges closer than that move the area by up to that x the perimeter
    scale = max(ra[2], ra[3], rb[2], rb[3])
    assert got == pytest.approx(ref, abs=4e-9 * max(1.0, scale * scale))
    assert float(G.rect_intersection_paired(rb, ra)) == pytest.approx(got, abs=1e-9)


def test_rect_intersection_contained_with_shared_edges():
    """A square inside a rectangle with the same centre and yaw (two shared edges): the
    case where shapely's default overlay returns two points."""
    a = np.array([2.5, -1.0, 1.0, 1.0, 1.0625])
    b = np.array([2.5, -1.0, 2.5, 1.0, 1.0625])
    assert float(G.rect_intersection_paired(a, b)) == pytest.approx(1.0, abs=1e-9)
    assert float(G.rect_intersection_paired(b, a)) == pytest.approx(1.0, abs=1e-9)


def test_identical_boxes_have_iou_exactly_one():
    rng = np.random.default_rng(4)
    cam = _random_cam_boxes(rng, 300)
    cam[:50, 6] = np.pi  # headings at and near +-pi
    cam[50:100, 6] = -np.pi
    cam[100:150, 6] = np.pi - 1e-12
    bev, d3 = G.cam_overlaps_paired(cam, cam)
    assert (bev == 1.0).all() and (d3 == 1.0).all()
    lidar = G.boxes_cam_to_lidar(cam)
    assert (np.diagonal(G.iou_bev_lidar(lidar, lidar)) == 1.0).all()
    assert (np.diagonal(G.iou_3d_lidar(lidar, lidar)) == 1.0).all()
    assert (np.diagonal(G.iou_3d_cam(cam, cam)) == 1.0).all()


def test_headings_near_pi_are_the_same_box():
    a = np.array([2.0, 1.6, 20.0, 1.5, 1.6, 4.0, np.pi - 1e-9])
    b = a.copy()
    b[6] = -np.pi + 1e-9
    assert G.iou_bev_cam(a[None], b[None])[0, 0] == pytest.approx(1.0, abs=1e-8)
    b[6] = a[6] - 2 * np.pi
    assert G.iou_3d_cam(a[None], b[None])[0, 0] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("angle", [0.0, 0.3, np.pi / 2, 2.0, np.pi, -np.pi + 1e-7])
def test_touching_boxes_have_iou_zero(angle):
    # b is a shifted by exactly its length (end to end) or its width (side by side)
    l, w = 4.0, 1.6
    c, s = np.cos(angle), np.sin(angle)
    a = np.array([1.0, 2.0, l, w, angle])
    end = np.array([1.0 + l * c, 2.0 + l * s, l, w, angle])
    side = np.array([1.0 - w * s, 2.0 + w * c, l, w, angle])
    assert G.rect_intersection_paired(a, end) == 0.0
    assert G.rect_intersection_paired(a, side) == 0.0
    # corner to corner
    corner = np.array([1.0 + l * c - w * s, 2.0 + l * s + w * c, l, w, angle])
    assert G.rect_intersection_paired(a, corner) == 0.0
    # and a 3D pair stacked on top of each other touches at a face
    box = np.array([0.0, 1.65, 10.0, 1.5, 1.6, 4.0, angle])
    top = box.copy()
    top[1] -= 1.5
    assert G.iou_3d_cam(box[None], top[None])[0, 0] == 0.0
    assert G.iou_bev_cam(box[None], top[None])[0, 0] == 1.0


def test_contained_and_known_overlaps():
    a = np.array([0.0, 0.0, 4.0, 2.0, 0.7])
    inner = np.array([0.1, -0.05, 1.0, 0.5, 1.9])
    assert G.rect_intersection_paired(a, inner) == pytest.approx(0.5, abs=1e-12)
    # a square rotated by 45 degrees inside-out of the same square: octagon
    sq = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    rot = np.array([0.0, 0.0, 2.0, 2.0, np.pi / 4])
    octagon = 8 * (np.sqrt(2) - 1)  # area of the regular octagon with inradius 1
    assert G.rect_intersection_paired(sq, rot) == pytest.approx(octagon, abs=1e-12)
    # half overlap along the length
    b = np.array([2.0, 0.0, 4.0, 2.0, 0.0])
    assert G.rect_intersection_paired(np.array([0.0, 0.0, 4.0, 2.0, 0.0]), b) == pytest.approx(4.0)
    # degenerate sizes
    assert G.rect_intersection_paired(a, np.array([0.0, 0.0, 0.0, 1.0, 0.0])) == 0.0


def test_3d_iou_matches_shapely_and_heights():
    rng = np.random.default_rng(5)
    a = _random_cam_boxes(rng, 400)
    b = a + rng.normal(0, 0.5, a.shape) * [1, 0.3, 1, 0.1, 0.1, 0.3, 1]
    b[:, 3:6] = np.abs(b[:, 3:6]) + 0.1
    bev, d3 = G.cam_overlaps_paired(a, b)
    for i in range(len(a)):
        pa = Polygon(G.box_corners_cam(a[i])[:4][:, [0, 2]])
        pb = Polygon(G.box_corners_cam(b[i])[:4][:, [0, 2]])
        inter = pa.intersection(pb).area
        assert bev[i] == pytest.approx(inter / (pa.area + pb.area - inter), abs=1e-9)
        dh = max(0.0, min(a[i, 1], b[i, 1]) - max(a[i, 1] - a[i, 3], b[i, 1] - b[i, 3]))
        v = inter * dh
        ref = v / (pa.area * a[i, 3] + pb.area * b[i, 3] - v)
        assert d3[i] == pytest.approx(ref, abs=1e-9)
    # the LiDAR-frame functions agree with the camera-frame ones
    la, lb = G.boxes_cam_to_lidar(a), G.boxes_cam_to_lidar(b)
    np.testing.assert_allclose(G._lidar_overlaps_paired(la, lb)[0], bev, atol=1e-9)
    np.testing.assert_allclose(G._lidar_overlaps_paired(la, lb)[1], d3, atol=1e-9)


def test_pairwise_and_batched_shapes():
    rng = np.random.default_rng(6)
    a = _random_cam_boxes(rng, 12).reshape(3, 4, 7)
    b = _random_cam_boxes(rng, 15).reshape(3, 5, 7)
    out = G.iou_3d_cam(a, b)
    assert out.shape == (3, 4, 5)
    for k in range(3):
        for i in range(4):
            for j in range(5):
                assert out[k, i, j] == G.cam_overlaps_paired(a[k, i], b[k, j])[1]
    assert G.iou_bev_cam(np.zeros((0, 7)), b[0]).shape == (0, 5)
    assert G.iou_bev_lidar(G.boxes_cam_to_lidar(a[0]), G.boxes_cam_to_lidar(b[0])).shape == (4, 5)


def test_image_boxes_and_truncation():
    from mononerd.data.kitti_format import KITTI_IMAGE_SHAPE, KITTI_P2
    from mononerd.geometry import boxes_to_2d, image_boxes_and_truncation

    boxes = np.array([[0.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.3],     # inside the image
                      [-7.0, 1.6, 8.0, 1.5, 1.6, 3.9, 0.0],     # cut by the left border
                      [0.0, 1.6, -5.0, 1.5, 1.6, 3.9, 0.0]])    # behind the camera
    clipped, trunc, ok = image_boxes_and_truncation(KITTI_P2, boxes, KITTI_IMAGE_SHAPE)
    full, _ = boxes_to_2d(KITTI_P2, boxes)
    assert ok.tolist() == [True, True, False]
    assert trunc[0] == 0.0 and trunc[2] == 0.0
    area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
    assert 0.0 < trunc[1] < 1.0
    assert np.isclose(trunc[1], 1.0 - area(clipped[1]) / area(full[1]))
    assert clipped[1][0] == 0.0


def test_kitti_constants_are_defined_once():
    from mononerd.data import kitti as D
    from mononerd.data import kitti_format as F
    from mononerd.eval import kitti as E

    assert D.DEFAULT_CLASSES is E.DEFAULT_CLASSES is F.KITTI_CLASSES
    assert E.MIN_HEIGHT is F.MIN_HEIGHT and E.MAX_TRUNCATION is F.MAX_TRUNCATION
    assert E.MAX_OCCLUSION is F.MAX_OCCLUSION


# ---------------------------------------------------------------------------
# the camera value
# ---------------------------------------------------------------------------
def _camera_pair():
    torch = pytest.importorskip("torch")
    P3 = P2.copy()
    P3[0, 3] -= 0.54 * P2[0, 0]
    a = G.Camera.from_preprocessing(G.crop_projection(P2, 55, 0, 1.0),
                                    G.crop_projection(P3, 55, 0, 1.0), 55, 0, 1.0,
                                    (375, 1242), (320, 1242))
    b = G.Camera.from_preprocessing(G.crop_projection(P2, 16, 8, 0.5),
                                    G.crop_projection(P3, 16, 8, 0.5), 16, 8, 0.5,
                                    (375, 1242), (48, 80))
    return torch, a, b


def test_camera_batches_indexes_moves_and_pickles():
    import pickle

    torch, a, b = _camera_pair()
    cams = G.Camera.stack([a, b])
    assert cams.P2.shape == (2, 3, 4) and cams.P3.shape == (2, 3, 4) and len(cams) == 2
    assert cams.crop.tolist() == [[55, 0], [16, 8]] and cams.scale.tolist() == [1.0, 0.5]
    assert cams.input_shape.tolist() == [[320, 1242], [48, 80]]
    one = cams[1]
    for name in G.Camera._FIELDS:
        assert torch.equal(getattr(one, name), getattr(b, name))
    assert len(cams[1:2]) == 1 and torch.equal(cams[1:2].P2[0], b.P2)
    back = pickle.loads(pickle.dumps(cams))
    assert all(torch.equal(getattr(back, n), getattr(cams, n)) for n in G.Camera._FIELDS)
    moved = cams.to("cpu", non_blocking=False)
    assert moved.P2.device.type == "cpu" and moved.crop.dtype == torch.int64
    with pytest.raises(ValueError, match="P3 is set for some frames only"):
        G.Camera.stack([a, G.Camera(a.P2, None, a.crop, a.scale, a.image_shape, a.input_shape)])
    with pytest.raises(ValueError, match="needs P3"):
        G.Camera(cams.P2).projection("right")
    with pytest.raises(ValueError, match="view must be"):
        cams.projection("top")


def test_camera_projection_unprojection_and_original_matrix():
    torch, a, b = _camera_pair()
    cams = G.Camera.stack([a, b])
    # unproject the feature pixels at some depths, project back: the same pixels
    h, w, stride = 3, 4, 4
    depths = torch.tensor([[5.0, 20.0], [8.0, 40.0]])
    for view in ("left", "right"):
        pts = cams.unproject(depths, h, w, stride, view).double()          # [2, 2 h w, 3]
        np.testing.assert_allclose(pts[..., 2].reshape(2, 2, h * w).numpy(),
                                   depths[:, :, None].expand(2, 2, h * w).numpy(), rtol=1e-5)
        P = cams.projection(view).double()
        hom = pts @ P[:, :, :3].transpose(1, 2) + P[:, None, :, 3]
        uv = (hom[..., :2] / hom[..., 2:]).reshape(2, 2, h, w, 2)
        v, u = np.meshgrid(np.arange(h) * stride, np.arange(w) * stride, indexing="ij")
        np.testing.assert_allclose(uv[..., 0].numpy(), np.broadcast_to(u, (2, 2, h, w)), atol=1e-3)
        np.testing.assert_allclose(uv[..., 1].numpy(), np.broadcast_to(v, (2, 2, h, w)), atol=1e-3)
    # project: the homogeneous coordinates of P [X; 1]
    X = torch.tensor([[[1.0, 1.5, 20.0]], [[-4.0, 0.5, 8.0]]])
    uv_np, _ = G.project_points(b.P2.double().numpy(), X[1].double().numpy())
    hom = cams.project(X)
    np.testing.assert_allclose((hom[1, :, :2] / hom[1, :, 2:]).numpy(), uv_np, rtol=1e-5)
    # ray norms: ||M^-1 [u, v, 1]||, z component 1 for KITTI's rectified camera
    rays = cams.pixel_rays(h, w, stride)
    np.testing.assert_allclose(rays[..., 2].numpy(), 1.0, atol=1e-6)
    torch.testing.assert_close(cams.ray_norms(h, w, stride), rays.norm(dim=-1))
    # the original image's matrix: the crop and scale undone
    np.testing.assert_allclose(cams[1].original_projection(), P2, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(G.uncrop_projection(G.crop_projection(P2, 16, 8, 0.5), 16, 8, 0.5),
                               P2, rtol=1e-12, atol=1e-9)
    assert cams[0].original_image_shape() == (375, 1242)
