// The compositing tile loops of raster.cpp, forward and backward, eight pixels of a row span at a time.
//
// Included by raster.cpp once per instruction set, each time inside its own namespace and with BB_ISA set:
// 0 = the compiler's baseline, 1 = AVX2 + FMA, 2 = AVX-512 F + VL + FMA (the last two under a
// `#pragma GCC target`, no -march flag). The arithmetic is GCC/Clang vector extensions throughout; only `any`
// and `fmadd` differ by instruction set. With BB_ISA 0, fmadd(a, b, c) is a * b + c, two roundings, and every
// expression below is the operation sequence the loops had before FMA was used (bit for bit); with FMA the
// products that are summed into an accumulator (and the steps of vexp) round once instead of twice, which
// changes results in the last bit only. The power -0.5 (A dx² + C dy²) - B dx dy is never fused: it is the
// reference's float32 expression, whose rounding the row spans' exactness argument bounds (raster.cpp header).
// Needs from the including file: Rec, FwdState, BwdState, v8f, v8i, v4i, VW, RS, TS, SPAN_REC, NO_SPAN, LANE_F,
// LANE_I, NG, the ALPHA/T constants, row_range, col_range, BB_INLINE.

BB_INLINE v8f vload(const float* p) {
  v8f v;
  __builtin_memcpy(&v, p, sizeof v);
  return v;
}
BB_INLINE void vstore(float* p, v8f v) { __builtin_memcpy(p, &v, sizeof v); }
BB_INLINE v8i vloadi(const int32_t* p) {
  v8i v;
  __builtin_memcpy(&v, p, sizeof v);
  return v;
}
BB_INLINE void vstorei(int32_t* p, v8i v) { __builtin_memcpy(p, &v, sizeof v); }

// Whether any lane of a mask (lanes 0 or -1) is set. AVX: one vptest. SSE2: OR of the two halves and one
// sign-bit gather (four instructions where the lane-by-lane OR took seventeen).
BB_INLINE bool any(v8i m) {
#if BB_ISA >= 1
  const __m256i b = reinterpret_cast<__m256i>(m);
  return !_mm256_testz_si256(b, b);
#elif defined(__SSE2__)
  const v4i h = __builtin_shufflevector(m, m, 0, 1, 2, 3) | __builtin_shufflevector(m, m, 4, 5, 6, 7);
  return _mm_movemask_ps(reinterpret_cast<__m128>(h)) != 0;
#else
  int32_t r = 0;
  for (int q = 0; q < VW; ++q) r |= m[q];
  return r != 0;
#endif
}
BB_INLINE v8f splat(float x) { return v8f{} + x; }

// a * b + c: one rounding with FMA, two without (see the top of this file).
BB_INLINE v8f fmadd(v8f a, v8f b, v8f c) {
#if BB_ISA >= 1
  return _mm256_fmadd_ps(a, b, c);
#else
  return a * b + c;
#endif
}
BB_INLINE v8f fmadd(v8f a, float b, v8f c) { return fmadd(a, splat(b), c); }

// exp(x) for float32 lanes (Cody-Waite reduction by ln 2, degree-6 minimax polynomial of Cephes' expf):
// relative error below 2e-7 (about 2 ulp; torch's own vectorised exp is within 1 ulp), exact at x = 0, for
// VEXP_LO <= x <= 88; x is clamped to that range. The callers only use lanes with x >= the skip threshold
// ln(ALPHA_MIN/σ) - 0.01 >= -5.56 (σ <= 1); the clamp keeps every other (masked) lane's arithmetic clear of
// subnormal numbers, which are slow. Lanes given NaN return NaN (the callers' α test masks them out).
constexpr float VEXP_LO = -30.0f;
BB_INLINE v8f vexp(v8f x) {
  x = x > 88.3762626647949f ? splat(88.3762626647949f) : x;
  x = x < VEXP_LO ? splat(VEXP_LO) : x;
  const v8f fx = fmadd(x, 1.44269504088896341f, splat(0.5f));
  v8i n = __builtin_convertvector(fx, v8i);  // truncation; make it floor
  const v8i gt = __builtin_convertvector(n, v8f) > fx;
  n = n + gt;  // gt lanes are -1
  const v8f nf = __builtin_convertvector(n, v8f);
  v8f r = fmadd(nf, -0.693359375f, x);  // x - n ln2 in two parts (Cody-Waite)
  r = fmadd(nf, 2.12194440e-4f, r);
  const v8f r2 = r * r;
  v8f p = splat(1.9875691500e-4f);
  p = fmadd(p, r, splat(1.3981999507e-3f));
  p = fmadd(p, r, splat(8.3334519073e-3f));
  p = fmadd(p, r, splat(4.1665795894e-2f));
  p = fmadd(p, r, splat(1.6666665459e-1f));
  p = fmadd(p, r, splat(5.0000001201e-1f));
  p = fmadd(p, r2, r) + 1.0f;
  const v8i bits = (n + 127) << 23;
  v8f scale;
  __builtin_memcpy(&scale, &bits, sizeof scale);
  const v8f out = p * scale;
  const v8i nan = x != x;
  return nan ? x : out;
}

// Front-to-back compositing of entries kbase .. kbase + n - 1 of one tile's depth-sorted list (buf[0] is entry
// kbase), Gaussian-outer, pixel-inner, with S the tile's state after the entries before kbase (kbase = 0: S is
// initialised here) and alive the number of its pixels whose T is still >= T_MIN; returns that number after
// these entries (0: the tile is done). Records the row spans of every entry it visits in rows (rows[0] is entry
// kbase's record; the backward visits no other entries).
int64_t forward_tile(const Rec* buf, int64_t n, int64_t kbase, int64_t ti0, int64_t ti1, int64_t tj0, int64_t tj1,
                     FwdState& S, uint8_t* rows, int64_t alive) {
  if (kbase == 0) {
    for (int64_t q = 0; q < TS; ++q) {
      S.T[q] = 1.0f;
      S.c0[q] = S.c1[q] = S.c2[q] = S.d[q] = 0.0f;
      S.last[q] = 0;
    }
  }
  for (int64_t k = 0; k < n && alive > 0; ++k) {
    const Rec& r = buf[k];
    uint8_t* span = rows + k * SPAN_REC;
    std::fill(span, span + SPAN_REC, NO_SPAN);
    int64_t i0, i1;
    if (!row_range(r, ti0, ti1, i0, i1)) continue;
    span[0] = static_cast<uint8_t>(i0 - ti0);
    span[1] = static_cast<uint8_t>(i1 - ti0);
    span += 2;
    const v8i kk = v8i{} + static_cast<int32_t>(kbase + k + 1);  // n_contrib: one past the list position
    v8i died_all{};  // lanes whose transmittance fell below T_MIN at this Gaussian (-1 each)
    for (int64_t i = i0; i <= i1; ++i) {
      int64_t j0, j1;
      if (!col_range(r, i, tj0, tj1, j0, j1)) continue;
      span[2 * (i - ti0)] = static_cast<uint8_t>(j0 - tj0);
      span[2 * (i - ti0) + 1] = static_cast<uint8_t>(j1 - tj0);
      const float dy = float(i) - r.v;
      const float cdy = r.C * dy * dy;  // (A dx dx + C dy dy): C*dy*dy is one left-to-right product
      const int64_t base = (i - ti0) * RS - tj0;
      for (int64_t jj = j0; jj <= j1; jj += VW) {
        const int64_t l = base + jj;
        const v8i inside = LANE_I < static_cast<int32_t>(j1 - jj + 1);
        const v8f T = vload(S.T + l);
        const v8f dx = (splat(float(jj)) + LANE_F) - r.u;
        const v8f pw = -0.5f * (r.A * dx * dx + cdy) - r.B * dx * dy;
        v8i m = inside & (T >= T_MIN) & ~(pw < r.thr);
        if (!any(m)) continue;
        const v8f raw = r.op * vexp(pw);
        const v8f a = ALPHA_MAX < raw ? splat(ALPHA_MAX) : raw;  // std::min(raw, 0.99) (NaN stays NaN)
        m &= a >= ALPHA_MIN;
        if (!any(m)) continue;
        const v8f w = a * T;
        const v8f c0 = vload(S.c0 + l), c1 = vload(S.c1 + l), c2 = vload(S.c2 + l), d = vload(S.d + l);
        vstore(S.c0 + l, m ? fmadd(w, r.c0, c0) : c0);
        vstore(S.c1 + l, m ? fmadd(w, r.c1, c1) : c1);
        vstore(S.c2 + l, m ? fmadd(w, r.c2, c2) : c2);
        vstore(S.d + l, m ? fmadd(w, r.z, d) : d);
        const v8f Tn = T * (1.0f - a);
        vstore(S.T + l, m ? Tn : T);
        vstorei(S.last + l, m ? kk : vloadi(S.last + l));
        died_all += m & ~(Tn >= T_MIN);
      }
    }
    for (int q = 0; q < VW; ++q) alive += died_all[q];  // died lanes are -1
  }
  return alive;
}

BB_INLINE double hsum(v8f v) {
  double s = 0;
  for (int q = 0; q < VW; ++q) s += v[q];
  return s;
}

// Back-to-front gradient walk of one tile, eight pixels at a time, in float32 (the recovered transmittances
// T_i = T_{i+1}/(1-α_i) and the sums behind each contributor carry a relative error of about (number of
// contributors) x 6e-8, far inside what the gradients need); adds each Gaussian's tile sum into the double
// accumulator acc (record NG per Gaussian).
void backward_tile(const Rec* buf, int32_t maxlast, int64_t ti0, int64_t ti1, int64_t tj0, int64_t tj1,
                   const uint8_t* rows, BwdState& S, double* acc) {
  for (int64_t k = maxlast - 1; k >= 0; --k) {
    const Rec& r = buf[k];
    // the accumulator rows are scattered over the Gaussians: fetch the next one's while this one is summed
    if (k > 0) {
      __builtin_prefetch(acc + static_cast<size_t>(buf[k - 1].gid) * NG, 1);
      __builtin_prefetch(acc + static_cast<size_t>(buf[k - 1].gid) * NG + NG - 1, 1);
    }
    const uint8_t* rec = rows + k * SPAN_REC;
    if (rec[0] == NO_SPAN) continue;
    const uint8_t* span = rec + 2;
    v8f G0{}, G1{}, G2{}, G3{}, G4{}, G5{}, G6{}, G7{}, G8{}, G9{};
    bool touched = false;
    const v8i kk = v8i{} + static_cast<int32_t>(k);
    for (int64_t i = ti0 + rec[0]; i <= ti0 + rec[1]; ++i) {
      if (span[2 * (i - ti0)] == NO_SPAN) continue;
      const int64_t j0 = tj0 + span[2 * (i - ti0)], j1 = tj0 + span[2 * (i - ti0) + 1];
      const float dy = float(i) - r.v;
      const float cdy = r.C * dy * dy;
      const float hdy2 = -0.5f * dy * dy;
      const int64_t base = (i - ti0) * RS - tj0;
      for (int64_t jj = j0; jj <= j1; jj += VW) {
        const int64_t l = base + jj;
        v8i m = (LANE_I < static_cast<int32_t>(j1 - jj + 1)) & (kk < vloadi(S.last + l));
        if (!any(m)) continue;
        const v8f dx = (splat(float(jj)) + LANE_F) - r.u;
        const v8f pw = -0.5f * (r.A * dx * dx + cdy) - r.B * dx * dy;
        m &= ~(pw < r.thr);
        if (!any(m)) continue;
        const v8f Gf = vexp(pw);
        const v8f raw = r.op * Gf;
        const v8f a = ALPHA_MAX < raw ? splat(ALPHA_MAX) : raw;  // std::min(raw, 0.99)
        m &= a >= ALPHA_MIN;
        if (!any(m)) continue;
        touched = true;
        const v8i mu = m & (raw <= ALPHA_MAX);  // the clamp passes the gradient
        const v8f inv = 1.0f / (1.0f - a);
        const v8f T = vload(S.T + l);
        const v8f Ti = T * inv;  // transmittance in front of k
        const v8f w = a * Ti;
        const v8f gC0 = vload(S.g0 + l), gC1 = vload(S.g1 + l), gC2 = vload(S.g2 + l), gD = vload(S.gD + l);
        const v8f S0 = vload(S.S0 + l), S1 = vload(S.S1 + l), S2 = vload(S.S2 + l), SD = vload(S.SD + l);
        G6 = m ? fmadd(gC0, w, G6) : G6;
        G7 = m ? fmadd(gC1, w, G7) : G7;
        G8 = m ? fmadd(gC2, w, G8) : G8;
        G9 = m ? fmadd(gD, w, G9) : G9;
        // ∂L/∂α: gC·(c T_i - S/(1-α)) + gD (z T_i - SD/(1-α)) - gT T_final/(1-α), summed left to right
        v8f dA = gC0 * (r.c0 * Ti - S0 * inv);
        dA = fmadd(gC1, r.c1 * Ti - S1 * inv, dA);
        dA = fmadd(gC2, r.c2 * Ti - S2 * inv, dA);
        dA = fmadd(gD, r.z * Ti - SD * inv, dA);
        dA = dA - vload(S.gT + l) * inv;
        vstore(S.S0 + l, m ? fmadd(w, r.c0, S0) : S0);
        vstore(S.S1 + l, m ? fmadd(w, r.c1, S1) : S1);
        vstore(S.S2 + l, m ? fmadd(w, r.c2, S2) : S2);
        vstore(S.SD + l, m ? fmadd(w, r.z, SD) : SD);
        vstore(S.T + l, m ? Ti : T);
        const v8f gp = dA * raw;  // ∂L/∂power
        G5 = mu ? fmadd(dA, Gf, G5) : G5;
        G0 = mu ? fmadd(gp, r.A * dx + r.B * dy, G0) : G0;
        G1 = mu ? fmadd(gp, r.B * dx + r.C * dy, G1) : G1;
        G2 = mu ? fmadd(gp, -0.5f * dx * dx, G2) : G2;
        G3 = mu ? fmadd(gp, -dx * dy, G3) : G3;
        G4 = mu ? fmadd(gp, hdy2, G4) : G4;
      }
    }
    if (touched) {
      double* dst = acc + static_cast<size_t>(r.gid) * NG;
      dst[0] += hsum(G0);
      dst[1] += hsum(G1);
      dst[2] += hsum(G2);
      dst[3] += hsum(G3);
      dst[4] += hsum(G4);
      dst[5] += hsum(G5);
      dst[6] += hsum(G6);
      dst[7] += hsum(G7);
      dst[8] += hsum(G8);
      dst[9] += hsum(G9);
    }
  }
}
