r"""Rotated 3D-box overlaps and rotated NMS (OpenPCDet's ``iou3d_nms``, device-agnostic).

Boxes are ``[N, 7] = (x, y, z, dx, dy, dz, heading)`` in the pseudo-LiDAR frame (x
forward, y left, z up): (x, y, z) is the box centre (z at mid-height), (dx, dy, dz) the
sizes along the box's own length, width and height axes, and the length axis points along
``(cos heading, sin heading)``. This is :func:`mononerd.geometry.bev_rect_lidar`'s
convention (there ``(x, y, z, l, w, h, heading)``); the footprint corners are those of
:func:`mononerd.geometry.box_corners_lidar`.

Definitions (the ``"torch"`` path below is exactly this):

- BEV intersection ``I(a, b)``: area of the intersection of the two rotated footprints.
  It is computed in a's frame, where a is the axis-aligned rectangle
  ``|u| <= dx_a/2, |v| <= dy_a/2``: b's four corners (counter-clockwise) are clipped by
  a's four edge half-planes in turn (Sutherland-Hodgman). A clipped polygon is kept in a
  fixed number of slots (4, 5, 6, 7, 8: clipping a convex K-gon by a half-plane leaves at
  most K + 1 vertices); the slots past its vertex count repeat its first vertex, which
  only adds zero-length edges, so the whole batch is clipped with tensor ops and no loop
  over pairs. The area is the shoelace sum of the final 8 slots. Points on an edge count
  as inside, so boxes that share an edge or a corner give ``I = 0``.
- ``iou_bev = I / (A_a + A_b - I)`` with ``A = dx dy``.
- ``iou_3d = I h / (V_a + V_b - I h)`` with the vertical overlap
  ``h = max(0, min(top_a, top_b) - max(bot_a, bot_b))``, ``bot = z - dz/2``,
  ``top = bot + dz`` and ``V = dx dy (top - bot)`` (the same height expression as ``h``,
  so identical boxes give exactly 1).
- Either IoU is 0 where its union is 0 (two zero-size boxes) and is clamped to [0, 1].
- ``nms_bev``: sort by score, descending; ties keep the lower index first (a stable
  sort); take the best remaining box and drop every remaining box whose ``iou_bev`` with
  it is ``> iou_threshold``; repeat. The kept indices come back in that order (the
  contract of ``torchvision.ops.nms``, with rotated boxes).

Inputs must be finite with sizes ``dx, dy, dz >= 0``: anything else raises ValueError
(one host synchronisation per call; skipped under ``torch.compile``). Zero sizes are
allowed: a zero-area box overlaps nothing (IoU 0). Headings may be any real number.

Backends: ``"cpp"`` (``csrc/boxes``: one pair at a time, the same clipping in float64
whatever the input dtype, and an axis-aligned bounding-box rejection test before it;
``nms_bev`` computes each IoU on demand, no N x N matrix), ``"torch"`` (the batched
reference, any device; it computes the exact intersection only for the pairs whose
axis-aligned bounding boxes overlap), ``"auto"`` (cpp for CPU tensors when the extension
is built, torch otherwise).

Gradients: ``iou_bev`` and ``iou_3d`` are differentiable in both arguments (all seven
columns) wherever the IoU is differentiable; the gradient is autograd's, through the
torch path. A call that needs a gradient (grad mode on and an input with
``requires_grad``) therefore always runs the torch path, whatever ``backend`` says (the
C++ kernel has no backward). Where boxes touch or an edge passes through a corner the IoU
is only piecewise differentiable and autograd returns one of the one-sided gradients.

Relation to :mod:`mononerd.geometry`: the KITTI evaluator's numpy rectangle intersection
(:func:`mononerd.geometry.rect_intersection_paired`) is a different algorithm (convex hull
of corner and crossing candidates, with its own snapping contract) that must run without
torch; this module has one algorithm, written once in torch (this file) and once in C++
(``csrc/boxes/boxes_cpu.cpp``, statement for statement the same clipping). The tests
check all of them against shapely and against each other.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
from torch import Tensor

from mononerd.ops import _ext
from mononerd.ops._checks import check_dims, check_tensor

__all__ = ["box_intersection_bev", "iou_bev", "iou_3d", "nms_bev"]

BOX_BACKENDS = ("auto", "torch", "cpp")
_SHAPE = "[N, 7] = (x, y, z, dx, dy, dz, heading)"
# Pairs clipped per batch by the torch path (bounds the temporaries, ~2 kB per pair
# with autograd's saved tensors).
_CHUNK = 1 << 16
# Rows of the [rows, M] bounding-box test per batch in the torch path.
_TEST_ELEMS = 1 << 22

# Local (length, width) signs of the footprint corners, counter-clockwise (as geometry._FOOT).
_FOOT_L = (0.5, -0.5, -0.5, 0.5)
_FOOT_W = (0.5, 0.5, -0.5, -0.5)


# --------------------------------------------------------------------------- torch reference


def _clip(u: Tensor, v: Tensor, lim: Tensor, sign: float) -> tuple[Tensor, Tensor]:
    """Clip padded polygons (u, v) [P, K] by the half-plane ``sign * u <= lim`` [P].

    Returns the clipped polygons in K + 1 slots, in the same padded form (slots past the
    vertex count repeat the first vertex; an empty result repeats an arbitrary point).
    """
    P, K = u.shape
    lim = lim[:, None]
    d = lim - sign * u  # >= 0: inside
    vn, dn = v.roll(-1, 1), d.roll(-1, 1)
    inside, inside_n = d >= 0, dn >= 0
    cross = inside != inside_n  # then d != dn
    t = d / torch.where(cross, d - dn, torch.ones_like(d))
    t = torch.where(cross, t, torch.zeros_like(t))
    cu = (sign * lim).expand(P, K)  # the crossing lies on the line u = sign * lim
    cv = v + t * (vn - v)
    # candidates in polygon order: vertex i (if inside), then the crossing on edge i
    cand_u = torch.stack([u, cu], dim=2).reshape(P, 2 * K)
    cand_v = torch.stack([v, cv], dim=2).reshape(P, 2 * K)
    valid = torch.stack([inside, cross], dim=2).reshape(P, 2 * K)
    order = torch.sort((~valid).to(torch.int8), dim=1, stable=True).indices[:, : K + 1]
    cand_u, cand_v = cand_u.gather(1, order), cand_v.gather(1, order)
    count = valid.sum(dim=1, keepdim=True)
    pad = torch.arange(K + 1, device=u.device) >= count
    return (torch.where(pad, cand_u[:, :1], cand_u), torch.where(pad, cand_v[:, :1], cand_v))


def box_intersection_bev(a: Tensor, b: Tensor) -> Tensor:
    """BEV intersection areas [P] of paired boxes ``a, b [P, 7]`` (validated inputs).

    The readable definition (see the module docstring); differentiable by autograd.
    """
    ha, hb = a[:, 6], b[:, 6]
    ax, ay = 0.5 * a[:, 3], 0.5 * a[:, 4]
    ca, sa = torch.cos(ha), torch.sin(ha)
    tx, ty = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    cx, cy = ca * tx + sa * ty, -sa * tx + ca * ty  # b's centre in a's frame
    phi = hb - ha
    cp, sp = torch.cos(phi)[:, None], torch.sin(phi)[:, None]
    foot_l = torch.tensor(_FOOT_L, dtype=a.dtype, device=a.device)
    foot_w = torch.tensor(_FOOT_W, dtype=a.dtype, device=a.device)
    lx, ly = foot_l * b[:, 3, None], foot_w * b[:, 4, None]  # [P, 4]
    u = cx[:, None] + cp * lx - sp * ly
    v = cy[:, None] + sp * lx + cp * ly
    u, v = _clip(u, v, ax, 1.0)
    u, v = _clip(u, v, ax, -1.0)
    v, u = _clip(v, u, ay, 1.0)
    v, u = _clip(v, u, ay, -1.0)
    area = 0.5 * (u * v.roll(-1, 1) - v * u.roll(-1, 1)).sum(dim=1)
    return area.clamp_min(0.0)


def _aabb(boxes: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Axis-aligned bounding box (xmin, xmax, ymin, ymax) of each footprint [N]."""
    c, s = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    ex = 0.5 * (c * boxes[:, 3] + s * boxes[:, 4])
    ey = 0.5 * (s * boxes[:, 3] + c * boxes[:, 4])
    return boxes[:, 0] - ex, boxes[:, 0] + ex, boxes[:, 1] - ey, boxes[:, 1] + ey


def _candidate_pairs(a: Tensor, b: Tensor, upper: bool = False) -> tuple[Tensor, Tensor]:
    """Index pairs (i, j) whose footprints' bounding boxes overlap or touch (i < j if upper).

    The other pairs have no intersection of positive area (the rejection test)."""
    with torch.no_grad():
        axn, axx, ayn, ayx = _aabb(a)
        bxn, bxx, byn, byx = _aabb(b)
        N, M = a.shape[0], b.shape[0]
        rows = max(1, _TEST_ELEMS // max(M, 1))
        ii, jj = [], []
        for r0 in range(0, N, rows):
            r = slice(r0, min(N, r0 + rows))
            hit = ((axn[r, None] <= bxx) & (bxn <= axx[r, None])
                   & (ayn[r, None] <= byx) & (byn <= ayx[r, None]))
            if upper:
                hit &= (torch.arange(r.start, r.stop, device=a.device)[:, None]
                        < torch.arange(M, device=a.device))
            i, j = hit.nonzero(as_tuple=True)
            ii.append(i + r0)
            jj.append(j)
        if not ii:
            empty = torch.zeros(0, dtype=torch.long, device=a.device)
            return empty, empty
        return torch.cat(ii), torch.cat(jj)


def _intersections_at(a: Tensor, b: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """BEV intersection of the pairs (a[i], b[j]), clipped in batches of _CHUNK pairs."""
    parts = [box_intersection_bev(a[i[k:k + _CHUNK]], b[j[k:k + _CHUNK]])
             for k in range(0, i.numel(), _CHUNK)]
    return torch.cat(parts) if parts else a.new_zeros(0)


def _iou_from(inter: Tensor, a: Tensor, b: Tensor, three_d: bool) -> Tensor:
    """IoU from the BEV intersection; ``a``, ``b`` broadcast against ``inter``."""
    area_a, area_b = a[..., 3] * a[..., 4], b[..., 3] * b[..., 4]
    if three_d:
        bot_a, bot_b = a[..., 2] - 0.5 * a[..., 5], b[..., 2] - 0.5 * b[..., 5]
        top_a, top_b = bot_a + a[..., 5], bot_b + b[..., 5]
        h = (torch.minimum(top_a, top_b) - torch.maximum(bot_a, bot_b)).clamp_min(0.0)
        inter = inter * h
        area_a, area_b = area_a * (top_a - bot_a), area_b * (top_b - bot_b)
    union = area_a + area_b - inter
    ok = union > 0
    iou = inter / torch.where(ok, union, torch.ones_like(union))
    return torch.where(ok, iou, torch.zeros_like(iou)).clamp(0.0, 1.0)


def iou_reference(a: Tensor, b: Tensor, aligned: bool = False, three_d: bool = False) -> Tensor:
    """The torch path of :func:`iou_bev` (``three_d=False``) and :func:`iou_3d`."""
    N, M = a.shape[0], b.shape[0]
    if aligned:
        i, j = _candidate_pairs_aligned(a, b)
        inter = a.new_zeros(N).index_put((i,), _intersections_at(a, b, i, j))
        return _iou_from(inter, a, b, three_d)
    i, j = _candidate_pairs(a, b)
    flat = a.new_zeros(N * M).index_put((i * M + j,), _intersections_at(a, b, i, j))
    return _iou_from(flat.reshape(N, M), a[:, None, :], b[None, :, :], three_d)


def _candidate_pairs_aligned(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    with torch.no_grad():
        axn, axx, ayn, ayx = _aabb(a)
        bxn, bxx, byn, byx = _aabb(b)
        hit = (axn <= bxx) & (bxn <= axx) & (ayn <= byx) & (byn <= ayx)
        i = hit.nonzero(as_tuple=True)[0]
    return i, i


def nms_bev_reference(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """The torch path of :func:`nms_bev`: IoU of the candidate pairs, then the greedy pass
    on the host over the sparse list of pairs above the threshold."""
    N = boxes.shape[0]
    order = torch.sort(scores, descending=True, stable=True).indices
    sb = boxes[order]
    i, j = _candidate_pairs(sb, sb, upper=True)
    inter = _intersections_at(sb, sb, i, j)
    iou = _iou_from(inter, sb[i], sb[j], False)
    over = iou > iou_threshold
    ii = i[over].cpu().numpy()
    jj = j[over].cpu().numpy()
    perm = np.argsort(ii, kind="stable")
    ii, jj = ii[perm], jj[perm]
    starts = np.searchsorted(ii, np.arange(N + 1))
    removed = np.zeros(N, dtype=bool)
    keep = []
    for k in range(N):
        if removed[k]:
            continue
        keep.append(k)
        removed[jj[starts[k]:starts[k + 1]]] = True
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


# --------------------------------------------------------------------------- C++ custom ops


@torch.library.custom_op("mononerd::boxes_iou", mutates_args=())
def _cpp_iou(a: Tensor, b: Tensor, aligned: bool, three_d: bool) -> Tensor:
    shape = (a.shape[0],) if aligned else (a.shape[0], b.shape[0])
    out = a.new_empty(shape)
    if out.numel() == 0:
        return out
    _ext.ext().boxes_iou(_ext.as_array(a), _ext.as_array(b), _ext.as_array(out), aligned,
                         three_d, _ext.num_threads())
    return out


@_cpp_iou.register_fake
def _(a, b, aligned, three_d):
    return a.new_empty((a.shape[0],) if aligned else (a.shape[0], b.shape[0]))


@torch.library.custom_op("mononerd::boxes_nms_bev", mutates_args=())
def _cpp_nms(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long)
    keep = _ext.ext().boxes_nms_bev(_ext.as_array(boxes), _ext.as_array(scores),
                                    float(iou_threshold), _ext.num_threads())
    return torch.from_numpy(keep)


@_cpp_nms.register_fake
def _(boxes, scores, iou_threshold):
    n = torch.library.get_ctx().new_dynamic_size()
    return boxes.new_empty((n,), dtype=torch.long)


# --------------------------------------------------------------------------- validation


def _check_boxes(op: str, name: str, x: object, *, dtype=None, device=None) -> Tensor:
    x = check_tensor(op, name, x, 2, _SHAPE, dtype=dtype, device=device)
    check_dims(op, name, x, (None, 7), _SHAPE)
    return x


def _check_values(op: str, **boxes: Tensor) -> None:
    """Finite values and sizes >= 0 (one host sync for all arguments; skipped when compiling)."""
    if torch.compiler.is_compiling():
        return
    items = [(k, v) for k, v in boxes.items() if v.numel() > 0 and v.device.type != "meta"]
    if not items:
        return
    flags = torch.stack([torch.stack([torch.isfinite(v).all(), (v[:, 3:6] >= 0).all()])
                         for _, v in items]).cpu()
    for (name, v), (finite, sizes) in zip(items, flags.tolist()):
        if not finite:
            raise ValueError(f"{op}: {name} must be finite (no NaN or inf), got non-finite "
                             f"values in {name} of shape {tuple(v.shape)}")
        if not sizes:
            raise ValueError(f"{op}: {name} must have sizes dx, dy, dz >= 0 (columns 3-5 of "
                             f"{_SHAPE}), got a negative size")


def _resolve(op: str, backend: object, device: torch.device, needs_grad: bool) -> str:
    if not isinstance(backend, str) or backend not in BOX_BACKENDS:
        raise ValueError(f"{op}: backend must be one of {BOX_BACKENDS}, got {backend!r}")
    resolved = _ext.resolve_backend(backend, device, op)
    if resolved == "triton":  # "auto" on CUDA: these ops have no Triton kernel
        resolved = "torch"
    if resolved == "cpp" and not hasattr(_ext.ext(), "boxes_iou"):  # a build older than this
        if backend == "cpp":
            raise RuntimeError(f"{op}: the C++ extension predates csrc/boxes; rebuild it "
                               f"(python setup.py build_ext --inplace)")
        resolved = "torch"
    return "torch" if needs_grad else resolved


def _iou(op: str, a: object, b: object, aligned: object, backend: object,
         three_d: bool) -> Tensor:
    a = _check_boxes(op, "a", a)
    b = _check_boxes(op, "b", b, dtype=a.dtype, device=a.device)
    if not isinstance(aligned, bool):
        raise TypeError(f"{op}: aligned must be a bool, got {type(aligned).__name__}")
    if aligned and a.shape[0] != b.shape[0]:
        raise ValueError(f"{op}: with aligned=True, a [N, 7] and b [N, 7] must have the same "
                         f"N, got {a.shape[0]} and {b.shape[0]}")
    _check_values(op, a=a, b=b)
    needs_grad = torch.is_grad_enabled() and (a.requires_grad or b.requires_grad)
    be = _resolve(op, backend, a.device, needs_grad)
    if be == "torch":
        return iou_reference(a, b, aligned, three_d)
    return _cpp_iou(a.detach().contiguous(), b.detach().contiguous(), aligned, three_d)


# --------------------------------------------------------------------------- public ops


def iou_bev(a: Tensor, b: Tensor, *, aligned: bool = False, backend: str = "auto") -> Tensor:
    """Rotated bird's-eye-view IoU of boxes ``(x, y, z, dx, dy, dz, heading)``.

    Args:
        a: [N, 7] boxes, float32 or float64, any device.
        b: [M, 7] boxes, same dtype and device.
        aligned: False: all pairs, [N, M]; True: a[i] with b[i], [N] (needs M = N).
        backend: "auto", "torch" or "cpp".

    Returns:
        IoU of the footprints in [0, 1] (z and dz are ignored), dtype of the inputs;
        differentiable in ``a`` and ``b``. See the module docstring for the definition,
        the input checks and which path runs.
    """
    return _iou("iou_bev", a, b, aligned, backend, three_d=False)


def iou_3d(a: Tensor, b: Tensor, *, aligned: bool = False, backend: str = "auto") -> Tensor:
    """3D IoU of boxes ``(x, y, z, dx, dy, dz, heading)`` (rotated about z only).

    ``I_bev * h / (V_a + V_b - I_bev * h)`` with ``h`` the overlap of the vertical extents
    ``z +- dz/2``. Arguments and result as in :func:`iou_bev`; differentiable in ``a`` and
    ``b`` (exact gradient, by autograd through the torch path), e.g. for a 3D IoU loss
    ``1 - iou_3d(pred, target, aligned=True)``.
    """
    return _iou("iou_3d", a, b, aligned, backend, three_d=True)


def nms_bev(boxes: Tensor, scores: Tensor, iou_threshold: float, *,
            backend: str = "auto") -> Tensor:
    """Greedy rotated non-maximum suppression in bird's-eye view.

    Args:
        boxes: [N, 7] boxes ``(x, y, z, dx, dy, dz, heading)`` (only the footprint is used).
        scores: [N] scores, float32 or float64 (may differ from ``boxes``' dtype), finite,
            same device.
        iou_threshold: a box is dropped when its :func:`iou_bev` with a kept, higher-ranked
            box is ``> iou_threshold``; a number in [0, 1].
        backend: "auto", "torch" or "cpp".

    Returns:
        int64 [K] indices of the kept boxes in descending score order (equal scores: lower
        index first), on the device of ``boxes``; empty for N = 0.
    """
    op = "nms_bev"
    boxes = _check_boxes(op, "boxes", boxes)
    N = boxes.shape[0]
    scores = check_tensor(op, "scores", scores, 1, "[N]", device=boxes.device)
    check_dims(op, "scores", scores, (N,), f"[N] = [{N}] (one score per box)")
    if (not isinstance(iou_threshold, numbers.Real) or isinstance(iou_threshold, bool)):
        raise TypeError(f"{op}: iou_threshold must be a number in [0, 1], got "
                        f"{type(iou_threshold).__name__}")
    thr = float(iou_threshold)
    if not (math.isfinite(thr) and 0.0 <= thr <= 1.0):
        raise ValueError(f"{op}: iou_threshold must be a number in [0, 1], got {thr}")
    _check_values(op, boxes=boxes)
    if N and not torch.compiler.is_compiling() and not bool(torch.isfinite(scores).all()):
        raise ValueError(f"{op}: scores must be finite (no NaN or inf)")
    be = _resolve(op, backend, boxes.device, False)
    boxes, scores = boxes.detach(), scores.detach()
    if N == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    if be == "torch":
        return nms_bev_reference(boxes, scores, thr)
    return _cpp_nms(boxes.contiguous(), scores.to(torch.float64).contiguous(), thr)
