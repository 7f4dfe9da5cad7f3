// blurbench native CPU kernel: the mean SSIM of blurbench.ssim (scikit-image's definition: Gaussian window
// σ = 1.5, 11 taps, half-sample symmetric reflection at the borders, population moments, border included in the
// mean) and its gradient with respect to the prediction, in one pass each (the mapping loss calls it every
// iteration; the torch reference, blurbench.ssim._BandedBlur and _ssim_chw, is ~8 separate passes over the image
// plus autograd's).
//
// ssim_mean(x [C,H,W], y [C,H,W], taps [11], c1, c2, need_grad) -> [mean SSIM (0-d), dS/dx [C,H,W] (empty when
//   not need_grad)], float32 or float64 like x. With μ = G∗·, the map S = (2μxμy + c1)(2σxy + c2) /
//   ((μx² + μy² + c1)(σx² + σy² + c2)) and its mean over C·H·W; the gradient is
//   dS/dx = Gᵀ∗A + 2x·(Gᵀ∗B) + y·(Gᵀ∗Cxy) with A, B, Cxy the partial derivatives of the mean with respect to
//   μx, μxx = G∗x², μxy = G∗xy at every pixel, and Gᵀ the transposed (scatter) filter, reflection included.
// Independent tasks run in parallel (OpenMP); within a task the order of every sum is fixed, so results do not
// depend on the thread count.
#include <torch/extension.h>

#include <algorithm>
#include <vector>

namespace {

inline int64_t reflect(int64_t i, int64_t n) {  // half-sample symmetric: d c b a | a b c d | d c b a
  if (i < 0) return -i - 1;
  if (i >= n) return 2 * n - 1 - i;
  return i;
}

// out = G∗in on one [H, W] plane (rows, then columns); tmp: H·W scratch, row: W + 2r scratch. Every output is
// one sum over the taps in a register (in tap order), vectorised across the row.
template <typename T>
void blur(const T* in, T* out, T* tmp, T* row, int64_t H, int64_t W, const T* t, int r) {
  const int taps = 2 * r + 1;
  std::vector<const T*> src(taps);
  for (int64_t i = 0; i < H; ++i) {  // along the columns (y direction): tmp[i] = Σ_k t[k] in[refl(i+k-r)]
    for (int k = 0; k < taps; ++k) src[k] = in + reflect(i + k - r, H) * W;
    T* o = tmp + i * W;
    for (int64_t j0 = 0; j0 < W; j0 += 64) {
      const int64_t j1 = std::min<int64_t>(W, j0 + 64);
      T acc[64];
      for (int64_t j = j0; j < j1; ++j) acc[j - j0] = t[0] * src[0][j];
      for (int k = 1; k < taps; ++k) {
        const T tk = t[k];
        const T* sk = src[k];
#pragma omp simd
        for (int64_t j = j0; j < j1; ++j) acc[j - j0] += tk * sk[j];
      }
      for (int64_t j = j0; j < j1; ++j) o[j] = acc[j - j0];
    }
  }
  for (int64_t i = 0; i < H; ++i) {  // along each row (x direction)
    const T* s = tmp + i * W;
    for (int64_t j = -r; j < W + r; ++j) row[j + r] = s[reflect(j, W)];
    T* o = out + i * W;
    for (int64_t j0 = 0; j0 < W; j0 += 64) {
      const int64_t j1 = std::min<int64_t>(W, j0 + 64);
      T acc[64];
      for (int64_t j = j0; j < j1; ++j) acc[j - j0] = t[0] * row[j];
      for (int k = 1; k < taps; ++k) {
        const T tk = t[k];
        const T* sk = row + k;
#pragma omp simd
        for (int64_t j = j0; j < j1; ++j) acc[j - j0] += tk * sk[j];
      }
      for (int64_t j = j0; j < j1; ++j) o[j] = acc[j - j0];
    }
  }
}

// out = Gᵀ∗in: the transpose of blur() (columns, then rows; each tap scattered back through the reflection)
template <typename T>
void blur_transposed(const T* in, T* out, T* tmp, T* row, int64_t H, int64_t W, const T* t, int r) {
  const int taps = 2 * r + 1;
  for (int64_t i = 0; i < H; ++i) {  // transpose of the x pass: row[j + k] += t[k] in[j], then fold row back
    const T* g = in + i * W;
    for (int64_t j = 0; j < W + 2 * r; ++j) row[j] = 0;
    for (int k = 0; k < taps; ++k) {
      const T tk = t[k];
      T* d = row + k;
      for (int64_t j = 0; j < W; ++j) d[j] += tk * g[j];
    }
    T* o = tmp + i * W;
    for (int64_t j = 0; j < W; ++j) o[j] = row[j + r];
    for (int64_t j = -r; j < 0; ++j) o[reflect(j, W)] += row[j + r];
    for (int64_t j = W; j < W + r; ++j) o[reflect(j, W)] += row[j + r];
  }
  const int64_t n = H * W;
  for (int64_t p = 0; p < n; ++p) out[p] = 0;
  for (int64_t i = 0; i < H; ++i) {  // transpose of the y pass: out[refl(i+k-r)] += t[k] tmp[i]
    const T* g = tmp + i * W;
    for (int k = 0; k < taps; ++k) {
      T* d = out + reflect(i + k - r, H) * W;
      const T tk = t[k];
      for (int64_t j = 0; j < W; ++j) d[j] += tk * g[j];
    }
  }
}

// The work in independent tasks (OpenMP, dynamic): the 5·C blurred moments, the per-pixel map and its partial
// derivatives per channel, the 3·C transposed blurs, the gradient per channel. Every task sums in a fixed order.
template <typename T>
void ssim_channels(const T* x, const T* y, T* g, int64_t C, int64_t H, int64_t W, const T* t, int r, double c1d,
                   double c2d, double* sums) {
  const int64_t n = H * W;
  const T c1 = static_cast<T>(c1d), c2 = static_cast<T>(c2d);
  const T inv_n = static_cast<T>(1.0 / static_cast<double>(C * n));
  std::vector<T> mu(5 * C * n);  // per channel: μx, μy, μxx, μyy, μxy
  std::vector<T> part(g ? 3 * C * n : 0);  // per channel: A, B, Cxy, then Gᵀ of each
#pragma omp parallel
  {
    std::vector<T> tmp(n), prod(n), row(W + 2 * r), tout(n);
#pragma omp for schedule(dynamic)
    for (int64_t task = 0; task < 5 * C; ++task) {
      const int64_t c = task / 5, k = task % 5;
      const T *xc = x + c * n, *yc = y + c * n;
      const T* src = k == 0 ? xc : k == 1 ? yc : prod.data();
      if (k == 2) for (int64_t p = 0; p < n; ++p) prod[p] = xc[p] * xc[p];
      if (k == 3) for (int64_t p = 0; p < n; ++p) prod[p] = yc[p] * yc[p];
      if (k == 4) for (int64_t p = 0; p < n; ++p) prod[p] = xc[p] * yc[p];
      blur(src, mu.data() + task * n, tmp.data(), row.data(), H, W, t, r);
    }
#pragma omp for schedule(static)
    for (int64_t c = 0; c < C; ++c) {
      const T *ux = mu.data() + 5 * c * n, *uy = ux + n, *uxx = uy + n, *uyy = uxx + n, *uxy = uyy + n;
      T *A = g ? part.data() + 3 * c * n : nullptr, *B = A ? A + n : nullptr, *Cxy = B ? B + n : nullptr;
      double s = 0.0;
      for (int64_t p = 0; p < n; ++p) {
        const T mx = ux[p], my = uy[p];
        const T vx = uxx[p] - mx * mx, vy = uyy[p] - my * my, vxy = uxy[p] - mx * my;
        const T n1 = 2 * mx * my + c1, n2 = 2 * vxy + c2, d1 = mx * mx + my * my + c1, d2 = vx + vy + c2;
        const T dd = d1 * d2;
        const T S = (n1 * n2) / dd;
        s += static_cast<double>(S);
        if (A) {  // ∂S/∂μx, ∂S/∂μxx, ∂S/∂μxy (μy, μyy fixed), times 1/N for the mean
          A[p] = inv_n * (2 * my * (n2 - n1) / dd - 2 * mx * S / d1 + 2 * mx * S / d2);
          B[p] = inv_n * (-S / d2);
          Cxy[p] = inv_n * (2 * n1 / dd);
        }
      }
      sums[c] = s;
    }
    if (g) {
#pragma omp for schedule(dynamic)
      for (int64_t task = 0; task < 3 * C; ++task) {  // in place: Gᵀ∗A, Gᵀ∗B, Gᵀ∗Cxy
        T* v = part.data() + task * n;
        blur_transposed(v, tout.data(), tmp.data(), row.data(), H, W, t, r);
        std::copy(tout.begin(), tout.end(), v);
      }
#pragma omp for schedule(static)
      for (int64_t c = 0; c < C; ++c) {
        const T *ga = part.data() + 3 * c * n, *gb = ga + n, *gc = gb + n, *xc = x + c * n, *yc = y + c * n;
        T* gx = g + c * n;
        for (int64_t p = 0; p < n; ++p) gx[p] = ga[p] + 2 * xc[p] * gb[p] + yc[p] * gc[p];
      }
    }
  }
}

}  // namespace

std::vector<torch::Tensor> ssim_mean(torch::Tensor x, torch::Tensor y, torch::Tensor taps, double c1, double c2,
                                     bool need_grad) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 3, "x must be a CPU tensor [C, H, W]");
  TORCH_CHECK(x.scalar_type() == torch::kFloat32 || x.scalar_type() == torch::kFloat64,
              "x must be float32 or float64");
  TORCH_CHECK(y.device().is_cpu() && y.sizes() == x.sizes() && y.scalar_type() == x.scalar_type(),
              "y must be a CPU tensor of x's shape and dtype");
  TORCH_CHECK(taps.device().is_cpu() && taps.dim() == 1 && taps.size(0) % 2 == 1 && taps.scalar_type() ==
                  x.scalar_type(),
              "taps must be an odd-length CPU vector of x's dtype");
  x = x.contiguous();
  y = y.contiguous();
  taps = taps.contiguous();
  const int64_t C = x.size(0), H = x.size(1), W = x.size(2);
  const int r = static_cast<int>((taps.size(0) - 1) / 2);
  TORCH_CHECK(H > r && W > r, "images must be larger than the window radius");
  auto grad = need_grad ? torch::empty_like(x) : torch::empty({0}, x.options());
  std::vector<double> sums(C, 0.0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssim_mean", [&] {
    ssim_channels<scalar_t>(x.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(),
                            need_grad ? grad.data_ptr<scalar_t>() : nullptr, C, H, W, taps.data_ptr<scalar_t>(), r,
                            c1, c2, sums.data());
  });
  double total = 0.0;
  for (int64_t c = 0; c < C; ++c) total += sums[c];
  auto mean = torch::full({}, total / static_cast<double>(C * H * W), x.options());
  return {mean, grad};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // without the GIL: the body touches no Python object (see raster.cpp)
  m.def("ssim_mean", &ssim_mean, pybind11::call_guard<pybind11::gil_scoped_release>(),
        "mean SSIM and its gradient with respect to x (see ssim.cpp)");
}
