// blurbench native Gaussian rasteriser: blurbench.raster.reference in C++/OpenMP, forward and backward.
//
// Two stages, each with its analytic backward (torch.autograd.Functions in blurbench/raster/native.py):
//
// 1. project_forward / project_backward: the per-Gaussian stage (one camera).
//    Inputs (N Gaussians, contiguous CPU float32): means [N,3] (world, m), quats [N,4] (w,x,y,z, any norm),
//    scales [N,3] (= exp(log_scales), m; computed by torch so that its exp rounds as the reference's), opac [N]
//    (= σ(opacity_logits), used for the α-reach only), T_cw [4,4] (world-to-camera, OpenCV axes: x right,
//    y down, z forward; already multiplied by exp(pose_delta^) in torch, which differentiates that product),
//    K [3,3] (pixels). Model (the reference's _project and _prepare, every float32 operation in the same order,
//    built with -ffp-contract=off so no FMA changes the rounding; means2d and depths are bit-identical to the
//    reference, the conic within a few ulp because torch's float32 sqrt is not always correctly rounded):
//      p = R μ + t = (x, y, z),  zs = z if z > 0 else 1,  (u, v) = (fx x/zs + cx, fy y/zs + cy);
//      q̂ = q/sqrt(max(|q|², FLT_MIN)),  Rq = R(q̂),  M = Rq diag(s),  G = R M (camera-frame R(q)S);
//      J = [[fx/zs, 0, -fx x/zs²], [0, fy/zs, -fy y/zs²]],  T0 = J0 G, T1 = J1 G (rows of J G);
//      Σ' = J G Gᵀ Jᵀ + 0.3 I:  a = T0·T0 + 0.3,  b = T0·T1,  c = T1·T1 + 0.3;
//      culled unless near < z < far, every value finite, det = ac - b² > 0 and the 3σ box (3 sqrt(λ_max))
//      touches [-0.5, W-0.5] x [-0.5, H-0.5];  radii = ceil(3 sqrt(λ_max));  conic = (c, -b, a)/det;
//      reach = sqrt(2 ln(σ/ALPHA_MIN) λ_max)·1.001 + 1e-3 (px beyond which α < 1/255; -inf when σ < 1/255);
//      order = the visible Gaussians sorted by z ascending (stable; a radix sort, depth_order).
//    Backward: from ∂L/∂(u, v), ∂L/∂z and ∂L/∂conic of the visible Gaussians to ∂L/∂means, ∂L/∂quats (through
//    the normalisation), ∂L/∂scales and ∂L/∂T_cw (rows 0-2; the pose gradient, summed over the Gaussians).
//    The forward is recomputed in float32 exactly as above (so the conic's derivative uses the very det the
//    forward divided by, which matters for needle-like Gaussians where det cancels), the chain rule then runs
//    in double:
//      ∂conic/∂(a,b,c) from conic = adj/det;  ∂L/∂T0 = 2 ga T0 + gb T1,  ∂L/∂T1 = 2 gc T1 + gb T0;
//      ∂L/∂G0 = j00 gT0,  ∂L/∂G1 = j11 gT1,  ∂L/∂G2 = j02 gT0 + j12 gT1;  ∂L/∂j.. = gT·G rows;
//      ∂L/∂p from u, v, z and J(p);  ∂L/∂μ = Rᵀ ∂L/∂p;  ∂L/∂R = ∂L/∂p μᵀ + ∂L/∂G Mᵀ;  ∂L/∂t = ∂L/∂p;
//      ∂L/∂M = Rᵀ ∂L/∂G;  ∂L/∂s_j = Σ_k ∂L/∂M_kj Rq_kj;  ∂L/∂Rq = ∂L/∂M diag(s) -> ∂L/∂q̂ -> ∂L/∂q.
//
// 2. raster_forward / raster_backward: the per-pixel stage (compositing).
//    Inputs: means2d [N,2] (u, v) px, conics [N,3] = entries (A, B, C) of Σ'⁻¹ (xx, xy, yy), opac [N] = σ(o),
//    colors [N,3], depths [N] (z), order [M] int64 = the visible Gaussians in compositing (depth) order,
//    reach [N] (negative or NaN: the Gaussian never contributes).
//    Model, per pixel centre x = (j, i) and Gaussian k (d = x - u_k):
//      power_k = -½ (A dx² + C dy²) - B dx dy,  G_k = exp(power_k),  raw_k = σ_k G_k,  α_k = min(0.99, raw_k);
//      α_k < 1/255 -> skipped (contributes nothing, factor 1 in the transmittance);
//      T_k = Π_{j<k} (1 - α_j);  k contributes only if T_k >= 1e-4;
//      rgb = Σ c_k α_k T_k,  depth = Σ z_k α_k T_k,  T_final = Π_{contributors} (1 - α_k).
//    Tiles: 16x16 pixels; a Gaussian is binned to a tile when the distance from its centre to the tile's
//    rectangle of pixel centres is <= reach (the reference's rule, same float32 arithmetic) and its α >= 1/255
//    ellipse's bounding box (below) meets that rectangle. Lists keep depth order.
//    Spans (an exact optimisation): inside a tile, Gaussian k is evaluated only on the pixels of each row where
//    its power can reach the skip threshold thr = ln(ALPHA_MIN/σ) - 0.01 (below which α < 1/255 for certain).
//    The float32 power differs from the exact quadratic form Q = A dx² + 2B dx dy + C dy² of the same A, B, C
//    by at most γ((A+|B|)dx² + (C+|B|)dy²)/2 with γ = 1e-5 (≫ the few ulps of rounding), so
//    {power_f >= thr} ⊆ {A' dx² + 2B dx dy + C' dy² <= -2 thr}, A' = A - γ(A+|B|), C' = C - γ(C+|B|): an
//    ellipse, solved per row in double (|float32 error| <= 6 ulp of each term, so γ leaves a 25x margin) and
//    widened by 1e-3 px at both ends for the double rounding of the roots. Gaussians whose (A', B, C') is
//    not safely positive definite (or not finite) are evaluated on every pixel of their tiles. Each pixel thus
//    sees the same Gaussians with the same float32 arithmetic, in the same order, as a plain per-pixel loop
//    over the tile list: the image is unchanged, only the work on pixels that get exactly 0 is skipped.
//    Per tile the loop runs Gaussian-outer, pixel-inner over per-pixel state (T, rgb, depth, last
//    contributor), and stops when every pixel of the tile has T < 1e-4. The pixels of a row span are processed
//    eight at a time (GCC vector extensions), with a vectorised exp (vexp: ≤ 2e-7 relative error, the one place
//    where the arithmetic is not the reference's float32 operation sequence; torch's own exp is not correctly
//    rounded either). These tile loops live in raster_tiles.inc, compiled three times: for the baseline
//    (SSE2 on x86-64), for AVX2 + FMA and for AVX-512 F/VL + FMA (still eight lanes: the 32 registers and mask
//    registers are what help), under #pragma GCC target (no -march flag); the best the CPU supports runs
//    (__builtin_cpu_supports), set_tile_isa overrides it. With FMA, the sums of products in the accumulations
//    and vexp round once instead of twice (last-bit differences; the baseline is the unfused sequence).
//    Backward (upstream gradients gC [3], gD, gT per pixel for rgb, depth, T_final). For contributor i, with
//    S_i = Σ_{j>i} c_j α_j T_j and SD_i = Σ_{j>i} z_j α_j T_j (the part composited behind i), and using
//    ∂T_j/∂α_i = -T_j/(1-α_i) for j > i and ∂T_final/∂α_i = -T_final/(1-α_i):
//      ∂rgb/∂c_i = α_i T_i,   ∂depth/∂z_i = α_i T_i,
//      ∂L/∂α_i = gC·(c_i T_i - S_i/(1-α_i)) + gD (z_i T_i - SD_i/(1-α_i)) - gT T_final/(1-α_i).
//    The forward stores T_final and n_contrib (one past the last contributor's position in the tile list) per
//    pixel, and the row spans of every list entry it visited (its row range, then two bytes per tile row; the
//    backward visits only entries before the tile's largest n_contrib, all of which the forward visited); the
//    backward walks each tile's list from the back, per pixel from n_contrib-1 down to 0, recomputes
//    α_i, recovers T_i = T_{i+1}/(1-α_i) (T_n = T_final) and accumulates S, SD on the way (float32, eight
//    pixels at a time; per Gaussian the tile's sum goes into a double accumulator). Where
//    raw_i <= 0.99 (the clamp passes the gradient, as torch's clamp does at equality) ∂L/∂raw = ∂L/∂α and
//      ∂L/∂σ_i = ∂L/∂raw G_i,   ∂L/∂power = ∂L/∂raw raw_i,
//      ∂power/∂A = -½ dx²,  ∂power/∂B = -dx dy,  ∂power/∂C = -½ dy²,
//      ∂power/∂u = A dx + B dy,  ∂power/∂v = B dx + C dy   (d = x - u).
// OpenMP: the projection over Gaussians; binning over contiguous slices of the depth order (each thread records
// its hits and counts them per tile; the counts place every thread's hits after those of the threads before
// it, so the lists stay depth sorted); compositing over tiles (each tile owns its pixels); the compositing
// backward sums each Gaussian's gradient over a tile's pixels, then into one double accumulator array per
// thread, summed per Gaussian at the end (no atomics, no races). `nthreads` (0: OpenMP's default) lets the
// caller pass torch.get_num_threads().
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <vector>
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#include <immintrin.h>
#elif defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace {

constexpr int TILE = 16;
constexpr float ALPHA_MIN = static_cast<float>(1.0 / 255.0);
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_MIN = 1e-4f;
constexpr float DILATION = 0.3f;
constexpr int NG = 10;  // per-Gaussian compositing gradient record: u, v, A, B, C, σ, r, g, b, z
// The skip test power < ln(ALPHA_MIN/σ) - SKIP_MARGIN only avoids evaluating exp where α < 1/255 anyway: the
// margin (e^-0.01 ≈ 0.99) dwarfs float32 rounding, so every kept/skipped decision equals the full evaluation.
constexpr double SKIP_MARGIN = 1e-2;
constexpr double SPAN_GAMMA = 1e-5;  // relative bound on the float32 power's rounding (see the header)
constexpr double SPAN_EPS_PX = 1e-3;  // widening of the spans' ends (px) for the double rounding of the roots

int threads_for(int64_t nthreads) {
  return nthreads > 0 ? static_cast<int>(nthreads) : std::max(1, omp_get_max_threads());
}

void check(const torch::Tensor& t, const char* name, int64_t rows, int64_t cols) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous(), name,
              " must be a contiguous CPU float32 tensor");
  if (cols == 0) {
    TORCH_CHECK(t.dim() == 1 && t.size(0) == rows, name, " must have shape [", rows, "]");
  } else {
    TORCH_CHECK(t.dim() == 2 && t.size(0) == rows && t.size(1) == cols, name, " must have shape [", rows, ",",
                cols, "]");
  }
}

// ------------------------------------------------------------------------------------------------------------
// projection
// ------------------------------------------------------------------------------------------------------------

struct Camera {
  float R[3][3], t[3], fx, fy, cx, cy;
};

Camera camera_of(const torch::Tensor& T_cw, const torch::Tensor& K) {
  check(T_cw, "T_cw", 4, 4);
  check(K, "K", 3, 3);
  const float* T = T_cw.data_ptr<float>();
  const float* k = K.data_ptr<float>();
  Camera c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[i][j] = T[4 * i + j];
    c.t[i] = T[4 * i + 3];
  }
  c.fx = k[0];
  c.fy = k[4];
  c.cx = k[2];
  c.cy = k[5];
  return c;
}

// Every float32 intermediate of one Gaussian's projection, in the reference's operation order.
struct Proj {
  float x, y, z, zs, u, v;
  float qn, qw, qx, qy, qz;  // |q| after the clamp, q̂
  bool clamped;
  float Rq[3][3], M[3][3], G[3][3];
  float j00, j02, j11, j12;
  float T0[3], T1[3];
  float a, b, c;
};

inline void project_one(const Camera& cam, const float* mu, const float* q, const float* s, Proj& P) {
  const float (&R)[3][3] = cam.R;
  P.x = R[0][0] * mu[0] + R[0][1] * mu[1] + R[0][2] * mu[2] + cam.t[0];
  P.y = R[1][0] * mu[0] + R[1][1] * mu[1] + R[1][2] * mu[2] + cam.t[1];
  P.z = R[2][0] * mu[0] + R[2][1] * mu[1] + R[2][2] * mu[2] + cam.t[2];
  P.zs = P.z > 0.0f ? P.z : 1.0f;
  P.u = cam.fx * P.x / P.zs + cam.cx;
  P.v = cam.fy * P.y / P.zs + cam.cy;
  // quaternion (w, x, y, z) -> rotation, as reference.quat_to_rotmat_wxyz
  const float w0 = q[0], x0 = q[1], y0 = q[2], z0 = q[3];
  const float n2 = w0 * w0 + x0 * x0 + y0 * y0 + z0 * z0;
  P.clamped = n2 < FLT_MIN;
  P.qn = std::sqrt(P.clamped ? FLT_MIN : n2);  // clamp_min(tiny) then sqrt (NaN stays NaN)
  const float w = w0 / P.qn, x = x0 / P.qn, y = y0 / P.qn, z = z0 / P.qn;
  P.qw = w;
  P.qx = x;
  P.qy = y;
  P.qz = z;
  P.Rq[0][0] = 1 - 2 * (y * y + z * z);
  P.Rq[0][1] = 2 * (x * y - w * z);
  P.Rq[0][2] = 2 * (x * z + w * y);
  P.Rq[1][0] = 2 * (x * y + w * z);
  P.Rq[1][1] = 1 - 2 * (x * x + z * z);
  P.Rq[1][2] = 2 * (y * z - w * x);
  P.Rq[2][0] = 2 * (x * z - w * y);
  P.Rq[2][1] = 2 * (y * z + w * x);
  P.Rq[2][2] = 1 - 2 * (x * x + y * y);
  for (int k = 0; k < 3; ++k)
    for (int j = 0; j < 3; ++j) P.M[k][j] = P.Rq[k][j] * s[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.G[i][j] = R[i][0] * P.M[0][j] + R[i][1] * P.M[1][j] + R[i][2] * P.M[2][j];
  const float zz = P.zs * P.zs;
  P.j00 = cam.fx / P.zs;
  P.j02 = -cam.fx * P.x / zz;
  P.j11 = cam.fy / P.zs;
  P.j12 = -cam.fy * P.y / zz;
  for (int j = 0; j < 3; ++j) {
    P.T0[j] = P.j00 * P.G[0][j] + P.j02 * P.G[2][j];
    P.T1[j] = P.j11 * P.G[1][j] + P.j12 * P.G[2][j];
  }
  P.a = P.T0[0] * P.T0[0] + P.T0[1] * P.T0[1] + P.T0[2] * P.T0[2] + DILATION;
  P.b = P.T0[0] * P.T1[0] + P.T0[1] * P.T1[1] + P.T0[2] * P.T1[2];
  P.c = P.T1[0] * P.T1[0] + P.T1[1] * P.T1[1] + P.T1[2] * P.T1[2] + DILATION;
}

// ------------------------------------------------------------------------------------------------------------
// compositing helpers
// ------------------------------------------------------------------------------------------------------------

// One Gaussian of a tile list, gathered contiguously, with its per-row span parameters.
struct Rec {
  float u, v, A, B, C, op, c0, c1, c2, z, thr;
  int32_t gid;
  int32_t full;      // 1: evaluate every pixel of the tile (no safe ellipse)
  double Ap, Bd, Cp;  // the widened quadratic form (see the header)
  double invAp;       // 1 / Ap
  double bA, AK, D;   // B / Ap, Ap K2, Ap Cp - B²
  double K2;          // -2 thr
  double ey;          // half height of the ellipse (px, widened)
};

// Span quadratic of one Gaussian; returns false when the ellipse is not safely positive definite.
inline bool span_params(float A, float B, float C, float thr, double& Ap, double& Cp, double& K2, double& ex,
                        double& ey) {
  const double a = A, b = B, c = C;
  if (!(std::isfinite(a) && std::isfinite(b) && std::isfinite(c) && std::isfinite(double(thr)))) return false;
  const double ab = std::fabs(b);
  Ap = a - SPAN_GAMMA * (a + ab);
  Cp = c - SPAN_GAMMA * (c + ab);
  K2 = -2.0 * double(thr);
  const double det = Ap * Cp - b * b;
  if (!(Ap > 0.0 && Cp > 0.0 && det > 1e-9 * Ap * Cp && K2 > 0.0)) return false;
  ex = std::sqrt(K2 * Cp / det) + SPAN_EPS_PX;
  ey = std::sqrt(K2 * Ap / det) + SPAN_EPS_PX;
  return std::isfinite(ex) && std::isfinite(ey);
}

inline float skip_threshold(float op) {
  const double thr = op > 0.0f ? std::log(double(ALPHA_MIN) / double(op)) - SKIP_MARGIN : INFINITY;
  return thr < -1e30 ? -INFINITY : static_cast<float>(thr);
}

void gather(const int32_t* ids, int64_t n, const float* m2, const float* cn, const float* op, const float* col,
            const float* z, const float* thr, const double* sp, const int32_t* full, std::vector<Rec>& buf) {
  buf.resize(static_cast<size_t>(n));
  for (int64_t k = 0; k < n; ++k) {
    const int64_t g = ids[k];
    Rec& r = buf[k];
    r.u = m2[2 * g];
    r.v = m2[2 * g + 1];
    r.A = cn[3 * g];
    r.B = cn[3 * g + 1];
    r.C = cn[3 * g + 2];
    r.op = op[g];
    r.c0 = col[3 * g];
    r.c1 = col[3 * g + 1];
    r.c2 = col[3 * g + 2];
    r.z = z[g];
    r.thr = thr[g];
    r.gid = static_cast<int32_t>(g);
    r.full = full[g];
    r.Ap = sp[5 * g];
    r.Bd = r.B;
    r.Cp = sp[5 * g + 1];
    r.K2 = sp[5 * g + 2];
    r.ey = sp[5 * g + 4];
    r.invAp = r.full ? 0.0 : 1.0 / r.Ap;
    r.bA = r.Bd * r.invAp;
    r.AK = r.Ap * r.K2;
    r.D = r.Ap * r.Cp - r.Bd * r.Bd;
  }
}

// power, in the span loops, exactly as the reference writes it: -0.5 * (A*dx*dx + C*dy*dy) - B*dx*dy, left to
// right (C*dy*dy is one per row).

// Rows [i0, i1] (inclusive) of the tile rows [ti0, ti1] that Gaussian r can reach; false when none.
inline bool row_range(const Rec& r, int64_t ti0, int64_t ti1, int64_t& i0, int64_t& i1) {
  if (r.full) {
    i0 = ti0;
    i1 = ti1;
    return true;
  }
  const double lo = std::ceil(double(r.v) - r.ey), hi = std::floor(double(r.v) + r.ey);
  const double a = std::max(double(ti0), lo), b = std::min(double(ti1), hi);
  if (!(a <= b)) return false;
  i0 = static_cast<int64_t>(a);
  i1 = static_cast<int64_t>(b);
  return true;
}

// Columns [j0, j1] of the tile columns [tj0, tj1] where Gaussian r can reach the skip threshold in row i.
inline bool col_range(const Rec& r, int64_t i, int64_t tj0, int64_t tj1, int64_t& j0, int64_t& j1) {
  if (r.full) {
    j0 = tj0;
    j1 = tj1;
    return true;
  }
  // A' dx² + 2B dy dx + C' dy² - K2 <= 0  <=>  |dx + (B/A') dy| <= sqrt(A' K2 - D dy²) / A',  D = A'C' - B²
  const double dy = double(i) - double(r.v);
  const double disc = r.AK - r.D * dy * dy;
  if (!(disc >= 0.0)) return false;
  const double half = std::sqrt(disc) * r.invAp, centre = double(r.u) - r.bA * dy;
  // SPAN_EPS_PX absorbs the rounding of these double expressions (~1e-12 px)
  const double lo = std::ceil(centre - half - SPAN_EPS_PX);
  const double hi = std::floor(centre + half + SPAN_EPS_PX);
  const double a = std::max(double(tj0), lo), b = std::min(double(tj1), hi);
  if (!(a <= b)) return false;
  j0 = static_cast<int64_t>(a);
  j1 = static_cast<int64_t>(b);
  return true;
}

// ---- SIMD over the pixels of a row span: the tile loops of raster_tiles.inc, compiled once per instruction set ----

constexpr int VW = 8;        // lanes
constexpr int RS = TILE + VW;  // row stride of the per-tile pixel state (a span chunk never leaves its row)
constexpr int TS = TILE * RS;
typedef float v8f __attribute__((vector_size(VW * 4)));
typedef int32_t v8i __attribute__((vector_size(VW * 4)));
typedef int32_t v4i __attribute__((vector_size(16)));

#define BB_INLINE static inline __attribute__((always_inline))

const v8f LANE_F = {0, 1, 2, 3, 4, 5, 6, 7};
const v8i LANE_I = {0, 1, 2, 3, 4, 5, 6, 7};

struct FwdState {
  float T[TS], c0[TS], c1[TS], c2[TS], d[TS];
  int32_t last[TS];
};

struct BwdState {
  float T[TS], S0[TS], S1[TS], S2[TS], SD[TS], g0[TS], g1[TS], g2[TS], gD[TS], gT[TS];
  int32_t last[TS];
};

// Row spans of a tile's list entries, kept from the forward for the backward: entry k's record starts at
// rows[k * SPAN_REC] with the first and last tile row it reaches (NO_SPAN: none), then, for tile row ii, the
// first and last tile column of its span at [2 + 2 ii], [3 + 2 ii] (NO_SPAN: none).
constexpr int SPAN_REC = 2 + 2 * TILE;
constexpr uint8_t NO_SPAN = 255;
constexpr int64_t FWD_BLOCK = 256;  // list entries gathered at a time by the compositing forward
constexpr int64_t BIN_PREFETCH = 16;  // Gaussians ahead whose data the binning loop prefetches

// The tile loops, once per instruction set (the same source, raster_tiles.inc, in three namespaces; chosen at
// run time by tile_isa(), overridable with set_tile_isa for tests and benchmarks). BB_ISA: 0 = the compiler's
// baseline (SSE2 on x86-64, whatever the target has elsewhere), 1 = AVX2 + FMA, 2 = AVX-512 (F + VL; eight lanes
// still, but 32 vector registers and mask registers for the blends) + FMA.
namespace isa_base {
#define BB_ISA 0
#include "raster_tiles.inc"
#undef BB_ISA
}  // namespace isa_base

// GCC only: `#pragma GCC target` regions are a GCC feature (clang builds get the baseline loops alone)
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define BB_HAVE_X86_ISAS 1
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace isa_avx2 {
#define BB_ISA 1
#include "raster_tiles.inc"
#undef BB_ISA
}  // namespace isa_avx2
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx2,fma")
namespace isa_avx512 {
#define BB_ISA 2
#include "raster_tiles.inc"
#undef BB_ISA
}  // namespace isa_avx512
#pragma GCC pop_options
#endif

const char* const ISA_NAMES[] = {"baseline", "avx2", "avx512"};

// The best instruction set this CPU (and OS) supports among the compiled ones.
int best_tile_isa() {
#ifdef BB_HAVE_X86_ISAS
  __builtin_cpu_init();
  const bool fma = __builtin_cpu_supports("fma") && __builtin_cpu_supports("avx2");
  if (fma && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl")) return 2;
  if (fma) return 1;
#endif
  return 0;
}

int g_tile_isa = -1;  // -1: not chosen yet (best_tile_isa on first use)

int tile_isa() {
  if (g_tile_isa < 0) g_tile_isa = best_tile_isa();
  return g_tile_isa;
}

// Names of the tile loops' instruction sets this CPU can run, baseline first.
std::vector<std::string> supported_tile_isas() {
  std::vector<std::string> out;
  for (int q = 0; q <= best_tile_isa(); ++q) out.emplace_back(ISA_NAMES[q]);
  return out;
}

int64_t forward_tile(const Rec* buf, int64_t n, int64_t kbase, int64_t ti0, int64_t ti1, int64_t tj0, int64_t tj1,
                     FwdState& S, uint8_t* rows, int64_t alive) {
#ifdef BB_HAVE_X86_ISAS
  const int isa = tile_isa();
  if (isa == 2) return isa_avx512::forward_tile(buf, n, kbase, ti0, ti1, tj0, tj1, S, rows, alive);
  if (isa == 1) return isa_avx2::forward_tile(buf, n, kbase, ti0, ti1, tj0, tj1, S, rows, alive);
#endif
  return isa_base::forward_tile(buf, n, kbase, ti0, ti1, tj0, tj1, S, rows, alive);
}

void backward_tile(const Rec* buf, int32_t maxlast, int64_t ti0, int64_t ti1, int64_t tj0, int64_t tj1,
                   const uint8_t* rows, BwdState& S, double* acc) {
#ifdef BB_HAVE_X86_ISAS
  const int isa = tile_isa();
  if (isa == 2) return isa_avx512::backward_tile(buf, maxlast, ti0, ti1, tj0, tj1, rows, S, acc);
  if (isa == 1) return isa_avx2::backward_tile(buf, maxlast, ti0, ti1, tj0, tj1, rows, S, acc);
#endif
  isa_base::backward_tile(buf, maxlast, ti0, ti1, tj0, tj1, rows, S, acc);
}

}  // namespace

// ------------------------------------------------------------------------------------------------------------
// projection, forward and backward
// ------------------------------------------------------------------------------------------------------------

// The visible Gaussians sorted by depth, ascending, ties by index (torch.argsort(stable=True)): an LSD radix sort
// of (key(z) << 32 | g), 8 bits per pass over the key only (passes where every key has the same byte are
// skipped), starting from ascending g, so equal depths keep their index order. key maps the float's bits to an
// unsigned integer with the same order (sign flipped for z >= 0, all bits for z < 0; -0 counts as +0, as in a
// float comparison). Visible depths are finite (culling), so no NaN reaches it. Tested against a stable
// comparison sort (sort_depth_order_reference) on ties, signs and zeros.
torch::Tensor depth_order(const float* z, const bool* vis, int64_t N) {
  std::vector<uint64_t> a, b;
  a.reserve(static_cast<size_t>(N));
  for (int64_t g = 0; g < N; ++g) {
    if (!vis[g]) continue;
    const float zg = z[g] == 0.0f ? 0.0f : z[g];
    uint32_t bits;
    std::memcpy(&bits, &zg, sizeof bits);
    const uint32_t key = (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
    a.push_back((static_cast<uint64_t>(key) << 32) | static_cast<uint64_t>(g));
  }
  const size_t M = a.size();
  b.resize(M);
  for (int shift = 32; shift < 64; shift += 8) {
    size_t count[257] = {0};
    for (size_t k = 0; k < M; ++k) ++count[((a[k] >> shift) & 0xFF) + 1];
    if (M == 0 || count[((a[0] >> shift) & 0xFF) + 1] == M) continue;  // one byte value: the pass is the identity
    for (int q = 0; q < 256; ++q) count[q + 1] += count[q];
    for (size_t k = 0; k < M; ++k) b[count[(a[k] >> shift) & 0xFF]++] = a[k];
    a.swap(b);
  }
  auto order = torch::empty({static_cast<int64_t>(M)}, torch::kInt64);
  int64_t* o = order.data_ptr<int64_t>();
  for (size_t k = 0; k < M; ++k) o[k] = static_cast<int64_t>(a[k] & 0xFFFFFFFFu);
  return order;
}

// Checks the depth_order arguments given from Python (depths [N] float32, visible [N] bool); returns N.
int64_t check_depths_visible(const torch::Tensor& depths, const torch::Tensor& visible) {
  const int64_t N = depths.size(0);
  check(depths, "depths", N, 0);
  TORCH_CHECK(visible.scalar_type() == torch::kBool && visible.is_contiguous() && visible.numel() == N,
              "visible must be a contiguous bool [N]");
  return N;
}

// The comparison-sort statement of depth_order (std::stable_sort on z), for the tests.
torch::Tensor sort_depth_order_reference(torch::Tensor depths, torch::Tensor visible) {
  const int64_t N = check_depths_visible(depths, visible);
  const float* z = depths.data_ptr<float>();
  const bool* vis = visible.data_ptr<bool>();
  std::vector<int64_t> idx;
  for (int64_t g = 0; g < N; ++g)
    if (vis[g]) idx.push_back(g);
  std::stable_sort(idx.begin(), idx.end(), [z](int64_t p, int64_t q) { return z[p] < z[q]; });
  auto order = torch::empty({static_cast<int64_t>(idx.size())}, torch::kInt64);
  std::copy(idx.begin(), idx.end(), order.data_ptr<int64_t>());
  return order;
}

std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor opac, torch::Tensor T_cw, torch::Tensor K, int64_t W,
                                           int64_t H, double near, double far, int64_t nthreads) {
  const int64_t N = means.size(0);
  check(means, "means", N, 3);
  check(quats, "quats", N, 4);
  check(scales, "scales", N, 3);
  check(opac, "opac", N, 0);
  TORCH_CHECK(W >= 0 && H >= 0, "width and height must be >= 0");
  const Camera cam = camera_of(T_cw, K);
  auto means2d = torch::empty({N, 2}, torch::kFloat32);
  auto depths = torch::empty({N}, torch::kFloat32);
  auto conic = torch::zeros({N, 3}, torch::kFloat32);
  auto radii = torch::zeros({N}, torch::kInt32);
  auto visible = torch::zeros({N}, torch::kBool);
  auto reach = torch::full({N}, -1.0f, torch::kFloat32);
  const float* mu = means.data_ptr<float>();
  const float* qq = quats.data_ptr<float>();
  const float* ss = scales.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  float* o_m2 = means2d.data_ptr<float>();
  float* o_z = depths.data_ptr<float>();
  float* o_cn = conic.data_ptr<float>();
  int32_t* o_r = radii.data_ptr<int32_t>();
  bool* o_vis = visible.data_ptr<bool>();
  float* o_reach = reach.data_ptr<float>();
  const float nearf = static_cast<float>(near), farf = static_cast<float>(far);
  const float wlim = static_cast<float>(double(W) - 0.5), hlim = static_cast<float>(double(H) - 0.5);

#pragma omp parallel for schedule(static) num_threads(threads_for(nthreads))
  for (int64_t g = 0; g < N; ++g) {
    Proj P;
    project_one(cam, mu + 3 * g, qq + 4 * g, ss + 3 * g, P);
    o_m2[2 * g] = P.u;
    o_m2[2 * g + 1] = P.v;
    o_z[g] = P.z;
    const float det = P.a * P.c - P.b * P.b;
    const bool finite = std::isfinite(P.u) && std::isfinite(P.v) && std::isfinite(P.a) && std::isfinite(P.b) &&
                        std::isfinite(P.c) && std::isfinite(det);
    const bool ok = P.z > nearf && P.z < farf && finite && det > 0.0f;
    if (!ok) continue;
    const float mid = 0.5f * (P.a + P.c);
    const float lam = mid + std::sqrt(std::max(mid * mid - det, 0.0f));
    const float r3 = 3.0f * std::sqrt(lam);
    const bool onscreen = P.u + r3 >= -0.5f && P.u - r3 <= wlim && P.v + r3 >= -0.5f && P.v - r3 <= hlim;
    if (!onscreen) continue;
    o_vis[g] = true;
    o_r[g] = static_cast<int32_t>(std::ceil(r3));
    o_cn[3 * g] = P.c / det;
    o_cn[3 * g + 1] = -P.b / det;
    o_cn[3 * g + 2] = P.a / det;
    // α-reach (reference.alpha_reach)
    const float reach2 = std::max(2.0f * std::log(std::max(op[g] / ALPHA_MIN, 1e-30f)), 0.0f) * lam;
    o_reach[g] = op[g] >= ALPHA_MIN ? std::sqrt(reach2) * 1.001f + 1e-3f : -INFINITY;
  }
  return {means2d, depths, conic, radii, visible, reach, depth_order(o_z, o_vis, N)};
}

std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor T_cw, torch::Tensor K, torch::Tensor visible,
                                            torch::Tensor g_means2d, torch::Tensor g_depths,
                                            torch::Tensor g_conic, int64_t nthreads) {
  const int64_t N = means.size(0);
  check(means, "means", N, 3);
  check(quats, "quats", N, 4);
  check(scales, "scales", N, 3);
  check(g_means2d, "grad_means2d", N, 2);
  check(g_depths, "grad_depths", N, 0);
  check(g_conic, "grad_conic", N, 3);
  TORCH_CHECK(visible.scalar_type() == torch::kBool && visible.is_contiguous() && visible.numel() == N,
              "visible must be the forward's bool [N]");
  const Camera cam = camera_of(T_cw, K);
  auto gm = torch::zeros({N, 3}, torch::kFloat32);
  auto gq = torch::zeros({N, 4}, torch::kFloat32);
  auto gs = torch::zeros({N, 3}, torch::kFloat32);
  auto gT = torch::zeros({4, 4}, torch::kFloat32);
  const float* mu = means.data_ptr<float>();
  const float* qq = quats.data_ptr<float>();
  const float* ss = scales.data_ptr<float>();
  const bool* vis = visible.data_ptr<bool>();
  const float* g2 = g_means2d.data_ptr<float>();
  const float* gz_ = g_depths.data_ptr<float>();
  const float* gc_ = g_conic.data_ptr<float>();
  float* o_m = gm.data_ptr<float>();
  float* o_q = gq.data_ptr<float>();
  float* o_s = gs.data_ptr<float>();
  const int nth = threads_for(nthreads);
  std::vector<double> pose(static_cast<size_t>(nth) * 12, 0.0);  // per thread: ∂L/∂R (9), ∂L/∂t (3)
  double R[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) R[i][j] = cam.R[i][j];
  const double fx = cam.fx, fy = cam.fy;

#pragma omp parallel num_threads(nth)
  {
    double* gp_acc = pose.data() + 12 * static_cast<size_t>(omp_get_thread_num());
#pragma omp for schedule(static)
    for (int64_t g = 0; g < N; ++g) {
      if (!vis[g]) continue;
      // no upstream gradient (e.g. hidden behind opaque surfaces): every output term is 0 x finite = 0
      if (g2[2 * g] == 0.0f && g2[2 * g + 1] == 0.0f && gz_[g] == 0.0f && gc_[3 * g] == 0.0f &&
          gc_[3 * g + 1] == 0.0f && gc_[3 * g + 2] == 0.0f)
        continue;
      Proj P;
      project_one(cam, mu + 3 * g, qq + 4 * g, ss + 3 * g, P);
      const double a = P.a, b = P.b, c = P.c;
      const double det = static_cast<float>(P.a * P.c - P.b * P.b);  // the float32 det the forward used
      const double gA = gc_[3 * g], gB = gc_[3 * g + 1], gC = gc_[3 * g + 2];
      // conic = (c, -b, a) / det,  det = a c - b²
      const double gdet = -(gA * c - gB * b + gC * a) / (det * det);
      const double ga = gC / det + gdet * c;
      const double gb = -gB / det - 2.0 * b * gdet;
      const double gc = gA / det + gdet * a;
      double gT0[3], gT1[3], gG[3][3];
      for (int j = 0; j < 3; ++j) {
        gT0[j] = 2.0 * ga * P.T0[j] + gb * P.T1[j];
        gT1[j] = 2.0 * gc * P.T1[j] + gb * P.T0[j];
      }
      double gj00 = 0, gj02 = 0, gj11 = 0, gj12 = 0;
      for (int j = 0; j < 3; ++j) {
        gG[0][j] = P.j00 * gT0[j];
        gG[1][j] = P.j11 * gT1[j];
        gG[2][j] = P.j02 * gT0[j] + P.j12 * gT1[j];
        gj00 += gT0[j] * P.G[0][j];
        gj02 += gT0[j] * P.G[2][j];
        gj11 += gT1[j] * P.G[1][j];
        gj12 += gT1[j] * P.G[2][j];
      }
      // p = (x, y, z); zs = z when z > 0 (always so for the default near > 0), else the constant 1
      const double x = P.x, y = P.y;
      const double iz = 1.0 / double(P.zs), iz2 = iz * iz, iz3 = iz2 * iz;
      const double on = P.z > 0.0f ? 1.0 : 0.0;  // ∂zs/∂z
      const double gu = g2[2 * g], gv = g2[2 * g + 1];
      double gp[3];
      gp[0] = gu * fx * iz - gj02 * fx * iz2;
      gp[1] = gv * fy * iz - gj12 * fy * iz2;
      gp[2] = double(gz_[g]) + on * (-gu * fx * x * iz2 - gv * fy * y * iz2 - gj00 * fx * iz2 +
                                     gj02 * 2.0 * fx * x * iz3 - gj11 * fy * iz2 + gj12 * 2.0 * fy * y * iz3);
      const float* m = mu + 3 * g;
      for (int k = 0; k < 3; ++k) o_m[3 * g + k] = float(R[0][k] * gp[0] + R[1][k] * gp[1] + R[2][k] * gp[2]);
      // ∂L/∂R = gp μᵀ + gG Mᵀ, ∂L/∂t = gp, ∂L/∂M = Rᵀ gG
      for (int i = 0; i < 3; ++i) {
        for (int k = 0; k < 3; ++k) {
          gp_acc[3 * i + k] += gp[i] * m[k] + gG[i][0] * P.M[k][0] + gG[i][1] * P.M[k][1] + gG[i][2] * P.M[k][2];
        }
        gp_acc[9 + i] += gp[i];
      }
      double gR[3][3];  // ∂L/∂Rq
      for (int k = 0; k < 3; ++k) {
        for (int j = 0; j < 3; ++j) {
          const double gM = R[0][k] * gG[0][j] + R[1][k] * gG[1][j] + R[2][k] * gG[2][j];
          gR[k][j] = gM * ss[3 * g + j];
        }
      }
      for (int j = 0; j < 3; ++j) {
        double acc = 0;
        for (int k = 0; k < 3; ++k) {
          const double gM = R[0][k] * gG[0][j] + R[1][k] * gG[1][j] + R[2][k] * gG[2][j];
          acc += gM * P.Rq[k][j];
        }
        o_s[3 * g + j] = float(acc);
      }
      const double w = P.qw, qx = P.qx, qy = P.qy, qz = P.qz;
      const double gw = 2.0 * (-qz * gR[0][1] + qy * gR[0][2] + qz * gR[1][0] - qx * gR[1][2] - qy * gR[2][0] +
                               qx * gR[2][1]);
      const double gx = 2.0 * (qy * gR[0][1] + qz * gR[0][2] + qy * gR[1][0] - 2.0 * qx * gR[1][1] - w * gR[1][2] +
                               qz * gR[2][0] + w * gR[2][1] - 2.0 * qx * gR[2][2]);
      const double gy = 2.0 * (-2.0 * qy * gR[0][0] + qx * gR[0][1] + w * gR[0][2] + qx * gR[1][0] + qz * gR[1][2] -
                               w * gR[2][0] + qz * gR[2][1] - 2.0 * qy * gR[2][2]);
      const double gzq = 2.0 * (-2.0 * qz * gR[0][0] - w * gR[0][1] + qx * gR[0][2] + w * gR[1][0] -
                                2.0 * qz * gR[1][1] + qy * gR[1][2] + qx * gR[2][0] + qy * gR[2][1]);
      // q̂ = q / n: ∂L/∂q = (∂L/∂q̂ - q̂ (q̂·∂L/∂q̂)) / n, or ∂L/∂q̂ / n where n was clamped (a constant)
      const double n = P.qn;
      const double dot = P.clamped ? 0.0 : w * gw + qx * gx + qy * gy + qz * gzq;
      o_q[4 * g] = float((gw - w * dot) / n);
      o_q[4 * g + 1] = float((gx - qx * dot) / n);
      o_q[4 * g + 2] = float((gy - qy * dot) / n);
      o_q[4 * g + 3] = float((gzq - qz * dot) / n);
    }
  }
  float* o_T = gT.data_ptr<float>();
  for (int q = 0; q < 12; ++q) {
    double s = 0;
    for (int th = 0; th < nth; ++th) s += pose[12 * static_cast<size_t>(th) + q];
    const int i = q < 9 ? q / 3 : q - 9, j = q < 9 ? q % 3 : 3;
    o_T[4 * i + j] = float(s);
  }
  return {gm, gq, gs, gT};
}

// ------------------------------------------------------------------------------------------------------------
// compositing, forward and backward
// ------------------------------------------------------------------------------------------------------------

std::vector<torch::Tensor> raster_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opac,
                                          torch::Tensor colors, torch::Tensor depths, torch::Tensor order,
                                          torch::Tensor reach, int64_t W, int64_t H, int64_t nthreads) {
  const int64_t N = means2d.size(0);
  check(means2d, "means2d", N, 2);
  check(conics, "conics", N, 3);
  check(opac, "opac", N, 0);
  check(colors, "colors", N, 3);
  check(depths, "depths", N, 0);
  check(reach, "reach", N, 0);
  TORCH_CHECK(order.device().is_cpu() && order.scalar_type() == torch::kInt64 && order.dim() == 1 &&
                  order.is_contiguous(),
              "order must be a contiguous CPU int64 tensor [M]");
  TORCH_CHECK(W >= 0 && H >= 0, "width and height must be >= 0");
  const int nth = threads_for(nthreads);
  const int64_t M = order.size(0);
  const int64_t ntx = (W + TILE - 1) / TILE, nty = (H + TILE - 1) / TILE, ntiles = ntx * nty;
  const float* m2 = means2d.data_ptr<float>();
  const float* cn = conics.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const float* zz = depths.data_ptr<float>();
  const float* rc = reach.data_ptr<float>();
  const int64_t* ord = order.data_ptr<int64_t>();
  for (int64_t k = 0; k < M; ++k) TORCH_CHECK(ord[k] >= 0 && ord[k] < N, "order holds an index out of range");

  // per-Gaussian skip threshold and span parameters (Ap, Cp, K2, ex, ey), saved for the backward
  auto thr_t = torch::empty({N}, torch::kFloat32);
  auto span_t = torch::zeros({N, 5}, torch::kFloat64);
  auto full_t = torch::ones({N}, torch::kInt32);
  float* thr = thr_t.data_ptr<float>();
  double* sp = span_t.data_ptr<double>();
  int32_t* full = full_t.data_ptr<int32_t>();
  // the Gaussians in the order, marked, then visited in index order (sequential memory, not depth order)
  std::vector<uint8_t> listed(static_cast<size_t>(N), 0);
  for (int64_t k = 0; k < M; ++k) listed[ord[k]] = 1;
  int64_t bad_opacity = 0;
#pragma omp parallel for schedule(static) num_threads(nth) reduction(+ : bad_opacity)
  for (int64_t g = 0; g < N; ++g) {
    if (!listed[g]) continue;
    bad_opacity += op[g] > 1.0f ? 1 : 0;  // σ(o) <= 1 keeps the threshold >= -5.56 (see vexp)
    thr[g] = skip_threshold(op[g]);
    double* s = sp + 5 * g;
    full[g] = span_params(cn[3 * g], cn[3 * g + 1], cn[3 * g + 2], thr[g], s[0], s[1], s[2], s[3], s[4]) ? 0 : 1;
  }

  TORCH_CHECK(bad_opacity == 0, "opac must hold opacities σ(o) in [0, 1]; ", bad_opacity, " exceed 1");
  // binning, in compositing order (so every tile list stays depth sorted), in two passes: each thread tests a
  // contiguous slice of the order against the tiles, recording its hits (tile, Gaussian) in slice order and
  // counting them per tile; the per-tile counts then place every thread's hits after those of the threads
  // before it (slice order), and the second pass writes them there
  std::vector<std::vector<int32_t>> hits(static_cast<size_t>(nth));  // per thread: tile, g, tile, g, ...
  std::vector<int64_t> counts(static_cast<size_t>(nth) * static_cast<size_t>(ntiles) + 1, 0);
  auto offsets = torch::empty({ntiles + 1}, torch::kInt64);
  int64_t* off = offsets.data_ptr<int64_t>();
  torch::Tensor ids;
#pragma omp parallel num_threads(nth)
  {
    const int tid = omp_get_thread_num(), nt = omp_get_num_threads();
    std::vector<int32_t>& mine = hits[static_cast<size_t>(tid)];
    int64_t* cnt = counts.data() + static_cast<size_t>(tid) * static_cast<size_t>(ntiles);
    mine.reserve(static_cast<size_t>(4 * (M / nt + 1)));
    const int64_t k0 = M * tid / nt, k1 = M * (tid + 1) / nt;
    for (int64_t k = k0; k < k1; ++k) {
      if (k + BIN_PREFETCH < k1) {  // depth order visits the arrays at random: fetch ahead
        const int64_t gp = ord[k + BIN_PREFETCH];
        __builtin_prefetch(m2 + 2 * gp);
        __builtin_prefetch(rc + gp);
        __builtin_prefetch(full + gp);
        __builtin_prefetch(sp + 5 * gp + 3);
      }
      const int64_t g = ord[k];
      const float r = rc[g];
      if (!(r >= 0.0f) || ntiles == 0) continue;
      const float gu = m2[2 * g], gv = m2[2 * g + 1];
      // candidate tiles, in double so huge or far-off values cannot overflow an int: a superset of the tiles
      // the tests below accept, which need x0 <= u + e and x1m >= u - e (e = min(reach, ex), up to float
      // rounding) with x0 = 16 tx, x1m <= 16 tx + 15; so tx lies in [floor((u - e - 1)/16), floor((u + e + 1)/16)]
      // (1 px of slack for the rounding), the same for rows
      double exr = r, eyr = r;
      if (!full[g]) {
        exr = std::min(exr, sp[5 * g + 3]);
        eyr = std::min(eyr, sp[5 * g + 4]);
      }
      const double xlo = std::max(0.0, std::floor((double(gu) - exr - 1.0) / TILE));
      const double xhi = std::min(double(ntx - 1), std::floor((double(gu) + exr + 1.0) / TILE));
      const double ylo = std::max(0.0, std::floor((double(gv) - eyr - 1.0) / TILE));
      const double yhi = std::min(double(nty - 1), std::floor((double(gv) + eyr + 1.0) / TILE));
      if (!(xlo <= xhi && ylo <= yhi)) continue;
      const float r2 = r * r;
      for (int64_t ty = int64_t(ylo); ty <= int64_t(yhi); ++ty) {
        const float y0 = float(ty * TILE), y1m = float(std::min((ty + 1) * TILE, H) - 1);
        if (!full[g] && (double(gv) + sp[5 * g + 4] < y0 || double(gv) - sp[5 * g + 4] > y1m)) continue;
        const float ddy = std::max(y0 - gv, 0.0f) + std::max(gv - y1m, 0.0f);
        for (int64_t tx = int64_t(xlo); tx <= int64_t(xhi); ++tx) {
          const float x0 = float(tx * TILE), x1m = float(std::min((tx + 1) * TILE, W) - 1);
          if (!full[g] && (double(gu) + sp[5 * g + 3] < x0 || double(gu) - sp[5 * g + 3] > x1m)) continue;
          const float ddx = std::max(x0 - gu, 0.0f) + std::max(gu - x1m, 0.0f);
          if (ddx * ddx + ddy * ddy <= r2) {
            const int64_t t = ty * ntx + tx;
            mine.push_back(static_cast<int32_t>(t));
            mine.push_back(static_cast<int32_t>(g));
            ++cnt[t];
          }
        }
      }
    }
#pragma omp barrier
#pragma omp single
    {
      // tile offsets, and each thread's start inside every tile (its count becomes its write position)
      off[0] = 0;
      for (int64_t t = 0; t < ntiles; ++t) {
        int64_t pos = off[t];
        for (int q = 0; q < nt; ++q) {
          int64_t& c = counts[static_cast<size_t>(q) * static_cast<size_t>(ntiles) + t];
          const int64_t n = c;
          c = pos;
          pos += n;
        }
        off[t + 1] = pos;
      }
      ids = torch::empty({off[ntiles]}, torch::kInt32);
    }
    int32_t* idp_w = ids.data_ptr<int32_t>();
    for (size_t h = 0; h < mine.size(); h += 2) idp_w[cnt[mine[h]]++] = mine[h + 1];
    std::vector<int32_t>().swap(mine);
  }
  int32_t* idp = ids.data_ptr<int32_t>();

  const int64_t P = W * H;
  auto rgb = torch::zeros({P, 3}, torch::kFloat32);
  auto depth = torch::zeros({P}, torch::kFloat32);
  auto tfin = torch::ones({P}, torch::kFloat32);
  auto ncon = torch::zeros({P}, torch::kInt32);
  auto rows_t = torch::empty({off[ntiles], SPAN_REC}, torch::kUInt8);
  uint8_t* rowp = rows_t.data_ptr<uint8_t>();
  float* o_rgb = rgb.data_ptr<float>();
  float* o_d = depth.data_ptr<float>();
  float* o_t = tfin.data_ptr<float>();
  int32_t* o_n = ncon.data_ptr<int32_t>();

#pragma omp parallel num_threads(nth)
  {
    std::vector<Rec> buf;
    std::vector<FwdState> state(1);
    FwdState& S = state[0];
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < ntiles; ++t) {
      const int64_t n = off[t + 1] - off[t];
      if (n == 0) continue;
      const int64_t ty = t / ntx, tx = t % ntx;
      const int64_t ti0 = ty * TILE, tj0 = tx * TILE;
      const int64_t ti1 = std::min((ty + 1) * TILE, H) - 1, tj1 = std::min((tx + 1) * TILE, W) - 1;
      // the list in blocks, each gathered only once the tile is still alive after the ones before: in dense
      // views most of a long list lies behind pixels that have already terminated
      int64_t alive = (ti1 - ti0 + 1) * (tj1 - tj0 + 1);
      for (int64_t k0 = 0; k0 < n && alive > 0; k0 += FWD_BLOCK) {
        const int64_t nb = std::min(FWD_BLOCK, n - k0);
        gather(idp + off[t] + k0, nb, m2, cn, op, col, zz, thr, sp, full, buf);
        alive = forward_tile(buf.data(), nb, k0, ti0, ti1, tj0, tj1, S, rowp + (off[t] + k0) * SPAN_REC, alive);
      }
      for (int64_t i = ti0; i <= ti1; ++i) {
        for (int64_t j = tj0; j <= tj1; ++j) {
          const int64_t l = (i - ti0) * RS + (j - tj0), p = i * W + j;
          o_rgb[3 * p] = S.c0[l];
          o_rgb[3 * p + 1] = S.c1[l];
          o_rgb[3 * p + 2] = S.c2[l];
          o_d[p] = S.d[l];
          o_t[p] = S.T[l];
          o_n[p] = S.last[l];
        }
      }
    }
  }
  return {rgb, depth, tfin, ncon, offsets, ids, thr_t, span_t, full_t, rows_t};
}

std::vector<torch::Tensor> raster_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opac,
                                           torch::Tensor colors, torch::Tensor depths, torch::Tensor offsets,
                                           torch::Tensor ids, torch::Tensor tfin, torch::Tensor ncon,
                                           torch::Tensor thr_t, torch::Tensor span_t, torch::Tensor full_t,
                                           torch::Tensor rows_t, torch::Tensor g_rgb, torch::Tensor g_depth,
                                           torch::Tensor g_t,
                                           int64_t W, int64_t H, int64_t nthreads) {
  const int64_t N = means2d.size(0);
  const int64_t P = W * H;
  check(means2d, "means2d", N, 2);
  check(conics, "conics", N, 3);
  check(opac, "opac", N, 0);
  check(colors, "colors", N, 3);
  check(depths, "depths", N, 0);
  check(tfin, "T_final", P, 0);
  check(thr_t, "thr", N, 0);
  check(g_rgb, "grad_rgb", P, 3);
  check(g_depth, "grad_depth", P, 0);
  check(g_t, "grad_T_final", P, 0);
  const int64_t ntx = (W + TILE - 1) / TILE, nty = (H + TILE - 1) / TILE, ntiles = ntx * nty;
  TORCH_CHECK(offsets.scalar_type() == torch::kInt64 && offsets.is_contiguous() && offsets.numel() == ntiles + 1,
              "offsets must be the forward's int64 tile offsets");
  TORCH_CHECK(ids.scalar_type() == torch::kInt32 && ids.is_contiguous(), "ids must be the forward's int32 ids");
  TORCH_CHECK(ncon.scalar_type() == torch::kInt32 && ncon.is_contiguous() && ncon.numel() == P,
              "n_contrib must be the forward's int32 counts");
  TORCH_CHECK(span_t.scalar_type() == torch::kFloat64 && span_t.is_contiguous() && span_t.numel() == 5 * N &&
                  full_t.scalar_type() == torch::kInt32 && full_t.is_contiguous() && full_t.numel() == N,
              "span parameters must be the forward's");
  const float* m2 = means2d.data_ptr<float>();
  const float* cn = conics.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const float* zz = depths.data_ptr<float>();
  const int64_t* off = offsets.data_ptr<int64_t>();
  const int32_t* idp = ids.data_ptr<int32_t>();
  const float* tf = tfin.data_ptr<float>();
  const int32_t* nc = ncon.data_ptr<int32_t>();
  const float* thr = thr_t.data_ptr<float>();
  const double* sp = span_t.data_ptr<double>();
  const int32_t* full = full_t.data_ptr<int32_t>();
  TORCH_CHECK(rows_t.scalar_type() == torch::kUInt8 && rows_t.is_contiguous() &&
                  rows_t.numel() == ids.numel() * SPAN_REC,
              "row spans must be the forward's");
  const uint8_t* rowp = rows_t.data_ptr<uint8_t>();
  const float* gc = g_rgb.data_ptr<float>();
  const float* gd = g_depth.data_ptr<float>();
  const float* gt = g_t.data_ptr<float>();

  const int nth = threads_for(nthreads);
  // per-thread accumulators, record per Gaussian: u, v, A, B, C, σ, r, g, b, z (the order of NG)
  std::vector<double> acc(static_cast<size_t>(nth) * static_cast<size_t>(N) * NG, 0.0);

#pragma omp parallel num_threads(nth)
  {
    double* mine = acc.data() + static_cast<size_t>(omp_get_thread_num()) * static_cast<size_t>(N) * NG;
    std::vector<Rec> buf;
    std::vector<BwdState> state(1);  // value-initialised: the padding lanes hold zeros, never subnormals
    BwdState& S = state[0];
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < ntiles; ++t) {
      const int64_t n = off[t + 1] - off[t];
      if (n == 0) continue;
      const int64_t ty = t / ntx, tx = t % ntx;
      const int64_t ti0 = ty * TILE, tj0 = tx * TILE;
      const int64_t ti1 = std::min((ty + 1) * TILE, H) - 1, tj1 = std::min((tx + 1) * TILE, W) - 1;
      int32_t maxlast = 0;
      std::fill(S.last, S.last + TS, 0);
      for (int64_t i = ti0; i <= ti1; ++i) {
        for (int64_t j = tj0; j <= tj1; ++j) {
          const int64_t l = (i - ti0) * RS + (j - tj0), p = i * W + j;
          S.last[l] = nc[p];
          maxlast = std::max(maxlast, nc[p]);
          S.T[l] = tf[p];
          S.S0[l] = S.S1[l] = S.S2[l] = S.SD[l] = 0.0f;
          S.g0[l] = gc[3 * p];
          S.g1[l] = gc[3 * p + 1];
          S.g2[l] = gc[3 * p + 2];
          S.gD[l] = gd[p];
          S.gT[l] = gt[p] * tf[p];
        }
      }
      if (maxlast == 0) continue;
      gather(idp + off[t], maxlast, m2, cn, op, col, zz, thr, sp, full, buf);
      backward_tile(buf.data(), maxlast, ti0, ti1, tj0, tj1, rowp + off[t] * SPAN_REC, S, mine);
    }
  }

  auto gm = torch::empty({N, 2}, torch::kFloat32);
  auto gcn = torch::empty({N, 3}, torch::kFloat32);
  auto gop = torch::empty({N}, torch::kFloat32);
  auto gcol = torch::empty({N, 3}, torch::kFloat32);
  auto gz = torch::empty({N}, torch::kFloat32);
  float* pm = gm.data_ptr<float>();
  float* pc = gcn.data_ptr<float>();
  float* po = gop.data_ptr<float>();
  float* pl = gcol.data_ptr<float>();
  float* pz = gz.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(nth)
  for (int64_t g = 0; g < N; ++g) {
    double s[NG] = {0};
    for (int th = 0; th < nth; ++th) {
      const double* a = acc.data() + (static_cast<size_t>(th) * static_cast<size_t>(N) + g) * NG;
      for (int q = 0; q < NG; ++q) s[q] += a[q];
    }
    pm[2 * g] = float(s[0]);
    pm[2 * g + 1] = float(s[1]);
    pc[3 * g] = float(s[2]);
    pc[3 * g + 1] = float(s[3]);
    pc[3 * g + 2] = float(s[4]);
    po[g] = float(s[5]);
    pl[3 * g] = float(s[6]);
    pl[3 * g + 1] = float(s[7]);
    pl[3 * g + 2] = float(s[8]);
    pz[g] = float(s[9]);
  }
  return {gm, gcn, gop, gcol, gz};
}

// The compute entry points run without the GIL (py::gil_scoped_release: their bodies touch no Python object;
// arguments are converted before and results after), so a Python thread (the SLAM front end in --mode parallel)
// runs while a kernel does.
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  namespace py = pybind11;
  g_tile_isa = best_tile_isa();  // chosen once, before any OpenMP thread reads it
  m.def("tile_isa", []() { return std::string(ISA_NAMES[tile_isa()]); },
        "instruction set the compositing tile loops run with (baseline, avx2, avx512)");
  m.def("supported_tile_isas", &supported_tile_isas, "instruction sets of the tile loops this CPU can run");
  m.def(
      "set_tile_isa",
      [](const std::string& name) {
        if (name == "auto") {
          g_tile_isa = best_tile_isa();
          return;
        }
        const int best = best_tile_isa();
        for (int q = 0; q <= 2; ++q) {
          if (name != ISA_NAMES[q]) continue;
          TORCH_CHECK(q <= best, "tile instruction set '", name, "' is not available here (this CPU and build ",
                      "support up to '", ISA_NAMES[best], "')");
          g_tile_isa = q;
          return;
        }
        TORCH_CHECK(false, "unknown tile instruction set '", name, "'; choose auto, baseline, avx2 or avx512");
      },
      "choose the tile loops' instruction set: auto (the best supported), baseline, avx2 or avx512",
      py::arg("name"));
  m.def("depth_order", [](torch::Tensor depths, torch::Tensor visible) {
        const int64_t N = check_depths_visible(depths, visible);
        return depth_order(depths.data_ptr<float>(), visible.data_ptr<bool>(), N);
      }, "visible Gaussians by depth, stable (the radix sort project_forward uses)", py::arg("depths"),
      py::arg("visible"));
  m.def("sort_depth_order_reference", &sort_depth_order_reference,
        "visible Gaussians by depth, stable (std::stable_sort; the tests' statement)", py::arg("depths"),
        py::arg("visible"));
  m.def("project_forward", &project_forward, py::call_guard<py::gil_scoped_release>(), "Gaussian projection, forward (see raster.cpp)", py::arg("means"),
        py::arg("quats"), py::arg("scales"), py::arg("opac"), py::arg("T_cw"), py::arg("K"), py::arg("width"),
        py::arg("height"), py::arg("near"), py::arg("far"), py::arg("nthreads") = 0);
  m.def("project_backward", &project_backward, py::call_guard<py::gil_scoped_release>(), "Gaussian projection, backward (see raster.cpp)", py::arg("means"),
        py::arg("quats"), py::arg("scales"), py::arg("T_cw"), py::arg("K"), py::arg("visible"),
        py::arg("grad_means2d"), py::arg("grad_depths"), py::arg("grad_conic"), py::arg("nthreads") = 0);
  m.def("raster_forward", &raster_forward, py::call_guard<py::gil_scoped_release>(), "Gaussian compositing, forward (see raster.cpp)", py::arg("means2d"),
        py::arg("conics"), py::arg("opac"), py::arg("colors"), py::arg("depths"), py::arg("order"),
        py::arg("reach"), py::arg("width"), py::arg("height"), py::arg("nthreads") = 0);
  m.def("raster_backward", &raster_backward, py::call_guard<py::gil_scoped_release>(), "Gaussian compositing, backward (see raster.cpp)",
        py::arg("means2d"), py::arg("conics"), py::arg("opac"), py::arg("colors"), py::arg("depths"),
        py::arg("offsets"), py::arg("ids"), py::arg("T_final"), py::arg("n_contrib"), py::arg("thr"),
        py::arg("span"), py::arg("full"), py::arg("rows"), py::arg("grad_rgb"), py::arg("grad_depth"),
        py::arg("grad_T_final"), py::arg("width"), py::arg("height"), py::arg("nthreads") = 0);
}
