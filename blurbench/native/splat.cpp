// blurbench native CPU kernels (built on first use through torch's C++ extension mechanism).
//
// zbuffer_splat: the z-buffer of blurbench.synth.warp.warp_points in one pass over the points.
// Every point X (source camera, metres) is moved by T = [R | t] (3x4, target <- source), projected with
// fx, fy, cx, cy and OpenCV's (k1, k2, p1, p2, k3) lens model, rounded to the nearest pixel (ties to even,
// like torch.round), and competes for that pixel with the key (round(z / quantum) << shift) | index;
// the smallest key wins (an atomic compare-and-swap minimum). Returns the winning point per pixel (M for
// holes), its quantised depth, and the winner's row of `colors` [M + 1, C] (row M: the colour of holes).
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

inline void atomic_min_u64(uint64_t* addr, uint64_t value) {
  uint64_t cur = __atomic_load_n(addr, __ATOMIC_RELAXED);
  while (value < cur &&
         !__atomic_compare_exchange_n(addr, &cur, value, true, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
  }
}

}  // namespace

std::vector<torch::Tensor> zbuffer_splat(torch::Tensor X, torch::Tensor T, torch::Tensor colors, double fx,
                                         double fy, double cx, double cy, std::vector<double> dist, int64_t H,
                                         int64_t W, double near_m, double quantum) {
  TORCH_CHECK(X.device().is_cpu() && X.scalar_type() == torch::kFloat32 && X.dim() == 2 && X.size(0) == 3,
              "X must be a CPU float32 tensor [3, M]");
  TORCH_CHECK(T.device().is_cpu() && T.scalar_type() == torch::kFloat32 && T.numel() == 12,
              "T must be a CPU float32 tensor [3, 4]");
  X = X.contiguous();
  T = T.contiguous();
  const int64_t M = X.size(1);
  TORCH_CHECK(colors.device().is_cpu() && colors.scalar_type() == torch::kFloat32 && colors.dim() == 2 &&
                  colors.size(0) == M + 1,
              "colors must be a CPU float32 tensor [M + 1, C]");
  colors = colors.contiguous();
  const int64_t C = colors.size(1);
  const int64_t n_out = H * W;
  int shift = 1;
  while ((int64_t(1) << shift) <= M) ++shift;
  const uint64_t mask = (uint64_t(1) << shift) - 1;
  const uint64_t empty = UINT64_MAX;
  auto best = torch::empty({n_out}, torch::kInt64);
  uint64_t* b = reinterpret_cast<uint64_t*>(best.data_ptr<int64_t>());
  for (int64_t p = 0; p < n_out; ++p) b[p] = empty;

  const float* x0 = X.data_ptr<float>();
  const float* x1 = x0 + M;
  const float* x2 = x1 + M;
  const float* t = T.data_ptr<float>();
  double k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0;
  if (dist.size() > 0) k1 = dist[0];
  if (dist.size() > 1) k2 = dist[1];
  if (dist.size() > 2) p1 = dist[2];
  if (dist.size() > 3) p2 = dist[3];
  if (dist.size() > 4) k3 = dist[4];
  const bool lens = k1 != 0 || k2 != 0 || p1 != 0 || p2 != 0 || k3 != 0;
  const float inv_q = static_cast<float>(1.0 / quantum);
  // std::nearbyint rounds in the current mode, round-to-nearest-even by default in every thread

#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < M; ++i) {
    const float X0 = x0[i], X1 = x1[i], X2 = x2[i];
    const float y0 = t[0] * X0 + t[1] * X1 + t[2] * X2 + t[3];
    const float y1 = t[4] * X0 + t[5] * X1 + t[6] * X2 + t[7];
    const float z = t[8] * X0 + t[9] * X1 + t[10] * X2 + t[11];
    if (!(z > near_m)) continue;
    float xn = y0 / z, yn = y1 / z;
    if (lens) {
      const float r2 = xn * xn + yn * yn;
      const float radial = 1.0f + r2 * (float(k1) + r2 * (float(k2) + r2 * float(k3)));
      const float xd = xn * radial + 2.0f * float(p1) * xn * yn + float(p2) * (r2 + 2.0f * xn * xn);
      const float yd = yn * radial + float(p1) * (r2 + 2.0f * yn * yn) + 2.0f * float(p2) * xn * yn;
      xn = xd;
      yn = yd;
    }
    const float u = std::nearbyint(float(fx) * xn + float(cx));
    const float v = std::nearbyint(float(fy) * yn + float(cy));
    if (!(u >= 0.0f && u <= float(W - 1) && v >= 0.0f && v <= float(H - 1))) continue;
    const int64_t pix = static_cast<int64_t>(v) * W + static_cast<int64_t>(u);
    const uint64_t zq = static_cast<uint64_t>(std::nearbyint(z * inv_q));
    atomic_min_u64(&b[pix], (zq << shift) | static_cast<uint64_t>(i));
  }

  auto winner = torch::empty({n_out}, torch::kInt64);
  auto depth = torch::empty({n_out}, torch::kFloat32);
  auto out = torch::empty({n_out, C}, torch::kFloat32);
  int64_t* w = winner.data_ptr<int64_t>();
  float* d = depth.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < n_out; ++p) {
    int64_t k;
    if (b[p] == empty) {
      k = M;
      d[p] = 0.0f;
    } else {
      k = static_cast<int64_t>(b[p] & mask);
      d[p] = static_cast<float>(static_cast<double>(b[p] >> shift) * quantum);
    }
    w[p] = k;
    for (int64_t c = 0; c < C; ++c) o[p * C + c] = col[k * C + c];
  }
  return {winner, depth, out};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // without the GIL: the body touches no Python object (see raster.cpp)
  m.def("zbuffer_splat", &zbuffer_splat, pybind11::call_guard<pybind11::gil_scoped_release>(),
        "z-buffered point splat (see splat.cpp)");
}
