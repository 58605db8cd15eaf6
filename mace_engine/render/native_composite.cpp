// Tile compositing in C++: the same maths as composite.py (splat_alphas + _blend, and _FusedComposite's
// backward), one pixel at a time along its tile's depth-sorted list, tiles in parallel (OpenMP, dynamic). Built
// on first use by native.py (torch.utils.cpp_extension); where it cannot be built the torch path draws instead.
//
// Inputs (contiguous, float32 or float64, one dtype): means2d (N, 2) pixels (OpenCV: the top-left pixel's centre
// is (0, 0)), conics (N, 3) the inverse 2D covariance (a, b, c), opacities (N), colours (N, C); the (tile, splat)
// entries native_bin.cpp gives, sorted by tile then depth, as tile offsets (T + 1) into splat ids (E). Thresholds:
// native_constants.h.
#include <torch/extension.h>

#include "native_constants.h"

#include <cmath>
#include <vector>

namespace {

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
