// Tile compositing in C++: the same maths as composite.py (splat_alphas + _blend, and _FusedComposite's
// backward), one pixel at a time along its tile's depth-sorted list, tiles in parallel. Built on first use by
// native.py (torch.utils.cpp_extension); where it cannot be built the torch path draws instead.
//
// Inputs (float32, contiguous): means2d (N, 2) pixels (OpenCV: the top-left pixel's centre is (0, 0)), conics
// (N, 3) the inverse 2D covariance (a, b, c), opacities (N), colours (N, C); the (tile, splat) entries sorted by
// tile then depth, as tile offsets (T + 1) into splat ids (E). Thresholds as composite.py: alpha < 1/255 or a
// Mahalanobis^2 beyond 9 draws nothing, alpha is capped at 0.99, and a pixel stops before the splat that would
// take its transmittance below 1e-4.
#include <torch/extension.h>

#include <cmath>
#include <vector>

namespace {

constexpr float kAlphaMin = 1.0f / 255.0f;
constexpr float kAlphaMax = 0.99f;
constexpr float kTMin = 1e-4f;
constexpr float kCutoff2 = 9.0f;

struct Views {
  const float* means;
  const float* conics;
  const float* opac;
  const float* colors;
  const int64_t* offsets;
  const int64_t* ids;
  int64_t C, width, height, tile, tiles_x;
};

Views views(const torch::Tensor& means, const torch::Tensor& conics, const torch::Tensor& opac,
            const torch::Tensor& colors, const torch::Tensor& offsets, const torch::Tensor& ids, int64_t width,
            int64_t height, int64_t tile) {
  TORCH_CHECK(means.scalar_type() == torch::kFloat32 && means.is_contiguous(), "means2d: contiguous float32");
  TORCH_CHECK(conics.scalar_type() == torch::kFloat32 && conics.is_contiguous(), "conics: contiguous float32");
  TORCH_CHECK(opac.scalar_type() == torch::kFloat32 && opac.is_contiguous(), "opacities: contiguous float32");
  TORCH_CHECK(colors.scalar_type() == torch::kFloat32 && colors.is_contiguous(), "colours: contiguous float32");
  TORCH_CHECK(offsets.scalar_type() == torch::kInt64 && ids.scalar_type() == torch::kInt64, "int64 entries");
  const int64_t tiles_x = (width + tile - 1) / tile;
  return {means.data_ptr<float>(), conics.data_ptr<float>(), opac.data_ptr<float>(), colors.data_ptr<float>(),
          offsets.data_ptr<int64_t>(), ids.data_ptr<int64_t>(), colors.size(1), width, height, tile, tiles_x};
}

// Mahalanobis^2 of pixel (px, py) to splat s, and dx, dy (pixel - mean).
inline float maha2(const Views& v, int64_t s, float px, float py, float& dx, float& dy) {
  dx = px - v.means[2 * s];
  dy = py - v.means[2 * s + 1];
  const float* q = v.conics + 3 * s;
  return q[0] * dx * dx + 2.0f * q[1] * dx * dy + q[2] * dy * dy;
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
  const float reach = std::min(2.0f * std::log(std::max(opac[s], 1e-30f) / kAlphaMin), kCutoff2);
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
  const Views v = views(means, conics, opac, colors, offsets, ids, width, height, tile);
  const int64_t C = v.C;
  auto image = torch::zeros({height, width, C}, means.options());
  auto T_out = torch::ones({height, width}, means.options());
  auto last = torch::zeros({height, width}, offsets.options().dtype(torch::kInt32));
  float* img = image.data_ptr<float>();
  float* Tp = T_out.data_ptr<float>();
  int32_t* lastp = last.data_ptr<int32_t>();
  const int64_t n_tiles = offsets.size(0) - 1;
  at::parallel_for(0, n_tiles, 1, [&](int64_t t0, int64_t t1) {
    std::vector<float> acc(C);
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t e0 = v.offsets[t], e1 = v.offsets[t + 1];
      if (e0 == e1) continue;
      const int64_t x0 = (t % v.tiles_x) * tile, y0 = (t / v.tiles_x) * tile;
      for (int64_t y = y0; y < std::min(y0 + tile, height); ++y) {
        for (int64_t x = x0; x < std::min(x0 + tile, width); ++x) {
          float T = 1.0f;
          std::fill(acc.begin(), acc.end(), 0.0f);
          int64_t e = e0;
          for (; e < e1; ++e) {
            const int64_t s = v.ids[e];
            float dx, dy;
            const float m2 = maha2(v, s, float(x), float(y), dx, dy);
            if (m2 > kCutoff2) continue;
            const float alpha = std::min(v.opac[s] * std::exp(-0.5f * m2), kAlphaMax);
            if (alpha < kAlphaMin) continue;
            const float next_T = T * (1.0f - alpha);
            if (next_T < kTMin) break;
            const float w = alpha * T;
            const float* c = v.colors + C * s;
            for (int64_t k = 0; k < C; ++k) acc[k] += w * c[k];
            T = next_T;
          }
          const int64_t p = y * width + x;
          for (int64_t k = 0; k < C; ++k) img[p * C + k] = acc[k];
          Tp[p] = T;
          lastp[p] = int32_t(e - e0);
        }
      }
    }
  });
  return {image, T_out, last};
}

// Gradients per entry (E, 6 + C): d/d mean (2), d/d conic (3), d/d opacity, d/d colour (C). Each entry belongs to
// one tile and a tile to one thread, so no two threads write one row; the caller sums the rows per splat.
torch::Tensor composite_backward(torch::Tensor means, torch::Tensor conics, torch::Tensor opac,
                                 torch::Tensor colors, torch::Tensor offsets, torch::Tensor ids, int64_t width,
                                 int64_t height, int64_t tile, torch::Tensor T_final, torch::Tensor last,
                                 torch::Tensor g_image, torch::Tensor g_T) {
  const Views v = views(means, conics, opac, colors, offsets, ids, width, height, tile);
  const int64_t C = v.C, R = 6 + C;
  TORCH_CHECK(g_image.is_contiguous() && g_T.is_contiguous(), "gradients: contiguous");
  auto grads = torch::zeros({ids.size(0), R}, means.options());
  float* G = grads.data_ptr<float>();
  const float* Tf = T_final.data_ptr<float>();
  const int32_t* lastp = last.data_ptr<int32_t>();
  const float* gi = g_image.data_ptr<float>();
  const float* gT = g_T.data_ptr<float>();
  const int64_t n_tiles = offsets.size(0) - 1;
  at::parallel_for(0, n_tiles, 1, [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t e0 = v.offsets[t];
      if (e0 == v.offsets[t + 1]) continue;
      const int64_t x0 = (t % v.tiles_x) * tile, y0 = (t / v.tiles_x) * tile;
      for (int64_t y = y0; y < std::min(y0 + tile, height); ++y) {
        for (int64_t x = x0; x < std::min(x0 + tile, width); ++x) {
          const int64_t p = y * width + x;
          const float T_end = Tf[p];
          const float* g_col = gi + p * C;
          const float tail = gT[p] * T_end;  // d/d(final T) times final T
          float T = T_end;                   // transmittance after the entry, walking back to front
          float behind = 0.0f;               // sum over the splats behind of w * (dL/dcolour . colour)
          for (int64_t e = e0 + lastp[p] - 1; e >= e0; --e) {
            const int64_t s = v.ids[e];
            float dx, dy;
            const float m2 = maha2(v, s, float(x), float(y), dx, dy);
            if (m2 > kCutoff2) continue;
            const float gauss = std::exp(-0.5f * m2);
            const float raw = v.opac[s] * gauss;
            const float alpha = std::min(raw, kAlphaMax);
            if (alpha < kAlphaMin) continue;
            const float T_before = T / (1.0f - alpha);
            const float w = alpha * T_before;
            const float* c = v.colors + C * s;
            float* g = G + R * e;
            float dot = 0.0f;
            for (int64_t k = 0; k < C; ++k) {
              dot += g_col[k] * c[k];
              g[6 + k] += w * g_col[k];
            }
            const float g_alpha = T_before * dot - (behind + tail) / (1.0f - alpha);
            behind += w * dot;
            T = T_before;
            if (raw > kAlphaMax) continue;  // capped: alpha does not move with the splat
            const float g_raw = g_alpha * gauss;  // d/d opacity
            const float g_m = -0.5f * g_raw * v.opac[s];  // d/d maha^2
            const float* q = v.conics + 3 * s;
            const float gx = g_m * dx, gy = g_m * dy;
            g[0] += -2.0f * (q[0] * gx + q[1] * gy);
            g[1] += -2.0f * (q[1] * gx + q[2] * gy);
            g[2] += gx * dx;
            g[3] += 2.0f * gx * dy;
            g[4] += gy * dy;
            g[5] += g_raw;
          }
        }
      }
    }
  });
  return grads;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("bin_tiles", &bin_tiles, "(tile, splat) entries, sorted by tile then depth");
  m.def("composite_forward", &composite_forward, "tile compositing, forward");
  m.def("composite_backward", &composite_backward, "tile compositing, per-entry gradients");
}
