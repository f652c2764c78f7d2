// Rotated 3D-box overlaps and rotated NMS on the CPU (mononerd.ops.boxes).
//
// Boxes: [N, 7] = (x, y, z, dx, dy, dz, heading), float32 or float64, any strides
// (element strides), pseudo-LiDAR frame: (x, y, z) the centre, z at mid-height, the
// length axis dx along (cos heading, sin heading). Everything is computed in double,
// whatever the storage type.
//
// BEV intersection I(a, b), in a's frame (a = |u| <= dx_a/2, |v| <= dy_a/2):
//   b's centre  (cx, cy) = R(-heading_a) (x_b - x_a, y_b - y_a),  phi = heading_b - heading_a
//   b's corners (counter-clockwise) (cx, cy) + R(phi) (+-dx_b/2, +-dy_b/2), in the order
//               (+,+), (-,+), (-,-), (+,-); cos phi and sin phi come from the boxes' own
//               cosines and sines (difference formulas; exactly (1, 0) for equal headings)
//   clipped (Sutherland-Hodgman) by u <= dx_a/2, -u <= dx_a/2, v <= dy_a/2, -v <= dy_a/2:
//   vertex i is kept when d_i = lim - sign * u_i >= 0 (on the line counts as inside), and
//   an edge (i, i+1) with exactly one end inside adds its crossing, on the line
//   (u = sign * lim, v = v_i + t (v_{i+1} - v_i), t = d_i / (d_i - d_{i+1})).
//   A clip keeps at most n + 1 vertices (n before it): 4, 5, 6, 7, 8.
//   I = max(0, shoelace area of the result).
// This is statement for statement the batched torch reference in mononerd/ops/boxes.py
// (which pads the polygons to those fixed sizes instead of keeping a count).
//
// IoU:  BEV  I / (A_a + A_b - I),          A = dx dy
//       3D   I h / (V_a + V_b - I h),      h = max(0, min(top) - max(bot)),
//            bot = z - dz/2, top = bot + dz, V = A (top - bot)
//       0 where the union is 0; clamped to [0, 1].
// Rejection test: a pair whose footprints' axis-aligned bounding boxes are disjoint (or,
// in 3D, whose vertical extents do not overlap) has IoU 0 without clipping. The bounding
// box of a footprint is x +- (|cos| dx + |sin| dy) / 2, y +- (|sin| dx + |cos| dy) / 2.
// The candidates of a box are found by a range query on the other boxes sorted by x
// centre: a bounding box meeting [xmin, xmax] has its centre within the largest half
// extent (along x) of that interval; only that range is tested box by box.
//
// Entries (bound in mononerd._C by bind_boxes):
//   boxes_iou(a [N,7], b [M,7], out, aligned, three_d, num_threads)
//     aligned = false: out [N, M] = IoU(a[i], b[j]); rows split over the threads, each
//     row zero-filled, then its x range of b tested.
//     aligned = true:  out [N] = IoU(a[i], b[i]) (M = N).
//     out has the dtype of a and b (the same for both).
//   boxes_nms_bev(boxes [N,7], scores float64 [N], iou_threshold, num_threads) -> int64 [K]
//     Greedy NMS: the boxes sorted by score, descending, with a stable sort (equal scores:
//     lower index first); each box not yet removed is kept and removes every later box
//     with BEV IoU > iou_threshold. The IoU is computed on demand, only for pairs that pass
//     the bounding-box test (no N x N matrix); returns the kept indices in that order.
//     Single-threaded (the greedy pass is sequential; for N < 2^15 the preparation too).
// Inputs are validated in Python (finite values, sizes >= 0, shapes); the bindings
// check dtypes, ranks and shapes again and raise ValueError.
#pragma once

#include <pybind11/pybind11.h>

namespace mononerd {

void bind_boxes(pybind11::module_& m);

}  // namespace mononerd
