// EWA projection in C++: projection.project's forward and its backward, and could_be_visible (the view cull's
// mask), one Gaussian at a time, in parallel. projection.py is the reference (and passes the constants: near
// plane, low-pass, cut-off), native.py the autograd glue. float32 and float64 (so the tests compare with torch in
// float64 too).
//
// World frame: the engine's; the camera world-to-camera (R, t) in OpenCV axes (x right, y down, z forward), K in
// OpenCV pixels. Quaternions (w, x, y, z), not necessarily unit; scales linear (standard deviations).
#include <torch/extension.h>

#include <cmath>
#include <vector>

namespace {

template <typename T>
struct Camera {
  T R[9], t[3], fx, fy, cx, cy;
  int64_t width, height;
  T near, low_pass, cutoff;
  T ux_lo() const { return T(-1.3) * (cx + T(0.5)) / fx; }
  T ux_hi() const { return T(1.3) * (T(width) - T(0.5) - cx) / fx; }
  T uy_lo() const { return T(-1.3) * (cy + T(0.5)) / fy; }
  T uy_hi() const { return T(1.3) * (T(height) - T(0.5) - cy) / fy; }
};

template <typename T>
Camera<T> camera(const torch::Tensor& w2c, const torch::Tensor& K, int64_t width, int64_t height, double near,
                 double low_pass, double cutoff) {
  auto v = w2c.to(torch::kFloat64).contiguous();
  auto k = K.to(torch::kFloat64).contiguous();
  const double* W = v.data_ptr<double>();
  const double* k9 = k.data_ptr<double>();
  Camera<T> c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = T(W[4 * i + j]);
    c.t[i] = T(W[4 * i + 3]);
  }
  c.fx = T(k9[0]), c.fy = T(k9[4]), c.cx = T(k9[2]), c.cy = T(k9[5]);
  c.width = width, c.height = height;
  c.near = T(near), c.low_pass = T(low_pass), c.cutoff = T(cutoff);
  return c;
}

// The unit quaternion's rotation matrix, row-major.
template <typename T>
inline void rotmat(const T* q, T* Rq, T& norm) {
  norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const T w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
  Rq[0] = 1 - 2 * (y * y + z * z), Rq[1] = 2 * (x * y - w * z), Rq[2] = 2 * (x * z + w * y);
  Rq[3] = 2 * (x * y + w * z), Rq[4] = 1 - 2 * (x * x + z * z), Rq[5] = 2 * (y * z - w * x);
  Rq[6] = 2 * (x * z - w * y), Rq[7] = 2 * (y * z + w * x), Rq[8] = 1 - 2 * (x * x + y * y);
}

// What forward and backward share for one Gaussian.
template <typename T>
struct Local {
  T cam[3], zs, ux, uy, P[6], M[9], Rq[9], qnorm, rows[6], a, b, c, det;
  bool front, ux_in, uy_in;
};

// projection._camera_frame for one centre: camera-frame position, in front of the near plane, z safe to divide by.
template <typename T>
inline void camera_frame(const Camera<T>& C, const T* mean, T* cam, bool& front, T& zs) {
  for (int i = 0; i < 3; ++i)
    cam[i] = C.R[3 * i] * mean[0] + C.R[3 * i + 1] * mean[1] + C.R[3 * i + 2] * mean[2] + C.t[i];
  front = cam[2] > C.near;
  zs = front ? cam[2] : T(1);
}

template <typename T>
inline void local(const Camera<T>& C, const T* mean, const T* q, const T* s, Local<T>& L) {
  camera_frame(C, mean, L.cam, L.front, L.zs);
  const T rx = L.cam[0] / L.zs, ry = L.cam[1] / L.zs;
  L.ux = std::min(std::max(rx, C.ux_lo()), C.ux_hi());
  L.uy = std::min(std::max(ry, C.uy_lo()), C.uy_hi());
  L.ux_in = rx >= C.ux_lo() && rx <= C.ux_hi();  // torch.clamp passes the gradient inside, bounds included
  L.uy_in = ry >= C.uy_lo() && ry <= C.uy_hi();
  // J (2x3) = [[fx/z, 0, -fx ux/z], [0, fy/z, -fy uy/z]]; P = J R
  const T j00 = C.fx / L.zs, j02 = -C.fx * L.ux / L.zs, j11 = C.fy / L.zs, j12 = -C.fy * L.uy / L.zs;
  for (int k = 0; k < 3; ++k) {
    L.P[k] = j00 * C.R[k] + j02 * C.R[6 + k];
    L.P[3 + k] = j11 * C.R[3 + k] + j12 * C.R[6 + k];
  }
  rotmat(q, L.Rq, L.qnorm);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) L.M[3 * i + j] = L.Rq[3 * i + j] * s[j];
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j)
      L.rows[3 * r + j] = L.P[3 * r] * L.M[j] + L.P[3 * r + 1] * L.M[3 + j] + L.P[3 * r + 2] * L.M[6 + j];
  const T* r0 = L.rows;
  const T* r1 = L.rows + 3;
  L.a = r0[0] * r0[0] + r0[1] * r0[1] + r0[2] * r0[2] + C.low_pass;
  L.b = r0[0] * r1[0] + r0[1] * r1[1] + r0[2] * r1[2];
  L.c = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2] + C.low_pass;
  L.det = L.a * L.c - L.b * L.b;
}

}  // namespace

// means2d (N, 2), depths (N), conics (N, 3), radii (N), valid (N) as projection.project returns them.
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor w2c, torch::Tensor K, int64_t width, int64_t height,
                                           double near, double low_pass, double cutoff) {
  TORCH_CHECK(means.is_contiguous() && quats.is_contiguous() && scales.is_contiguous(), "contiguous inputs");
  const int64_t N = means.size(0);
  auto opts = means.options();
  auto means2d = torch::empty({N, 2}, opts), depths = torch::empty({N}, opts), conics = torch::empty({N, 3}, opts);
  auto radii = torch::empty({N}, opts);
  auto valid = torch::empty({N}, opts.dtype(torch::kBool));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    using T = scalar_t;
    const Camera<T> C = camera<T>(w2c, K, width, height, near, low_pass, cutoff);
    const T* m = means.data_ptr<T>();
    const T* q = quats.data_ptr<T>();
    const T* s = scales.data_ptr<T>();
    T* m2 = means2d.data_ptr<T>();
    T* d = depths.data_ptr<T>();
    T* co = conics.data_ptr<T>();
    T* ra = radii.data_ptr<T>();
    bool* va = valid.data_ptr<bool>();
    at::parallel_for(0, N, 2048, [&](int64_t i0, int64_t i1) {
      Local<T> L;
      for (int64_t i = i0; i < i1; ++i) {
        local(C, m + 3 * i, q + 4 * i, s + 3 * i, L);
        bool ok = L.front && L.det > 0;
        const T det = ok ? L.det : T(1);
        co[3 * i] = L.c / det, co[3 * i + 1] = -L.b / det, co[3 * i + 2] = L.a / det;
        const T u = C.fx * L.cam[0] / L.zs + C.cx, v = C.fy * L.cam[1] / L.zs + C.cy;
        m2[2 * i] = u, m2[2 * i + 1] = v;
        d[i] = L.cam[2];
        const T mid = T(0.5) * (L.a + L.c);
        const T lam = mid + std::sqrt(std::max(mid * mid - det, T(0.1)));
        const T r = std::ceil(C.cutoff * std::sqrt(lam));
        ok = ok && u + r >= 0 && u - r <= T(width - 1) && v + r >= 0 && v - r <= T(height - 1);
        va[i] = ok;
        ra[i] = ok ? r : T(0);
      }
    });
  });
  return {means2d, depths, conics, radii, valid};
}

// projection.could_be_visible's mask (N): which Gaussians could draw a pixel, from their centres and scales only,
// the same bound in one pass (the view cull runs it over the whole set every step).
torch::Tensor could_be_visible(torch::Tensor means, torch::Tensor scales, torch::Tensor w2c, torch::Tensor K,
                               int64_t width, int64_t height, double near, double low_pass, double cutoff) {
  TORCH_CHECK(means.is_contiguous() && scales.is_contiguous(), "contiguous inputs");
  const int64_t N = means.size(0);
  auto keep = torch::empty({N}, means.options().dtype(torch::kBool));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "could_be_visible", [&] {
    using T = scalar_t;
    const Camera<T> C = camera<T>(w2c, K, width, height, near, low_pass, cutoff);
    const T* m = means.data_ptr<T>();
    const T* s = scales.data_ptr<T>();
    bool* k = keep.data_ptr<bool>();
    at::parallel_for(0, N, 4096, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        T cam[3], zs;
        bool front;
        camera_frame(C, m + 3 * i, cam, front, zs);
        const T ux = std::min(std::max(cam[0] / zs, C.ux_lo()), C.ux_hi());
        const T uy = std::min(std::max(cam[1] / zs, C.uy_lo()), C.uy_hi());
        const T j_frob2 = (C.fx * C.fx * (1 + ux * ux) + C.fy * C.fy * (1 + uy * uy)) / (zs * zs);
        const T* si = s + 3 * i;
        // + sqrt(0.1): project clamps its discriminant there; summed in projection.py's order
        const T ss = si[0] * si[0] + si[1] * si[1] + si[2] * si[2];
        const T bound = j_frob2 * ss + T(2) * C.low_pass + std::sqrt(T(0.1));
        const T r = std::ceil(C.cutoff * std::sqrt(bound)) + 1;  // + 1: float rounding at the edge
        const T u = C.fx * cam[0] / zs + C.cx, v = C.fy * cam[1] / zs + C.cy;
        k[i] = front && u + r >= 0 && u - r <= T(width - 1) && v + r >= 0 && v - r <= T(height - 1);
      }
    });
  });
  return keep;
}

// d/d means (N, 3), quats (N, 4), scales (N, 3) from d/d means2d, depths, conics, through the same branches as
// the reference's autograd (the near plane, the Jacobian's clamp, det = 1 where the covariance is degenerate).
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor w2c, torch::Tensor K, int64_t width, int64_t height,
                                            double near, double low_pass, double cutoff, torch::Tensor g_means2d,
                                            torch::Tensor g_depths, torch::Tensor g_conics) {
  const int64_t N = means.size(0);
  auto g_means = torch::zeros_like(means), g_quats = torch::zeros_like(quats), g_scales = torch::zeros_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    using T = scalar_t;
    const Camera<T> C = camera<T>(w2c, K, width, height, near, low_pass, cutoff);
    const T* m = means.data_ptr<T>();
    const T* q = quats.data_ptr<T>();
    const T* s = scales.data_ptr<T>();
    const T* gm2 = g_means2d.data_ptr<T>();
    const T* gd = g_depths.data_ptr<T>();
    const T* gco = g_conics.data_ptr<T>();
    T* gM = g_means.data_ptr<T>();
    T* gQ = g_quats.data_ptr<T>();
    T* gS = g_scales.data_ptr<T>();
    at::parallel_for(0, N, 2048, [&](int64_t i0, int64_t i1) {
      Local<T> L;
      for (int64_t i = i0; i < i1; ++i) {
        local(C, m + 3 * i, q + 4 * i, s + 3 * i, L);
        T g_cam[3] = {0, 0, gd[i]};
        T g_zs = 0;
        // means2d = (fx x / zs + cx, fy y / zs + cy)
        const T gu = gm2[2 * i], gv = gm2[2 * i + 1];
        g_cam[0] += gu * C.fx / L.zs;
        g_cam[1] += gv * C.fy / L.zs;
        g_zs -= (gu * C.fx * L.cam[0] + gv * C.fy * L.cam[1]) / (L.zs * L.zs);
        const bool ok = L.front && L.det > 0;
        const T D = ok ? L.det : T(1);
        const T g0 = gco[3 * i], g1 = gco[3 * i + 1], g2 = gco[3 * i + 2];
        // conics = (c, -b, a) / D, D = ac - b^2 (a constant 1 where not valid)
        T gA = g2 / D, gB = -g1 / D, gC = g0 / D;
        if (ok) {
          const T gD = -(g0 * L.c - g1 * L.b + g2 * L.a) / (D * D);
          gA += gD * L.c, gB += gD * (-2 * L.b), gC += gD * L.a;
        }
        // a = r0.r0 + lp, b = r0.r1, c = r1.r1 + lp
        T g_rows[6];
        for (int j = 0; j < 3; ++j) {
          g_rows[j] = 2 * gA * L.rows[j] + gB * L.rows[3 + j];
          g_rows[3 + j] = gB * L.rows[j] + 2 * gC * L.rows[3 + j];
        }
        // rows = P M: dP = g_rows M^T, dM = P^T g_rows
        T gP[6], gMm[9];
        for (int r = 0; r < 2; ++r)
          for (int k = 0; k < 3; ++k)
            gP[3 * r + k] = g_rows[3 * r] * L.M[3 * k] + g_rows[3 * r + 1] * L.M[3 * k + 1] +
                            g_rows[3 * r + 2] * L.M[3 * k + 2];
        for (int k = 0; k < 3; ++k)
          for (int j = 0; j < 3; ++j) gMm[3 * k + j] = L.P[k] * g_rows[j] + L.P[3 + k] * g_rows[3 + j];
        // P = J R: dJ = dP R^T (only J's non-zero entries matter)
        T gj00 = 0, gj02 = 0, gj11 = 0, gj12 = 0;
        for (int k = 0; k < 3; ++k) {
          gj00 += gP[k] * C.R[k], gj02 += gP[k] * C.R[6 + k];
          gj11 += gP[3 + k] * C.R[3 + k], gj12 += gP[3 + k] * C.R[6 + k];
        }
        const T z2 = L.zs * L.zs;
        g_zs += -gj00 * C.fx / z2 - gj11 * C.fy / z2 + gj02 * C.fx * L.ux / z2 + gj12 * C.fy * L.uy / z2;
        const T g_ux = -gj02 * C.fx / L.zs, g_uy = -gj12 * C.fy / L.zs;
        if (L.ux_in) g_cam[0] += g_ux / L.zs, g_zs -= g_ux * L.cam[0] / z2;
        if (L.uy_in) g_cam[1] += g_uy / L.zs, g_zs -= g_uy * L.cam[1] / z2;
        if (L.front) g_cam[2] += g_zs;
        for (int j = 0; j < 3; ++j)
          gM[3 * i + j] = C.R[j] * g_cam[0] + C.R[3 + j] * g_cam[1] + C.R[6 + j] * g_cam[2];
        // M = Rq diag(s)
        T gR[9];
        for (int k = 0; k < 3; ++k) {
          for (int j = 0; j < 3; ++j) gR[3 * k + j] = gMm[3 * k + j] * s[3 * i + j];
        }
        for (int j = 0; j < 3; ++j)
          gS[3 * i + j] = gMm[j] * L.Rq[j] + gMm[3 + j] * L.Rq[3 + j] + gMm[6 + j] * L.Rq[6 + j];
        // Rq of the unit quaternion qn = q / |q|
        const T* qi = q + 4 * i;
        const T w = qi[0] / L.qnorm, x = qi[1] / L.qnorm, y = qi[2] / L.qnorm, z = qi[3] / L.qnorm;
        const T gw = 2 * (-z * gR[1] + y * gR[2] + z * gR[3] - x * gR[5] - y * gR[6] + x * gR[7]);
        const T gx = 2 * (y * gR[1] + z * gR[2] + y * gR[3] - 2 * x * gR[4] - w * gR[5] + z * gR[6] + w * gR[7] -
                          2 * x * gR[8]);
        const T gy = 2 * (-2 * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + z * gR[5] - w * gR[6] + z * gR[7] -
                          2 * y * gR[8]);
        const T gz = 2 * (-2 * z * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] - 2 * z * gR[4] + y * gR[5] +
                          x * gR[6] + y * gR[7]);
        const T dot = w * gw + x * gx + y * gy + z * gz;
        gQ[4 * i] = (gw - w * dot) / L.qnorm, gQ[4 * i + 1] = (gx - x * dot) / L.qnorm;
        gQ[4 * i + 2] = (gy - y * dot) / L.qnorm, gQ[4 * i + 3] = (gz - z * dot) / L.qnorm;
      }
    });
  });
  return {g_means, g_quats, g_scales};
}
