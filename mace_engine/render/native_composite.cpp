// Tile binning and compositing in C++: the same maths as rasterize.bin_tiles (its ellipse test) and
// composite.py (splat_alphas + _blend, and _FusedComposite's backward), one pixel at a time along its tile's
// depth-sorted list, tiles in parallel (OpenMP, dynamic). Built on first use by native.py
// (torch.utils.cpp_extension); where it cannot be built the torch path draws instead.
//
// Inputs (contiguous; compositing in float32 or float64, binning in float32): means2d (N, 2) pixels (OpenCV:
// the top-left pixel's centre is (0, 0)), conics (N, 3) the inverse 2D covariance (a, b, c), opacities (N),
// colours (N, C); the (tile, splat) entries sorted by tile then depth, as tile offsets (T + 1) into splat ids
// (E). Thresholds as composite.py: alpha < 1/255 or a
// Mahalanobis^2 beyond 9 draws nothing, alpha is capped at 0.99, and a pixel stops before the splat that would
// take its transmittance below 1e-4.
#include <torch/extension.h>

#include <cmath>
#include <vector>

namespace {

// double, cast to the dtype compared in, as torch casts composite.py's Python constants
constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kAlphaMax = 0.99;
constexpr double kTMin = 1e-4;
constexpr double kCutoff2 = 9.0;

template <typename T>
struct Views {
  const T* means;
  const T* conics;
  const T* opac;
  const T* colors;
  const int64_t* offsets;
  const int64_t* ids;
  int64_t C, width, height, tile, tiles_x;
};

template <typename T>
Views<T> views(const torch::Tensor& means, const torch::Tensor& conics, const torch::Tensor& opac,
               const torch::Tensor& colors, const torch::Tensor& offsets, const torch::Tensor& ids, int64_t width,
               int64_t height, int64_t tile) {
  for (const auto* t : {&means, &conics, &opac, &colors})
    TORCH_CHECK(t->scalar_type() == means.scalar_type() && t->is_contiguous(), "splats: contiguous, one dtype");
  TORCH_CHECK(offsets.scalar_type() == torch::kInt64 && ids.scalar_type() == torch::kInt64, "int64 entries");
  const int64_t tiles_x = (width + tile - 1) / tile;
  return {means.data_ptr<T>(), conics.data_ptr<T>(), opac.data_ptr<T>(), colors.data_ptr<T>(),
          offsets.data_ptr<int64_t>(), ids.data_ptr<int64_t>(), colors.size(1), width, height, tile, tiles_x};
}

// Mahalanobis^2 of pixel (px, py) to splat s, and dx, dy (pixel - mean).
template <typename T>
inline T maha2(const Views<T>& v, int64_t s, T px, T py, T& dx, T& dy) {
  dx = px - v.means[2 * s];
  dy = py - v.means[2 * s + 1];
  const T* q = v.conics + 3 * s;
  return q[0] * dx * dx + 2 * q[1] * dx * dy + q[2] * dy * dy;
}

}  // namespace

namespace {

// The least of a*dx^2 + 2b*dx*dy + c*dy^2 over the box [dx_lo, dx_hi] x [dy_lo, dy_hi]: rasterize.ellipse_box_min.
inline float box_min(float dx_lo, float dx_hi, float dy_lo, float dy_hi, float a, float b, float c) {
  if (dx_lo <= 0 && dx_hi >= 0 && dy_lo <= 0 && dy_hi >= 0) return 0.0f;
  auto q = [&](float dx, float dy) { return a * dx * dx + 2 * b * dx * dy + c * dy * dy; };
  auto clamp = [](float x, float lo, float hi) { return std::min(std::max(x, lo), hi); };
  float best = std::min(q(dx_lo, clamp(-b * dx_lo / c, dy_lo, dy_hi)), q(dx_hi, clamp(-b * dx_hi / c, dy_lo, dy_hi)));
  best = std::min(best, q(clamp(-b * dy_lo / a, dx_lo, dx_hi), dy_lo));
  return std::min(best, q(clamp(-b * dy_hi / a, dx_lo, dx_hi), dy_hi));
}

// The tiles splat s's visible ellipse meets (alpha >= 1/255 within the 3-sigma cut-off), in raster order, as
// rasterize.bin_tiles tests them (the same margins, so rounding never drops a drawn pair). f(tile id) per tile.
template <typename F>
inline void tiles_of(const float* means, const float* conics, const float* opac, int64_t s, int64_t tile,
                     int64_t tiles_x, int64_t tiles_y, F&& f) {
  const float reach = std::min(2.0f * std::log(std::max(opac[s], 1e-30f) / float(kAlphaMin)), float(kCutoff2));
  if (!(reach > 0.0f)) return;  // opacity below 1/255: draws nothing anywhere
  const float mx = means[2 * s], my = means[2 * s + 1];
  const float a = conics[3 * s], b = conics[3 * s + 1], c = conics[3 * s + 2];
  const float det = std::max(a * c - b * b, 1e-30f);
  const float ex = std::sqrt(reach * c / det) * 1.001f + 1e-3f, ey = std::sqrt(reach * a / det) * 1.001f + 1e-3f;
  auto cell = [&](float v, int64_t n) {
    return std::min<int64_t>(std::max<int64_t>(int64_t(std::floor(v / tile)), 0), n - 1);
  };
  const int64_t x0 = cell(mx - ex, tiles_x), x1 = cell(mx + ex, tiles_x);
  const int64_t y0 = cell(my - ey, tiles_y), y1 = cell(my + ey, tiles_y);
  const float limit = reach * 1.001f + 1e-3f;
  for (int64_t ty = y0; ty <= y1; ++ty) {
    const float dy_lo = float(ty * tile) - my;
    for (int64_t tx = x0; tx <= x1; ++tx) {
      const float dx_lo = float(tx * tile) - mx;
      if (box_min(dx_lo, dx_lo + (tile - 1), dy_lo, dy_lo + (tile - 1), a, b, c) <= limit) f(ty * tiles_x + tx);
    }
  }
}

}  // namespace

// The (tile, splat) entries of the splats ``order`` (front to back), sorted by tile with the depth order kept
// within a tile: tile offsets (T + 1) into splat ids (E).
std::vector<torch::Tensor> bin_tiles(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                     torch::Tensor order, int64_t width, int64_t height, int64_t tile) {
  TORCH_CHECK(means.scalar_type() == torch::kFloat32 && means.is_contiguous(), "means2d: contiguous float32");
  TORCH_CHECK(conics.scalar_type() == torch::kFloat32 && conics.is_contiguous(), "conics: contiguous float32");
  TORCH_CHECK(opac.scalar_type() == torch::kFloat32 && opac.is_contiguous(), "opacities: contiguous float32");
  TORCH_CHECK(order.scalar_type() == torch::kInt64 && order.is_contiguous(), "order: contiguous int64");
  const int64_t tiles_x = (width + tile - 1) / tile, tiles_y = (height + tile - 1) / tile, T = tiles_x * tiles_y;
  const float* m = means.data_ptr<float>();
  const float* q = conics.data_ptr<float>();
  const float* o = opac.data_ptr<float>();
  const int64_t* ord = order.data_ptr<int64_t>();
  const int64_t M = order.size(0);
  // 1. pairs per splat, 2. where each splat's pairs go, 3. the pairs, 4. a stable counting sort by tile
  std::vector<int64_t> start(M + 1, 0);
  at::parallel_for(0, M, 1024, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      int64_t n = 0;
      tiles_of(m, q, o, ord[i], tile, tiles_x, tiles_y, [&](int64_t) { ++n; });
      start[i + 1] = n;
    }
  });
  for (int64_t i = 0; i < M; ++i) start[i + 1] += start[i];
  const int64_t E = start[M];
  std::vector<int32_t> pair_tile(E);
  at::parallel_for(0, M, 1024, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      int64_t k = start[i];
      tiles_of(m, q, o, ord[i], tile, tiles_x, tiles_y, [&](int64_t t) { pair_tile[k++] = int32_t(t); });
    }
  });
  auto offsets = torch::zeros({T + 1}, order.options());
  auto ids = torch::empty({E}, order.options());
  int64_t* off = offsets.data_ptr<int64_t>();
  int64_t* out = ids.data_ptr<int64_t>();
  for (int64_t e = 0; e < E; ++e) ++off[pair_tile[e] + 1];
  for (int64_t t = 0; t < T; ++t) off[t + 1] += off[t];
  std::vector<int64_t> pos(off, off + T);
  for (int64_t i = 0; i < M; ++i)
    for (int64_t e = start[i]; e < start[i + 1]; ++e) out[pos[pair_tile[e]]++] = ord[i];
  return {offsets, ids};
}

// Returns colour (H, W, C), final transmittance (H, W) and, per pixel, how many of its tile's entries it went
// through before it stopped (H, W), which the backward starts from.
std::vector<torch::Tensor> composite_forward(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                             torch::Tensor colors, torch::Tensor offsets, torch::Tensor ids,
                                             int64_t width, int64_t height, int64_t tile) {
  const int64_t C = colors.size(1);
  auto image = torch::zeros({height, width, C}, means.options());
  auto T_out = torch::ones({height, width}, means.options());
  auto last = torch::zeros({height, width}, offsets.options().dtype(torch::kInt32));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "composite_forward", [&] {
    using T = scalar_t;
    const Views<T> v = views<T>(means, conics, opac, colors, offsets, ids, width, height, tile);
    T* img = image.data_ptr<T>();
    T* Tp = T_out.data_ptr<T>();
    int32_t* lastp = last.data_ptr<int32_t>();
    const int64_t n_tiles = offsets.size(0) - 1;
    // Tiles' lists differ in length (sky against street), so threads take tiles as they finish, not one block
    // each as at::parallel_for would; built without OpenMP, this runs on one thread.
    _Pragma("omp parallel for schedule(dynamic, 16)")  // _Pragma: inside AT_DISPATCH's macro argument
    for (int64_t t = 0; t < n_tiles; ++t) {
      const int64_t e0 = v.offsets[t], e1 = v.offsets[t + 1];
      if (e0 == e1) continue;
      std::vector<T> acc(C);
      const int64_t x0 = (t % v.tiles_x) * tile, y0 = (t / v.tiles_x) * tile;
      for (int64_t y = y0; y < std::min(y0 + tile, height); ++y) {
        for (int64_t x = x0; x < std::min(x0 + tile, width); ++x) {
          T trans = 1;
          std::fill(acc.begin(), acc.end(), T(0));
          int64_t e = e0;
          for (; e < e1; ++e) {
            const int64_t s = v.ids[e];
            T dx, dy;
            const T m2 = maha2(v, s, T(x), T(y), dx, dy);
            if (m2 > T(kCutoff2)) continue;
            const T alpha = std::min(v.opac[s] * std::exp(T(-0.5) * m2), T(kAlphaMax));
            if (alpha < T(kAlphaMin)) continue;
            const T next = trans * (1 - alpha);
            if (next < T(kTMin)) break;
            const T w = alpha * trans;
            const T* c = v.colors + C * s;
            for (int64_t k = 0; k < C; ++k) acc[k] += w * c[k];
            trans = next;
          }
          const int64_t p = y * width + x;
          for (int64_t k = 0; k < C; ++k) img[p * C + k] = acc[k];
          Tp[p] = trans;
          lastp[p] = int32_t(e - e0);
        }
      }
    }
  });
  return {image, T_out, last};
}

// Gradients per entry (E, 6 + C): d/d mean (2), d/d conic (3), d/d opacity, d/d colour (C). Each entry belongs to
// one tile and a tile to one thread, so no two threads write one row, and the caller's sum per splat does not
// depend on the threads.
torch::Tensor composite_backward(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                 torch::Tensor colors, torch::Tensor offsets, torch::Tensor ids, int64_t width,
                                 int64_t height, int64_t tile, torch::Tensor T_final, torch::Tensor last,
                                 torch::Tensor g_image, torch::Tensor g_T) {
  const int64_t C = colors.size(1), R = 6 + C;
  TORCH_CHECK(g_image.is_contiguous() && g_T.is_contiguous(), "gradients: contiguous");
  auto grads = torch::zeros({ids.size(0), R}, means.options());
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "composite_backward", [&] {
    using T = scalar_t;
    const Views<T> v = views<T>(means, conics, opac, colors, offsets, ids, width, height, tile);
    T* G = grads.data_ptr<T>();
    const T* Tf = T_final.data_ptr<T>();
    const int32_t* lastp = last.data_ptr<int32_t>();
    const T* gi = g_image.data_ptr<T>();
    const T* gT = g_T.data_ptr<T>();
    const int64_t n_tiles = offsets.size(0) - 1;
    _Pragma("omp parallel for schedule(dynamic, 16)")  // _Pragma: inside AT_DISPATCH's macro argument
    for (int64_t t = 0; t < n_tiles; ++t) {
      const int64_t e0 = v.offsets[t];
      if (e0 == v.offsets[t + 1]) continue;
      const int64_t x0 = (t % v.tiles_x) * tile, y0 = (t / v.tiles_x) * tile;
      for (int64_t y = y0; y < std::min(y0 + tile, height); ++y) {
        for (int64_t x = x0; x < std::min(x0 + tile, width); ++x) {
          const int64_t p = y * width + x;
          const T T_end = Tf[p];
          const T* g_col = gi + p * C;
          const T tail = gT[p] * T_end;  // d/d(final T) times final T
          T trans = T_end;               // transmittance after the entry, walking back to front
          T behind = 0;                  // sum over the splats behind of w * (dL/dcolour . colour)
          for (int64_t e = e0 + lastp[p] - 1; e >= e0; --e) {
            const int64_t s = v.ids[e];
            T dx, dy;
            const T m2 = maha2(v, s, T(x), T(y), dx, dy);
            if (m2 > T(kCutoff2)) continue;
            const T gauss = std::exp(T(-0.5) * m2);
            const T raw = v.opac[s] * gauss;
            const T alpha = std::min(raw, T(kAlphaMax));
            if (alpha < T(kAlphaMin)) continue;
            const T before = trans / (1 - alpha);
            const T w = alpha * before;
            const T* c = v.colors + C * s;
            T* g = G + R * e;
            T dot = 0;
            for (int64_t k = 0; k < C; ++k) {
              dot += g_col[k] * c[k];
              g[6 + k] += w * g_col[k];
            }
            // C = sum_k alpha_k T_k c_k, T = prod (1 - alpha_k): d/d alpha = T_i c_i - (behind + T) / (1 - alpha_i)
            const T g_alpha = before * dot - (behind + tail) / (1 - alpha);
            behind += w * dot;
            trans = before;
            if (raw > T(kAlphaMax)) continue;  // capped: alpha does not move with the splat
            const T g_raw = g_alpha * gauss;   // d/d opacity
            const T g_m = T(-0.5) * g_raw * v.opac[s];  // d/d maha^2
            const T* q = v.conics + 3 * s;
            const T gx = g_m * dx, gy = g_m * dy;
            g[0] += -2 * (q[0] * gx + q[1] * gy);
            g[1] += -2 * (q[1] * gx + q[2] * gy);
            g[2] += gx * dx;
            g[3] += 2 * gx * dy;
            g[4] += gy * dy;
            g[5] += g_raw;
          }
        }
      }
    }
  });
  return grads;
}
