// Tile binning in C++: rasterize.bin_tiles with its ellipse test, and the depth order it starts from. Built with
// native_composite.cpp by native.py.
//
// Inputs (contiguous float32): means2d (N, 2) pixels (OpenCV: the top-left pixel's centre is (0, 0)), conics
// (N, 3) the inverse 2D covariance (a, b, c), opacities (N). Thresholds: native_constants.h.
#include <torch/extension.h>

#include "native_constants.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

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

// A float's bits as an unsigned key that orders as the float does (negatives flipped, the sign bit set on the
// rest); -0.0 first becomes +0.0, which torch's comparison sort holds equal to it.
template <typename F, typename U>
inline U order_key(F d) {
  if (d == F(0)) d = F(0);
  U bits;
  std::memcpy(&bits, &d, sizeof bits);
  constexpr U sign = U(1) << (8 * sizeof(U) - 1);
  return (bits & sign) ? ~bits : (bits | sign);
}

// The indices of keys, least first, equal keys in index order: an LSD radix sort, a byte a pass, skipping the
// bytes every key shares (the high ones, for depths within a few octaves). Stable, as torch's
// argsort(stable=True).
template <typename U>
std::vector<int64_t> radix_order(std::vector<U> key, std::vector<int64_t> id) {
  const size_t M = key.size();
  std::vector<U> key2(M);
  std::vector<int64_t> id2(M);
  for (unsigned shift = 0; shift < 8 * sizeof(U); shift += 8) {
    size_t count[257] = {0};
    for (size_t k = 0; k < M; ++k) ++count[((key[k] >> shift) & 255) + 1];
    if (std::any_of(count + 1, count + 257, [&](size_t c) { return c == M; })) continue;
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (size_t k = 0; k < M; ++k) {
      const size_t at = count[(key[k] >> shift) & 255]++;
      key2[at] = key[k];
      id2[at] = id[k];
    }
    key.swap(key2);
    id.swap(id2);
  }
  return id;
}

}  // namespace

// The (tile, splat) entries of the splats ``order`` (the valid ones, front to back: depth_order), sorted by tile
// with the depth order kept within a tile: tile offsets (T + 1) into splat ids (E).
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
  const int64_t N = opac.size(0), M = order.size(0);
  std::vector<uint8_t> listed(N, 0);
  for (int64_t i = 0; i < M; ++i) listed[ord[i]] = 1;
  // 1. Each splat's tiles, in id order: memory order, where the depth order would jump about 80 MB of splats (a
  // third of the time on the town's 3.4M). One pass, a run of ids per task, each with its own list.
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(64, N / 4096));
  auto first = [&](int64_t c) { return N * c / chunks; };
  std::vector<std::vector<int32_t>> chunk_tiles(chunks);
  std::vector<int64_t> start(N + 1, 0);  // splat s's tiles are pair_tile[start[s]:start[s + 1]]
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      std::vector<int32_t>& list = chunk_tiles[c];
      for (int64_t s = first(c); s < first(c + 1); ++s) {
        const size_t before = list.size();
        if (listed[s]) tiles_of(m, q, o, s, tile, tiles_x, tiles_y, [&](int64_t t) { list.push_back(int32_t(t)); });
        start[s + 1] = int64_t(list.size() - before);
      }
    }
  });
  for (int64_t s = 0; s < N; ++s) start[s + 1] += start[s];
  const int64_t E = start[N];
  std::vector<int32_t> pair_tile(E);
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      std::copy(chunk_tiles[c].begin(), chunk_tiles[c].end(), pair_tile.begin() + start[first(c)]);
  });
  // 2. A stable counting sort by tile, the splats taken front to back.
  auto offsets = torch::zeros({T + 1}, order.options());
  auto ids = torch::empty({E}, order.options());
  int64_t* off = offsets.data_ptr<int64_t>();
  int64_t* out = ids.data_ptr<int64_t>();
  for (int64_t e = 0; e < E; ++e) ++off[pair_tile[e] + 1];
  for (int64_t t = 0; t < T; ++t) off[t + 1] += off[t];
  std::vector<int64_t> pos(off, off + T);
  for (int64_t i = 0; i < M; ++i) {
    const int64_t s = ord[i];
    for (int64_t e = start[s]; e < start[s + 1]; ++e) out[pos[pair_tile[e]]++] = s;
  }
  return {offsets, ids};
}

// The valid splats' ids (valid (N) bool), nearest first by depths (N, float32 or float64), ties in id order:
// torch.argsort(depths[valid], stable=True) mapped back to ids. Depths of valid splats are never NaN (they lie
// beyond the near plane).
torch::Tensor depth_order(torch::Tensor depths, torch::Tensor valid) {
  TORCH_CHECK(depths.is_contiguous() && valid.is_contiguous() && valid.scalar_type() == torch::kBool &&
                  valid.size(0) == depths.size(0), "depth order: contiguous depths (N) and bool valid (N)");
  std::vector<int64_t> order;
  AT_DISPATCH_FLOATING_TYPES(depths.scalar_type(), "depth_order", [&] {
    using U = std::conditional_t<sizeof(scalar_t) == 4, uint32_t, uint64_t>;
    const scalar_t* d = depths.data_ptr<scalar_t>();
    const bool* ok = valid.data_ptr<bool>();
    std::vector<U> key;
    std::vector<int64_t> id;
    for (int64_t i = 0; i < depths.size(0); ++i)
      if (ok[i]) {
        key.push_back(order_key<scalar_t, U>(d[i]));
        id.push_back(i);
      }
    order = radix_order(std::move(key), std::move(id));
  });
  return torch::tensor(order, torch::dtype(torch::kInt64));
}
