// blurbench native CPU kernel for dense RGB-D tracking (blurbench.slam.tracking): the per-iteration work of one
// pyramid level in one pass over the selected reference pixels, instead of ~60 small torch operations.
//
// The torch reference is tracking._TorchOps (the functions _evaluate, _cost, _normal_equations and
// robust_scale); this file computes the same quantities with the same formulas, in float32 where the reference is
// float32 and with float64 sums (the reference sums the cost in float32), so results agree to rounding
// (tests/test_track_native.py). Single-threaded: a level has at most a few thousand pixels, and a fixed order of
// summation keeps a run bit-reproducible.
//
// evaluate(X [N,3], I [N], stack [1,7,H,W], fx, fy, cx, cy, M [12] = row-major [R | t] of T_cur_ref, a, b,
//          min_depth, max_depth, use_depth, depth_noise_power) -> E [N, 13] float32, columns:
//   0 r_I = I_cur(π(P)) - (a·I_ref + b)      1 m_I (1: P in front and π(P) inside the image)
//   2 r_D = D_cur(π(P)) - Z                 3 m_D (1: also a valid current depth in [min, max])
//   4..6 P = R X + t (current camera, m)    7, 8 ∂I/∂u, ∂I/∂v sampled at π(P)
//   9, 10 ∂ρ/∂u, ∂ρ/∂v (ρ = 1/D) sampled    11 D_cur = 1/ρ (0 when invalid)   12 Z'^p, the depth-noise scale
// Sampling is bilinear with border padding on pixel coordinates (grid_sample, align_corners=True).
//
// medians(E, use_depth) -> [median |r_I| over m_I, median |r_D / dscale| over m_D] (-1 when empty; the lower
//   median for an even count, as torch.median).
// cost(E, sI, sD, wI, wD, kernel, kI, kD, nu) -> Σ wI·ρ(r_I/sI) + Σ wD·ρ(r_D/(sD·dscale)) (kernel 0: Huber with
//   thresholds kI, kD; 1: Student-t with ν).
// normal_equations(E, I, sI, sD, wI, wD, kernel, kI, kD, nu, fx, fy) -> [72] float64: H [8,8] row-major then
//   g [8] over (δ = (ρ, ω), a, b) of the IRLS-weighted normalised residuals.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int kCols = 13;

inline float robust_weight(float x, int kernel, float k, float nu) {
  if (kernel == 0) return std::min(1.0f, k / std::max(std::fabs(x), 1e-30f));
  return (nu + 1.0f) / (nu + x * x);
}

inline double robust_cost(double x, int kernel, double k, double nu) {
  if (kernel == 0) {
    const double a = std::fabs(x);
    return a <= k ? 0.5 * x * x : k * a - 0.5 * k * k;
  }
  return 0.5 * (nu + 1.0) * std::log1p(x * x / nu);
}

inline void check_e(const torch::Tensor& E) {
  TORCH_CHECK(E.device().is_cpu() && E.scalar_type() == torch::kFloat32 && E.dim() == 2 && E.size(1) == kCols &&
                  E.is_contiguous(),
              "E must be a contiguous CPU float32 tensor [N, 13] from evaluate()");
}

// H += w J Jᵀ (upper triangle of the first n rows/columns) and g += w x J
inline void accumulate(double* H, double* g, const double* J, int n, double w, double x) {
  for (int i = 0; i < n; ++i) {
    const double wi = w * J[i];
    g[i] += wi * x;
    for (int j = i; j < n; ++j) H[i * 8 + j] += wi * J[j];
  }
}

}  // namespace

torch::Tensor evaluate(torch::Tensor X, torch::Tensor I, torch::Tensor stack, double fx, double fy, double cx,
                       double cy, std::vector<double> M, double a, double b, double min_depth, double max_depth,
                       bool use_depth, double depth_noise_power) {
  TORCH_CHECK(X.device().is_cpu() && X.scalar_type() == torch::kFloat32 && X.dim() == 2 && X.size(1) == 3,
              "X must be a CPU float32 tensor [N, 3]");
  TORCH_CHECK(I.device().is_cpu() && I.scalar_type() == torch::kFloat32 && I.numel() == X.size(0),
              "I must be a CPU float32 tensor [N]");
  TORCH_CHECK(stack.device().is_cpu() && stack.scalar_type() == torch::kFloat32 && stack.dim() == 4 &&
                  stack.size(0) == 1 && stack.size(1) == 7,
              "stack must be a CPU float32 tensor [1, 7, H, W]");
  TORCH_CHECK(M.size() == 12, "M must hold the 12 entries of [R | t] (row-major)");
  X = X.contiguous();
  I = I.contiguous();
  stack = stack.contiguous();
  const int64_t N = X.size(0), H = stack.size(2), W = stack.size(3), HW = H * W;
  auto E = torch::empty({N, kCols}, X.options());
  const float* x = X.data_ptr<float>();
  const float* in = I.data_ptr<float>();
  const float* s = stack.data_ptr<float>();
  float* e = E.data_ptr<float>();
  float R[12];
  for (int i = 0; i < 12; ++i) R[i] = static_cast<float>(M[i]);
  const float ffx = static_cast<float>(fx), ffy = static_cast<float>(fy), fcx = static_cast<float>(cx),
              fcy = static_cast<float>(cy), fa = static_cast<float>(a), fb = static_cast<float>(b),
              zmin = static_cast<float>(min_depth), zmax = static_cast<float>(max_depth);
  const float sx = 2.0f / static_cast<float>(std::max<int64_t>(W - 1, 1));
  const float sy = 2.0f / static_cast<float>(std::max<int64_t>(H - 1, 1));
  const float wm1 = static_cast<float>(W - 1), hm1 = static_cast<float>(H - 1);
  for (int64_t n = 0; n < N; ++n) {
    const float X0 = x[3 * n], X1 = x[3 * n + 1], X2 = x[3 * n + 2];
    const float P0 = X0 * R[0] + X1 * R[1] + X2 * R[2] + R[3];
    const float P1 = X0 * R[4] + X1 * R[5] + X2 * R[6] + R[7];
    const float P2 = X0 * R[8] + X1 * R[9] + X2 * R[10] + R[11];
    const float zs = std::max(P2, 1e-6f);
    const float u = ffx * P0 / zs + fcx;
    const float v = ffy * P1 / zs + fcy;
    const bool inside = P2 > zmin && u >= 0.0f && u <= wm1 && v >= 0.0f && v <= hm1;
    // grid_sample's round trip through normalised coordinates (align_corners=True), then border clipping
    float ix = ((u * sx - 1.0f) + 1.0f) / 2.0f * wm1;
    float iy = ((v * sy - 1.0f) + 1.0f) / 2.0f * hm1;
    ix = std::min(std::max(ix, 0.0f), wm1);
    iy = std::min(std::max(iy, 0.0f), hm1);
    if (!std::isfinite(ix)) ix = 0.0f;  // torch clips NaN coordinates to the border too
    if (!std::isfinite(iy)) iy = 0.0f;
    const int64_t x0 = static_cast<int64_t>(std::floor(ix)), y0 = static_cast<int64_t>(std::floor(iy));
    const float wx = ix - static_cast<float>(x0), wy = iy - static_cast<float>(y0);
    const bool inx1 = x0 + 1 < W, iny1 = y0 + 1 < H;
    const float w00 = (1.0f - wx) * (1.0f - wy), w01 = wx * (1.0f - wy), w10 = (1.0f - wx) * wy, w11 = wx * wy;
    const int64_t p00 = y0 * W + x0;
    float smp[7];
    for (int c = 0; c < 7; ++c) {
      const float* ch = s + c * HW;
      float val = w00 * ch[p00];
      if (inx1) val += w01 * ch[p00 + 1];
      if (iny1) val += w10 * ch[p00 + W];
      if (inx1 && iny1) val += w11 * ch[p00 + W + 1];
      smp[c] = val;
    }
    float* row = e + n * kCols;
    row[0] = smp[0] - (fa * in[n] + fb);
    row[1] = inside ? 1.0f : 0.0f;
    float dc = 0.0f, md = 0.0f;
    if (use_depth) {
      const bool ok = smp[6] > 0.999f;
      dc = ok ? 1.0f / smp[3] : 0.0f;
      md = (inside && ok && dc >= zmin && dc <= zmax) ? 1.0f : 0.0f;
    }
    row[2] = use_depth ? dc - P2 : 0.0f;
    row[3] = md;
    row[4] = P0;
    row[5] = P1;
    row[6] = P2;
    row[7] = smp[1];
    row[8] = smp[2];
    row[9] = smp[4];
    row[10] = smp[5];
    row[11] = dc;
    row[12] = depth_noise_power != 0.0 ? std::pow(zs, static_cast<float>(depth_noise_power)) : 1.0f;
  }
  return E;
}

std::vector<double> medians(torch::Tensor E, bool use_depth) {
  check_e(E);
  const int64_t N = E.size(0);
  const float* e = E.data_ptr<float>();
  std::vector<float> rI, rD;
  rI.reserve(N);
  if (use_depth) rD.reserve(N);
  for (int64_t n = 0; n < N; ++n) {
    const float* row = e + n * kCols;
    if (row[1] > 0.5f) rI.push_back(std::fabs(row[0]));
    if (use_depth && row[3] > 0.5f) rD.push_back(std::fabs(row[2] / row[12]));
  }
  auto median = [](std::vector<float>& v) -> double {
    if (v.empty()) return -1.0;
    const size_t k = (v.size() - 1) / 2;
    std::nth_element(v.begin(), v.begin() + k, v.end());
    return static_cast<double>(v[k]);
  };
  return {median(rI), median(rD)};
}

double cost(torch::Tensor E, double sI, double sD, double wI, double wD, int64_t kernel, double kI, double kD,
            double nu) {
  check_e(E);
  const int64_t N = E.size(0);
  const float* e = E.data_ptr<float>();
  double cI = 0.0, cD = 0.0;
  const float fsI = static_cast<float>(sI), fsD = static_cast<float>(sD);
  for (int64_t n = 0; n < N; ++n) {
    const float* row = e + n * kCols;
    if (wI > 0 && row[1] > 0.5f) cI += robust_cost(static_cast<double>(row[0] / fsI), kernel, kI, nu);
    if (wD > 0 && row[3] > 0.5f) cD += robust_cost(static_cast<double>(row[2] / (fsD * row[12])), kernel, kD, nu);
  }
  return wI * cI + wD * cD;
}

std::vector<double> normal_equations(torch::Tensor E, torch::Tensor I, double sI, double sD, double wI, double wD,
                                     int64_t kernel, double kI, double kD, double nu, double fx, double fy) {
  check_e(E);
  TORCH_CHECK(I.device().is_cpu() && I.scalar_type() == torch::kFloat32 && I.numel() == E.size(0),
              "I must be a CPU float32 tensor [N]");
  I = I.contiguous();
  const int64_t N = E.size(0);
  const float* e = E.data_ptr<float>();
  const float* in = I.data_ptr<float>();
  std::vector<double> out(72, 0.0);
  double* Hm = out.data();
  double* g = out.data() + 64;
  const float ffx = static_cast<float>(fx), ffy = static_cast<float>(fy);
  const float fsI = static_cast<float>(sI), fsD = static_cast<float>(sD);
  const float fkI = static_cast<float>(kI), fkD = static_cast<float>(kD), fnu = static_cast<float>(nu);
  double J[8];
  // (gu, gv)·∂π/∂P, then the rows (g, P × g) of the pose Jacobian
  auto pose_rows = [&](float gu, float gv, const float* P, bool depth_term, float* out6) {
    const float iz = 1.0f / std::max(P[2], 1e-6f);
    const float A = gu * ffx * iz, B = gv * ffy * iz;
    float C = -(A * P[0] + B * P[1]) * iz;
    if (depth_term) C -= 1.0f;
    out6[0] = A;
    out6[1] = B;
    out6[2] = C;
    out6[3] = P[1] * C - P[2] * B;
    out6[4] = P[2] * A - P[0] * C;
    out6[5] = P[0] * B - P[1] * A;
  };
  for (int64_t n = 0; n < N; ++n) {
    const float* row = e + n * kCols;
    const float* P = row + 4;
    float j6[6];
    if (wI > 0 && row[1] > 0.5f) {
      pose_rows(row[7], row[8], P, false, j6);
      for (int i = 0; i < 6; ++i) J[i] = static_cast<double>(j6[i] / fsI);
      J[6] = static_cast<double>(-in[n] / fsI);
      J[7] = static_cast<double>(-1.0f / fsI);
      const float xr = row[0] / fsI;
      const double w = static_cast<double>(static_cast<float>(wI) * robust_weight(xr, static_cast<int>(kernel),
                                                                                    fkI, fnu));
      accumulate(Hm, g, J, 8, w, static_cast<double>(xr));
    }
    if (wD > 0 && row[3] > 0.5f) {
      const float d2 = row[11] * row[11];
      pose_rows(-d2 * row[9], -d2 * row[10], P, true, j6);
      const float ds = fsD * row[12];
      for (int i = 0; i < 6; ++i) J[i] = static_cast<double>(j6[i] / ds);
      const float xr = row[2] / ds;
      const double w = static_cast<double>(static_cast<float>(wD) * robust_weight(xr, static_cast<int>(kernel),
                                                                                    fkD, fnu));
      accumulate(Hm, g, J, 6, w, static_cast<double>(xr));
    }
  }
  for (int i = 0; i < 8; ++i)
    for (int j = 0; j < i; ++j) Hm[i * 8 + j] = Hm[j * 8 + i];
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // without the GIL: the bodies touch no Python object (see raster.cpp)
  const auto nogil = pybind11::call_guard<pybind11::gil_scoped_release>();
  m.def("evaluate", &evaluate, nogil, "warp, sample and residuals of one level (see track.cpp)");
  m.def("medians", &medians, nogil, "medians of the absolute residuals (see track.cpp)");
  m.def("cost", &cost, nogil, "robust cost (see track.cpp)");
  m.def("normal_equations", &normal_equations, nogil, "IRLS normal equations (see track.cpp)");
}
