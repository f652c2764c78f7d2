"""Tests of mononerd.ops.iou_bev / iou_3d / nms_bev against independent geometry (shapely).

shapely's overlay runs with snap rounding to a 1e-12 grid (``grid_size``), as in
tests/test_geometry.py: its default floating overlay can fail on nearly collinear edges.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from mononerd import geometry as G
from mononerd.ops import _ext, backends, iou_3d, iou_bev, nms_bev
from mononerd.ops.boxes import box_intersection_bev

HAS_CPP = backends()["cpp"] and hasattr(_ext.ext(), "boxes_iou")
BACKENDS = ["torch", pytest.param("cpp", marks=pytest.mark.skipif(not HAS_CPP,
                                                                   reason="C++ not built"))]
DTYPES = [torch.float32, torch.float64]
ATOL = {torch.float32: 2e-5, torch.float64: 1e-10}


# --------------------------------------------------------------------------- references


def _poly(box) -> Polygon:
    box = np.asarray(box, dtype=np.float64)
    return Polygon(G.box_corners_lidar(box)[:4, :2])


def _shapely_inter(a, b) -> float:
    return _poly(a).intersection(_poly(b), grid_size=1e-12).area


def _shapely_ious(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise (BEV, 3D) IoU by shapely areas and the height overlap."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    bev = np.zeros((len(a), len(b)))
    d3 = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            inter = _shapely_inter(p, q)
            ua = p[3] * p[4] + q[3] * q[4] - inter
            bev[i, j] = inter / ua if ua > 0 and inter > 0 else 0.0
            h = max(0.0, min(p[2] + p[5] / 2, q[2] + q[5] / 2)
                    - max(p[2] - p[5] / 2, q[2] - q[5] / 2))
            u3 = p[3] * p[4] * p[5] + q[3] * q[4] * q[5] - inter * h
            d3[i, j] = inter * h / u3 if u3 > 0 and inter * h > 0 else 0.0
    return bev, d3


def _random_boxes(rng, n, spread=6.0):
    return np.stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
                     rng.uniform(-1, 1, n), rng.uniform(0.3, 5, n), rng.uniform(0.3, 3, n),
                     rng.uniform(0.5, 2.5, n), rng.uniform(-4, 4, n)], axis=1)


def _clustered(rng, objects, per_object):
    """Detections-like boxes: jittered proposals around a few objects."""
    centres = _random_boxes(rng, objects, spread=30.0)
    boxes = np.repeat(centres, per_object, axis=0)
    n = len(boxes)
    boxes[:, :3] += rng.normal(0, 0.3, (n, 3))
    boxes[:, 3:6] *= rng.uniform(0.85, 1.15, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.15, n)
    return boxes


def _t(x, dtype=torch.float64):
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype)


# --------------------------------------------------------------------------- IoU values


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_random_pairs_match_shapely(backend, dtype):
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 24), _random_boxes(rng, 20)
    bev_ref, d3_ref = _shapely_ious(a, b)
    assert (bev_ref > 0).sum() > 40  # a real mix of overlapping and disjoint pairs
    bev = iou_bev(_t(a, dtype), _t(b, dtype), backend=backend)
    d3 = iou_3d(_t(a, dtype), _t(b, dtype), backend=backend)
    assert bev.shape == (24, 20) and bev.dtype == dtype
    np.testing.assert_allclose(bev.double().numpy(), bev_ref, atol=ATOL[dtype], rtol=0)
    np.testing.assert_allclose(d3.double().numpy(), d3_ref, atol=ATOL[dtype], rtol=0)
    # aligned = the diagonal
    al = iou_3d(_t(a[:20], dtype), _t(b, dtype), aligned=True, backend=backend)
    np.testing.assert_allclose(al.double().numpy(), np.diag(d3_ref[:20]), atol=ATOL[dtype])


def _special_pairs():
    """(name, a, b, expected BEV intersection or None for shapely)."""
    base = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    rot = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.7]

    def moved(box, **kw):
        out = list(box)
        for k, v in kw.items():
            out["x y z dx dy dz h".split().index(k)] = v
        return out

    c, s = math.cos(0.7), math.sin(0.7)
    return [
        ("identical", base, base, 8.0),
        ("identical rotated", rot, rot, 8.0),
        ("rotated 180", base, moved(base, h=math.pi), 8.0),
        ("rotated -180 of rotated", rot, moved(rot, h=0.7 - math.pi), 8.0),
        ("rotated 90", base, moved(base, h=math.pi / 2), 4.0),
        ("square rotated 90", moved(base, dy=4.0), moved(base, dy=4.0, h=math.pi / 2), 16.0),
        ("shared edge", base, moved(base, x=4.0), 0.0),
        ("shared edge rotated", rot, moved(rot, x=4 * c, y=4 * s), 0.0),
        ("shared corner", base, moved(base, x=4.0, y=2.0), 0.0),
        ("corner touches edge", base, moved(base, x=2.0 + math.sqrt(2), dy=2.0, dx=2.0,
                                            h=math.pi / 4), 0.0),
        ("nested concentric", base, moved(base, dx=1.0, dy=1.0, h=0.3), 1.0),
        ("nested shared edges", base, moved(base, x=1.0, dx=2.0), 4.0),
        ("nested square in rect, same yaw", moved(base, h=0.4), moved(base, dx=2.0, h=0.4), 4.0),
        ("disjoint", base, moved(base, x=10.0), 0.0),
        ("disjoint rotated, bounding boxes overlap", moved(base, dy=0.2, h=math.pi / 4),
         moved(base, x=1.2, y=-1.2, dy=0.2, h=math.pi / 4), 0.0),
        ("partial", base, moved(base, x=1.0, y=0.5), 3.0 * 1.5),
        ("partial rotated", base, moved(rot, x=1.0, y=0.5), None),
        ("cross", base, moved(base, h=math.pi / 2, dx=6.0, dy=1.0), 2.0),
        ("zero width", base, moved(base, dy=0.0), 0.0),
        ("zero point", base, moved(base, dx=0.0, dy=0.0), 0.0),
        ("both zero", moved(base, dy=0.0), moved(base, dy=0.0), 0.0),
    ]


SPECIAL = _special_pairs()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_special_cases(backend, dtype):
    a = np.array([p[1] for p in SPECIAL])
    b = np.array([p[2] for p in SPECIAL])
    got = iou_bev(_t(a, dtype), _t(b, dtype), aligned=True, backend=backend).double().numpy()
    got_pair = iou_bev(_t(a, dtype), _t(b, dtype), backend=backend).diagonal().double().numpy()
    for k, (name, p, q, inter) in enumerate(SPECIAL):
        ref_inter = _shapely_inter(p, q)
        if inter is not None:
            assert ref_inter == pytest.approx(inter, abs=1e-9), name  # the case is what it says
        union = p[3] * p[4] + q[3] * q[4] - ref_inter
        ref = ref_inter / union if union > 0 else 0.0
        assert got[k] == pytest.approx(ref, abs=ATOL[dtype] * 10), name
        assert got_pair[k] == pytest.approx(got[k], abs=1e-12), name
    exact = {"identical": 1.0, "identical rotated": 1.0, "both zero": 0.0, "zero point": 0.0,
             "disjoint": 0.0, "shared edge": 0.0, "shared corner": 0.0}
    for k, (name, *_rest) in enumerate(SPECIAL):
        if name in exact:
            assert got[k] == exact[name], name


@pytest.mark.parametrize("backend", BACKENDS)
def test_vertical_overlap_3d(backend):
    base = [0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.3]
    cases = [  # (z, dz) of b, expected 3D IoU
        ((0.0, 2.0), 1.0),
        ((3.0, 2.0), 0.0),   # above, disjoint
        ((2.0, 2.0), 0.0),   # touching faces
        ((1.0, 2.0), 1.0 / 3.0),
        ((0.0, 1.0), 0.5),   # nested vertically
        ((0.0, 0.0), 0.0),   # flat box
    ]
    a = _t([base] * len(cases))
    b = _t([base[:2] + [z] + base[3:5] + [dz] + base[6:] for (z, dz), _ in cases])
    got = iou_3d(a, b, aligned=True, backend=backend)
    np.testing.assert_allclose(got.numpy(), [e for _, e in cases], atol=1e-12)
    # BEV ignores z entirely
    np.testing.assert_allclose(iou_bev(a, b, aligned=True, backend=backend).numpy(), 1.0)


def test_matches_geometry_module():
    rng = np.random.default_rng(1)
    a, b = _random_boxes(rng, 30), _random_boxes(rng, 25)
    np.testing.assert_allclose(iou_bev(_t(a), _t(b), backend="torch").numpy(),
                               G.iou_bev_lidar(a, b), atol=1e-9)
    np.testing.assert_allclose(iou_3d(_t(a), _t(b), backend="torch").numpy(),
                               G.iou_3d_lidar(a, b), atol=1e-9)


@pytest.mark.skipif(not HAS_CPP, reason="C++ not built")
@pytest.mark.parametrize("dtype", DTYPES)
def test_cpp_matches_torch(dtype):
    rng = np.random.default_rng(2)
    a = _t(_clustered(rng, 12, 25), dtype)
    b = _t(_clustered(rng, 12, 20), dtype)
    b[: a.shape[0] // 4] = a[: a.shape[0] // 4]  # identical pairs too
    tol = 1e-12 if dtype == torch.float64 else 3e-5
    for fn in (iou_bev, iou_3d):
        ref = fn(a, b, backend="torch")
        got = fn(a, b, backend="cpp")
        assert got.dtype == dtype and (ref > 0).sum() > 100
        torch.testing.assert_close(got, ref, atol=tol, rtol=0)
        torch.testing.assert_close(fn(a, b), got, atol=0, rtol=0)  # auto = cpp on CPU
        m = min(a.shape[0], b.shape[0])
        torch.testing.assert_close(fn(a[:m], b[:m], aligned=True, backend="cpp"),
                                   got[:m, :m].diagonal(), atol=tol, rtol=0)
    # float32 against float64
    if dtype == torch.float32:
        torch.testing.assert_close(iou_3d(a, b).double(), iou_3d(a.double(), b.double()),
                                   atol=3e-5, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_and_non_contiguous(backend):
    a = _t(_random_boxes(np.random.default_rng(3), 6))
    e = a[:0]
    assert iou_bev(e, a, backend=backend).shape == (0, 6)
    assert iou_3d(a, e, backend=backend).shape == (6, 0)
    assert iou_3d(e, e, aligned=True, backend=backend).shape == (0,)
    wide = torch.zeros(6, 9, dtype=torch.float64)
    wide[:, 1:8] = a
    nc = wide[:, 1:8]
    assert not nc.is_contiguous()
    torch.testing.assert_close(iou_3d(nc, a.flip(0), backend=backend),
                               iou_3d(a, a.flip(0), backend="torch"))


def test_intersection_symmetry():
    rng = np.random.default_rng(4)
    a, b = _t(_random_boxes(rng, 200, 2.0)), _t(_random_boxes(rng, 200, 2.0))
    torch.testing.assert_close(box_intersection_bev(a, b), box_intersection_bev(b, a),
                               atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- gradients


def test_iou_3d_gradcheck():
    rng = np.random.default_rng(5)
    a = _random_boxes(rng, 5, spread=0.8)
    b = a + rng.normal(0, 0.4, a.shape) * np.array([1, 1, 0.3, 0.3, 0.3, 0.2, 0.5])
    b[:, 3:6] = np.abs(b[:, 3:6])
    ta = _t(a).requires_grad_()
    tb = _t(b).requires_grad_()
    assert (iou_3d(ta, tb, aligned=True) > 0.01).all()  # all overlap
    assert torch.autograd.gradcheck(lambda x, y: iou_3d(x, y, aligned=True), (ta, tb),
                                    eps=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(lambda x, y: iou_3d(x, y), (ta[:3], tb), eps=1e-6,
                                    atol=1e-7)
    assert torch.autograd.gradcheck(lambda x, y: iou_bev(x, y, aligned=True), (ta, tb),
                                    eps=1e-6, atol=1e-7)


def test_gradient_values_and_backend_choice():
    # identical yaw, offset along x: IoU_bev = (4 - t) / (4 + t) for boxes 4 x 2
    a = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([[1.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    out = iou_3d(a, b, aligned=True, backend="cpp" if HAS_CPP else "torch")
    assert out.requires_grad  # a differentiable call runs the torch path
    (g,) = torch.autograd.grad(out.sum(), b)
    assert out.item() == pytest.approx(3 / 5)
    assert g[0, 0].item() == pytest.approx(-8 / 25)  # d/dt (4 - t) / (4 + t) at t = 1
    with torch.no_grad():
        assert not iou_3d(a, b, aligned=True).requires_grad


# --------------------------------------------------------------------------- NMS


def _greedy_reference(boxes: np.ndarray, scores: np.ndarray, thr: float, iou) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        if all(iou(boxes[i], boxes[k]) <= thr for k in keep):
            keep.append(i)
    return keep


def _shapely_iou(p, q) -> float:
    inter = _shapely_inter(p, q)
    union = p[3] * p[4] + q[3] * q[4] - inter
    return inter / union if union > 0 and inter > 0 else 0.0


def _aligned_iou(p, q) -> float:  # torchvision.ops.box_iou on the axis-aligned footprints
    x1, x2 = max(p[0] - p[3] / 2, q[0] - q[3] / 2), min(p[0] + p[3] / 2, q[0] + q[3] / 2)
    y1, y2 = max(p[1] - p[4] / 2, q[1] - q[4] / 2), min(p[1] + p[4] / 2, q[1] + q[4] / 2)
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return inter / (p[3] * p[4] + q[3] * q[4] - inter)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_nms_matches_greedy_shapely(backend, dtype):
    rng = np.random.default_rng(6)
    boxes = _clustered(rng, 6, 12)
    scores = rng.uniform(0, 1, len(boxes))
    tb = _t(boxes, dtype)
    for thr in (0.1, 0.5):
        keep = nms_bev(tb, torch.tensor(scores, dtype=dtype), thr, backend=backend)
        assert keep.dtype == torch.int64
        # the reference sees the boxes the op sees (float32 rounding)
        ref = _greedy_reference(tb.double().numpy(), scores.astype(np.float32 if dtype ==
                                torch.float32 else np.float64), thr, _shapely_iou)
        assert keep.tolist() == ref
        assert 6 <= len(ref) < len(boxes)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nms_axis_aligned_like_torchvision(backend):
    rng = np.random.default_rng(7)
    boxes = _clustered(rng, 8, 10)
    boxes[:, 6] = rng.choice([0.0, math.pi], len(boxes))  # axis-aligned (180 deg: same box)
    scores = rng.uniform(0, 1, len(boxes))
    keep = nms_bev(_t(boxes), _t(scores), 0.3, backend=backend)
    assert keep.tolist() == _greedy_reference(boxes, scores, 0.3, _aligned_iou)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nms_ties_empty_and_thresholds(backend):
    box = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.2]
    boxes = _t([box, [10.0] + box[1:], box, box])
    scores = torch.tensor([0.5, 0.5, 0.9, 0.5])
    # equal scores: lower index first; 2 suppresses 0 and 3 (identical, IoU 1 > 0.5)
    assert nms_bev(boxes, scores, 0.5, backend=backend).tolist() == [2, 1]
    assert nms_bev(boxes, scores, 1.0, backend=backend).tolist() == [2, 0, 1, 3]
    assert nms_bev(boxes, torch.zeros(4), 0.0, backend=backend).tolist() == [0, 1]
    empty = nms_bev(boxes[:0], scores[:0], 0.5, backend=backend)
    assert empty.dtype == torch.int64 and empty.shape == (0,)
    # zero-size boxes overlap nothing: all kept
    flat = boxes.clone()
    flat[:, 4] = 0.0
    assert nms_bev(flat, scores, 0.0, backend=backend).tolist() == [2, 0, 1, 3]


@pytest.mark.skipif(not HAS_CPP, reason="C++ not built")
def test_nms_cpp_matches_torch_large():
    rng = np.random.default_rng(8)
    boxes = _t(_clustered(rng, 40, 20), torch.float32)
    scores = torch.rand(boxes.shape[0], generator=torch.Generator().manual_seed(0))
    for thr in (0.2, 0.6):
        ref = nms_bev(boxes, scores, thr, backend="torch")
        assert torch.equal(nms_bev(boxes, scores, thr, backend="cpp"), ref)
        assert torch.equal(nms_bev(boxes.double(), scores.double(), thr), ref)


# --------------------------------------------------------------------------- bad inputs


def test_bad_inputs():
    a = torch.zeros(3, 7)
    a[:, 3:6] = 1.0
    with pytest.raises(ValueError, match=r"iou_bev: a must have shape \[N, 7\]"):
        iou_bev(a[:, :6], a)
    with pytest.raises(ValueError, match=r"iou_3d: b must have shape \[N, 7\]"):
        iou_3d(a, a[None])
    with pytest.raises(TypeError, match="iou_bev: a must be a torch.Tensor"):
        iou_bev(a.numpy(), a)
    with pytest.raises(TypeError, match="iou_bev: a must be float32 or float64"):
        iou_bev(a.long(), a)
    with pytest.raises(TypeError, match="iou_3d: b must have dtype torch.float32"):
        iou_3d(a, a.double())
    with pytest.raises(ValueError, match="aligned=True"):
        iou_bev(a, a[:2], aligned=True)
    with pytest.raises(TypeError, match="aligned must be a bool"):
        iou_bev(a, a, aligned=1)
    with pytest.raises(ValueError, match="backend must be one of"):
        iou_bev(a, a, backend="triton")
    bad = a.clone()
    bad[1, 4] = -1.0
    with pytest.raises(ValueError, match=r"iou_3d: b must have sizes dx, dy, dz >= 0"):
        iou_3d(a, bad)
    bad = a.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="iou_bev: a must be finite"):
        iou_bev(bad, a)
    s = torch.ones(3)
    with pytest.raises(ValueError, match=r"nms_bev: boxes must have shape \[N, 7\]"):
        nms_bev(a[:, :5], s, 0.5)
    with pytest.raises(ValueError, match=r"nms_bev: scores must have shape \[N\] = \[3\]"):
        nms_bev(a, s[:2], 0.5)
    with pytest.raises(TypeError, match="nms_bev: scores must be float32 or float64"):
        nms_bev(a, s.long(), 0.5)
    with pytest.raises(ValueError, match="nms_bev: iou_threshold must be a number in"):
        nms_bev(a, s, 1.5)
    with pytest.raises(TypeError, match="nms_bev: iou_threshold must be a number in"):
        nms_bev(a, s, "0.5")
    with pytest.raises(ValueError, match="nms_bev: scores must be finite"):
        nms_bev(a, torch.tensor([1.0, float("nan"), 0.0]), 0.5)
    if HAS_CPP:
        with pytest.raises(ValueError, match="backend 'cpp' needs CPU tensors"):
            iou_bev(a.to("meta"), a.to("meta"), backend="cpp")
