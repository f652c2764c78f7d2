// CPU kernels of the rotated box ops; the math and the entries are documented in boxes.h.
#include "boxes/boxes.h"

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <stdexcept>
#include <string>
#include <vector>

#include "common/array.h"
#include "common/parallel.h"

namespace mononerd {
namespace boxes {
namespace {

// Largest vertex count of a clipped polygon (8) plus slack for the n + 1 rule.
constexpr int kMaxVerts = 9;
// Columns of the bounding-box test per block of a row.
constexpr int64_t kBlock = 256;

// One box, prepared once for all its pairs.
struct Box {
  double x, y, hx, hy, heading, c, s;  // centre, half sizes, heading, cos / sin
  double bot, top, area, volume;
};

// Bounding boxes (and vertical extents) in structure-of-arrays form, for vector tests.
struct Bounds {
  std::vector<double> x, xmin, xmax, ymin, ymax, bot, top;
  explicit Bounds(int64_t n) : x(n), xmin(n), xmax(n), ymin(n), ymax(n), bot(n), top(n) {}
  // The bounds reordered: entry p of the result is entry order[p] of this.
  Bounds permuted(const std::vector<int64_t>& order) const {
    Bounds b(static_cast<int64_t>(order.size()));
    for (size_t p = 0; p < order.size(); ++p) {
      const int64_t i = order[p];
      b.x[p] = x[i];
      b.xmin[p] = xmin[i];
      b.xmax[p] = xmax[i];
      b.ymin[p] = ymin[i];
      b.ymax[p] = ymax[i];
      b.bot[p] = bot[i];
      b.top[p] = top[i];
    }
    return b;
  }
};

// The boxes' bounds sorted by x centre, for range queries: a box whose bounding box
// overlaps [xmin, xmax] along x has its centre in [xmin - reach, xmax + reach], reach =
// the largest half extent along x. id[p] = the index of the p-th box.
struct Sweep {
  Bounds b;
  std::vector<int64_t> id;
  double reach = 0.0;
  explicit Sweep(const Bounds& in) : b(0), id(in.x.size()) {
    std::iota(id.begin(), id.end(), int64_t(0));
    std::stable_sort(id.begin(), id.end(),
                     [&](int64_t i, int64_t j) { return in.x[i] < in.x[j]; });
    b = in.permuted(id);
    for (size_t p = 0; p < id.size(); ++p)
      reach = std::max(reach, std::max(b.x[p] - b.xmin[p], b.xmax[p] - b.x[p]));
  }
  // [lo, hi): the positions whose centre lies in [xmin - reach, xmax + reach].
  void range(double xmin, double xmax, int64_t* lo, int64_t* hi) const {
    *lo = std::lower_bound(b.x.begin(), b.x.end(), xmin - reach) - b.x.begin();
    *hi = std::upper_bound(b.x.begin(), b.x.end(), xmax + reach) - b.x.begin();
  }
};

template <typename T>
std::vector<Box> prepare(const View<const T, 2>& v, Bounds* bounds, int num_threads) {
  const int64_t n = v.size[0];
  std::vector<Box> out(n);
  parallel_for(n, num_threads, [&](int64_t i) {
    Box& b = out[i];
    b.x = v(i, 0);
    b.y = v(i, 1);
    const double z = v(i, 2), dx = v(i, 3), dy = v(i, 4), dz = v(i, 5);
    b.hx = 0.5 * dx;
    b.hy = 0.5 * dy;
    b.heading = v(i, 6);
    b.c = std::cos(b.heading);
    b.s = std::sin(b.heading);
    b.bot = z - 0.5 * dz;
    b.top = b.bot + dz;
    b.area = dx * dy;
    b.volume = b.area * (b.top - b.bot);
    const double ac = std::fabs(b.c), as = std::fabs(b.s);
    const double ex = 0.5 * (ac * dx + as * dy), ey = 0.5 * (as * dx + ac * dy);
    bounds->x[i] = b.x;
    bounds->xmin[i] = b.x - ex;
    bounds->xmax[i] = b.x + ex;
    bounds->ymin[i] = b.y - ey;
    bounds->ymax[i] = b.y + ey;
    bounds->bot[i] = b.bot;
    bounds->top[i] = b.top;
  });
  return out;
}

// Clip the polygon (x, y)[n] by sign * u <= lim, u = x (kOnX) or y; returns the new count.
template <bool kOnX>
inline int clip(const double* x, const double* y, int n, double lim, double sign, double* ox,
                double* oy) {
  const int cap = std::min(n + 1, kMaxVerts);
  int m = 0;
  for (int i = 0; i < n; ++i) {
    const int j = i + 1 == n ? 0 : i + 1;
    const double di = lim - sign * (kOnX ? x[i] : y[i]);
    const double dj = lim - sign * (kOnX ? x[j] : y[j]);
    const bool in_i = di >= 0, in_j = dj >= 0;
    if (in_i && m < cap) {
      ox[m] = x[i];
      oy[m] = y[i];
      ++m;
    }
    if (in_i != in_j && m < cap) {
      const double t = di / (di - dj);
      if (kOnX) {
        ox[m] = sign * lim;
        oy[m] = y[i] + t * (y[j] - y[i]);
      } else {
        ox[m] = x[i] + t * (x[j] - x[i]);
        oy[m] = sign * lim;
      }
      ++m;
    }
  }
  return m;
}

// BEV intersection area of two boxes (see boxes.h).
inline double intersection(const Box& a, const Box& b) {
  const double tx = b.x - a.x, ty = b.y - a.y;
  const double cx = a.c * tx + a.s * ty, cy = -a.s * tx + a.c * ty;
  // rotation by phi = heading_b - heading_a (exactly the identity for equal headings)
  const bool same = b.heading == a.heading;
  const double cp = same ? 1.0 : b.c * a.c + b.s * a.s;
  const double sp = same ? 0.0 : b.s * a.c - b.c * a.s;
  static constexpr double kL[4] = {1.0, -1.0, -1.0, 1.0};
  static constexpr double kW[4] = {1.0, 1.0, -1.0, -1.0};
  double x0[kMaxVerts], y0[kMaxVerts], x1[kMaxVerts], y1[kMaxVerts];
  for (int k = 0; k < 4; ++k) {
    const double lx = kL[k] * b.hx, ly = kW[k] * b.hy;
    x0[k] = cx + cp * lx - sp * ly;
    y0[k] = cy + sp * lx + cp * ly;
  }
  int n = clip<true>(x0, y0, 4, a.hx, 1.0, x1, y1);
  n = clip<true>(x1, y1, n, a.hx, -1.0, x0, y0);
  n = clip<false>(x0, y0, n, a.hy, 1.0, x1, y1);
  n = clip<false>(x1, y1, n, a.hy, -1.0, x0, y0);
  if (n < 3) return 0.0;
  double twice = 0.0;
  for (int i = 0; i < n; ++i) {
    const int j = i + 1 == n ? 0 : i + 1;
    twice += x0[i] * y0[j] - y0[i] * x0[j];
  }
  return std::max(0.0, 0.5 * twice);
}

// IoU of a pair that passed the bounding-box test.
inline double iou_exact(const Box& a, const Box& b, bool three_d) {
  double h = 1.0, va = a.area, vb = b.area;
  if (three_d) {
    h = std::min(a.top, b.top) - std::max(a.bot, b.bot);
    if (h <= 0.0) return 0.0;
    va = a.volume;
    vb = b.volume;
  }
  const double inter = intersection(a, b) * h;
  const double uni = va + vb - inter;
  if (!(uni > 0.0) || !(inter > 0.0)) return 0.0;
  return std::min(1.0, inter / uni);
}

// hit[k] = 1 where box `a` passes the bounding-box test with box j0 + k of `b`.
inline void bound_hits(const Bounds& A, int64_t i, const Bounds& B, int64_t j0, int64_t n,
                       bool three_d, uint8_t* hit) {
  const double xn = A.xmin[i], xx = A.xmax[i], yn = A.ymin[i], yx = A.ymax[i];
  const double* bxn = B.xmin.data() + j0;
  const double* bxx = B.xmax.data() + j0;
  const double* byn = B.ymin.data() + j0;
  const double* byx = B.ymax.data() + j0;
#pragma omp simd
  for (int64_t k = 0; k < n; ++k) {
    hit[k] = (bxn[k] <= xx) & (xn <= bxx[k]) & (byn[k] <= yx) & (yn <= byx[k]);
  }
  if (three_d) {
    const double bot = A.bot[i], top = A.top[i];
    const double* bb = B.bot.data() + j0;
    const double* bt = B.top.data() + j0;
#pragma omp simd
    for (int64_t k = 0; k < n; ++k) hit[k] &= (bb[k] < top) & (bot < bt[k]);
  }
}

template <typename T>
void iou_typed(const py::array& a_arr, const py::array& b_arr, const py::array& out_arr,
               bool aligned, bool three_d, int num_threads) {
  const auto a = view<const T, 2>(a_arr, "a");
  const auto b = view<const T, 2>(b_arr, "b");
  check_dim(a, 1, 7, "a");
  check_dim(b, 1, 7, "b");
  const int64_t N = a.size[0], M = b.size[0];
  if (aligned) {
    if (M != N) throw std::invalid_argument("b: aligned needs as many boxes as a");
    const auto out = view<T, 1>(out_arr, "out", true);
    check_dim(out, 0, N, "out");
    py::gil_scoped_release release;
    Bounds ba(N), bb(N);
    const std::vector<Box> A = prepare(a, &ba, num_threads);
    const std::vector<Box> B = prepare(b, &bb, num_threads);
    parallel_for(N, num_threads, [&](int64_t i) {
      uint8_t hit;
      bound_hits(ba, i, bb, i, 1, three_d, &hit);
      out(i) = hit ? static_cast<T>(iou_exact(A[i], B[i], three_d)) : T(0);
    });
    return;
  }
  const auto out = view<T, 2>(out_arr, "out", true);
  check_dim(out, 0, N, "out");
  check_dim(out, 1, M, "out");
  py::gil_scoped_release release;
  Bounds ba(N), bb(M);
  const std::vector<Box> A = prepare(a, &ba, num_threads);
  const std::vector<Box> B = prepare(b, &bb, num_threads);
  const Sweep sw(bb);
  parallel_for(N, num_threads, [&](int64_t i) {
    uint8_t hit[kBlock];
    T* row = out.data + i * out.stride[0];
    const int64_t s = out.stride[1];
    for (int64_t j = 0; j < M; ++j) row[j * s] = T(0);
    int64_t lo, hi;
    sw.range(ba.xmin[i], ba.xmax[i], &lo, &hi);
    for (int64_t p0 = lo; p0 < hi; p0 += kBlock) {
      const int64_t n = std::min(kBlock, hi - p0);
      bound_hits(ba, i, sw.b, p0, n, three_d, hit);
      for (int64_t k = 0; k < n; ++k) {
        if (!hit[k]) continue;
        const int64_t j = sw.id[p0 + k];
        row[j * s] = static_cast<T>(iou_exact(A[i], B[j], three_d));
      }
    }
  });
}

template <typename T>
py::array_t<int64_t> nms_typed(const py::array& boxes_arr, const py::array& scores_arr,
                               double iou_threshold, int num_threads) {
  const auto bv = view<const T, 2>(boxes_arr, "boxes");
  const auto sv = view<const double, 1>(scores_arr, "scores");
  check_dim(bv, 1, 7, "boxes");
  const int64_t N = bv.size[0];
  check_dim(sv, 0, N, "scores");
  std::vector<int64_t> keep;
  {
    py::gil_scoped_release release;
    std::vector<int64_t> order(N);
    std::iota(order.begin(), order.end(), int64_t(0));
    std::stable_sort(order.begin(), order.end(),
                     [&](int64_t i, int64_t j) { return sv(i) > sv(j); });
    Bounds all(N);
    // (serial below 2^15 boxes: a parallel region costs more than the sines)
    const std::vector<Box> unsorted = prepare(bv, &all, N < (1 << 15) ? 1 : num_threads);
    std::vector<Box> B(N);  // in score order: box k has rank k
    for (int64_t k = 0; k < N; ++k) B[k] = unsorted[order[k]];
    const Bounds bs = all.permuted(order);
    const Sweep sw(bs);  // sw.id: ranks
    std::vector<uint8_t> removed(N, 0);
    uint8_t hit[kBlock];
    for (int64_t k = 0; k < N; ++k) {
      if (removed[k]) continue;
      keep.push_back(order[k]);
      // every box of a higher rank still there, whose bounding box meets box k's
      int64_t lo, hi;
      sw.range(bs.xmin[k], bs.xmax[k], &lo, &hi);
      for (int64_t p0 = lo; p0 < hi; p0 += kBlock) {
        const int64_t n = std::min(kBlock, hi - p0);
        bound_hits(bs, k, sw.b, p0, n, false, hit);
        for (int64_t q = 0; q < n; ++q) {
          const int64_t j = sw.id[p0 + q];
          if (hit[q] && j > k && !removed[j] && iou_exact(B[k], B[j], false) > iou_threshold) {
            removed[j] = 1;
          }
        }
      }
    }
  }
  py::array_t<int64_t> out(static_cast<py::ssize_t>(keep.size()));
  std::copy(keep.begin(), keep.end(), out.mutable_data());
  return out;
}

bool is_double(const py::array& a) { return a.dtype().is(py::dtype::of<double>()); }

}  // namespace
}  // namespace boxes

void bind_boxes(py::module_& m) {
  using namespace boxes;
  m.def(
      "boxes_iou",
      [](const py::array& a, const py::array& b, const py::array& out, bool aligned,
         bool three_d, int num_threads) {
        auto f = is_double(a) ? iou_typed<double> : iou_typed<float>;
        f(a, b, out, aligned, three_d, num_threads);
      },
      py::arg("a"), py::arg("b"), py::arg("out"), py::arg("aligned"), py::arg("three_d"),
      py::arg("num_threads"),
      "Rotated BEV / 3D IoU of boxes [N,7] and [M,7] into out [N,M] (or [N] when aligned); "
      "see csrc/boxes/boxes.h.");
  m.def(
      "boxes_nms_bev",
      [](const py::array& boxes, const py::array& scores, double iou_threshold,
         int num_threads) {
        auto f = is_double(boxes) ? nms_typed<double> : nms_typed<float>;
        return f(boxes, scores, iou_threshold, num_threads);
      },
      py::arg("boxes"), py::arg("scores"), py::arg("iou_threshold"), py::arg("num_threads"),
      "Greedy rotated BEV NMS: kept indices (int64) in descending score order, stable for "
      "ties; see csrc/boxes/boxes.h.");
}

}  // namespace mononerd
