// Per-tile forward and backward compositing over 16 x 16 pixels, SIMD over a 16-pixel row.
// Included once per instruction set (inside a `#pragma GCC target` region and a namespace)
// after the V / M vector helpers. Uses no std templates so nothing leaks out of the region.
//
// The forward and the backward evaluate alpha through the same `eval_row` with contraction
// off, so the backward sees bit-identical alphas and cutoff decisions.

static inline int clampi(int x, int lo, int hi) { return x < lo ? lo : (x > hi ? hi : x); }

struct Splat {
  float mx, my, ca, cb, cc, op, r, g, b, z, rx, ry, r2;
};

static inline Splat load_splat(const float* q) {
  return {q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9], q[10], q[11],
          q[12] * gsd::kR2Margin + 1e-4f};
}

// Does the support ellipse cross pixel centres x in [xlo, xhi] on the row at offset dy?
static inline bool row_hits(const Splat& s, float dy, float xlo, float xhi) {
  const float disc = s.cb * s.cb * dy * dy - s.ca * (s.cc * dy * dy - s.r2);
  if (disc < 0.0f) return false;
  const float sq = sqrtf(disc), mid = s.mx - s.cb * dy / s.ca, half = sq / s.ca;
  return mid + half >= xlo && mid - half <= xhi;
}

// Row range [*jlo, *jhi] of the tile (origin y0, nrows rows) whose pixel centres lie in the
// splat's support box.
static inline void row_range(const Splat& s, int y0, int nrows, int* jlo, int* jhi) {
  *jlo = clampi((int)ceilf(s.my - s.ry - 0.5f - (float)y0), 0, 16);
  *jhi = clampi((int)floorf(s.my + s.ry - 0.5f - (float)y0), -1, nrows - 1);
}

// power = -0.5 (a dx^2 + c dy^2) - b dx dy; raw = opacity * exp(power); alpha = min(raw, max).
// Returns the lane bits where the splat contributes (power <= 0, power >= power_min,
// alpha >= alpha_min).
static inline uint32_t eval_row(const gsd::RasterArgs& A, const Splat& s, V adx2, V dx, float dy,
                                V* power, V* gauss, V* raw, V* alpha) {
  V quad = vadd(adx2, vset1(s.cc * dy * dy));
  *power = vsub(vmul(vset1(-0.5f), quad), vmul(vset1(s.cb * dy), dx));
  *gauss = vexp(*power);
  *raw = vmul(vset1(s.op), *gauss);
  *alpha = vmin(*raw, vset1(A.alpha_max));
  return mbits(vle(*power, vset1(0.0f))) & mbits(vge(*power, vset1(A.power_min))) &
         mbits(vge(*alpha, vset1(A.alpha_min)));
}

// Forward compositing of one tile, row by row: the 16 pixels of a row live in registers
// (T, rgb, depth, last contributor) and the row stops as soon as all of them are done.
static void fwd_tile(const gsd::RasterArgs& A, int64_t tile) {
  const int64_t per_cam = (int64_t)A.TX * A.TY;
  const int64_t cam = tile / per_cam;
  const int rem = (int)(tile % per_cam);
  const int x0 = (rem % A.TX) * 16, y0 = (rem / A.TX) * 16;
  const int nrows = clampi(A.H - y0, 0, 16), ncols = clampi(A.W - x0, 0, 16);
  const uint32_t lane_bits = ncols == 16 ? 0xFFFFu : ((1u << ncols) - 1u);
  const V lanes = vadd(vlanes(), vset1((float)x0));
  const float xlo = (float)x0 + 0.5f, xhi = (float)(x0 + ncols) - 0.5f;
  const V one = vset1(1.0f), zero = vset1(0.0f), t_min = vset1(A.t_min);
  const int64_t start = A.offsets[tile], end = A.offsets[tile + 1];
  alignas(64) float T[16], CR[16], CG[16], CB[16], CD[16], NC[16];
  for (int j = 0; j < nrows; ++j) {
    const float py = (float)(y0 + j) + 0.5f;
    V Tv = one, R = zero, G = zero, B = zero, D = zero, L = zero;
    uint32_t active = lane_bits;
    for (int64_t k = start; k < end; ++k) {
      const float* q = A.g + (int64_t)gsd::kStride * A.ids[k];
      const float dy = py - q[1];
      if (dy > q[11] || dy < -q[11]) continue;
      const Splat s = load_splat(q);
      if (!row_hits(s, dy, xlo, xhi)) continue;
      const V dx = vsub(lanes, vset1(s.mx));
      const V adx2 = vmul(vmul(vset1(s.ca), dx), dx);
      V power, gauss, raw, alpha;
      const uint32_t m = eval_row(A, s, adx2, dx, dy, &power, &gauss, &raw, &alpha) & active;
      if (!m) continue;
      const V test = vmul(Tv, vsub(one, alpha));
      const uint32_t stop = m & mbits(vlt(test, t_min));
      const uint32_t con = m & ~stop;
      if (con) {
        const M cm = mfrom(con);
        const V w = vselect(cm, vmul(alpha, Tv), zero);
        R = vfma(w, vset1(s.r), R);
        G = vfma(w, vset1(s.g), G);
        B = vfma(w, vset1(s.b), B);
        D = vfma(w, vset1(s.z), D);
        Tv = vselect(cm, test, Tv);
        L = vselect(cm, vset1((float)(k - start + 1)), L);
      }
      if (stop) {
        active &= ~stop;
        if (!active) break;
      }
    }
    vstore(T, Tv);
    vstore(CR, R);
    vstore(CG, G);
    vstore(CB, B);
    vstore(CD, D);
    vstore(NC, L);
    const int64_t row = (cam * A.H + y0 + j) * A.W + x0;
    for (int i = 0; i < ncols; ++i) {
      const int64_t o = row + i;
      A.color[3 * o + 0] = CR[i] + T[i] * A.bg[0];
      A.color[3 * o + 1] = CG[i] + T[i] * A.bg[1];
      A.color[3 * o + 2] = CB[i] + T[i] * A.bg[2];
      A.depth[o] = CD[i];
      A.alpha[o] = 1.0f - T[i];
      A.t_final[o] = T[i];
      A.n_contrib[o] = (int32_t)NC[i];
    }
  }
}

// Reverse compositing of one tile: gradients w.r.t. the packed splat (mean2d, conic,
// opacity, rgb, z) accumulated into `gbuf` (this thread's [C * N, kStride] buffer).
static void bwd_tile(const gsd::RasterArgs& A, int64_t tile, float* gbuf) {
  const int64_t per_cam = (int64_t)A.TX * A.TY;
  const int64_t cam = tile / per_cam;
  const int rem = (int)(tile % per_cam);
  const int x0 = (rem % A.TX) * 16, y0 = (rem / A.TX) * 16;
  const int nrows = clampi(A.H - y0, 0, 16), ncols = clampi(A.W - x0, 0, 16);
  alignas(64) float T[256], ACC[256], NC[256], DR[256], DG[256], DB[256], DD[256], FP[256];
  int row_max[16];
  int tile_max = 0;
  for (int j = 0; j < 16; ++j) {
    row_max[j] = 0;
    for (int i = 0; i < 16; ++i) {
      const int p = 16 * j + i;
      ACC[p] = 0.0f;
      if (j < nrows && i < ncols) {
        const int64_t o = (cam * A.H + y0 + j) * A.W + x0 + i;
        T[p] = A.t_final[o];
        NC[p] = (float)A.n_contrib[o];
        DR[p] = A.g_color[3 * o + 0];
        DG[p] = A.g_color[3 * o + 1];
        DB[p] = A.g_color[3 * o + 2];
        DD[p] = A.g_depth[o];
        // dL/dalpha_k gets -(sum_behind + T_final (bg . dC - dA)) / (1 - alpha_k).
        FP[p] = T[p] * (A.bg[0] * DR[p] + A.bg[1] * DG[p] + A.bg[2] * DB[p] - A.g_alpha[o]);
        if (A.n_contrib[o] > row_max[j]) row_max[j] = A.n_contrib[o];
      } else {
        T[p] = 1.0f;
        NC[p] = DR[p] = DG[p] = DB[p] = DD[p] = FP[p] = 0.0f;
      }
    }
    if (row_max[j] > tile_max) tile_max = row_max[j];
  }
  const V lanes = vadd(vlanes(), vset1((float)x0));
  const float xlo = (float)x0 + 0.5f, xhi = (float)(x0 + ncols) - 0.5f;
  const V one = vset1(1.0f), zero = vset1(0.0f), amax = vset1(A.alpha_max);
  const V neg_half = vset1(-0.5f);
  const int64_t start = A.offsets[tile];
  for (int kl = tile_max - 1; kl >= 0; --kl) {
    const int32_t gid = A.ids[start + kl];
    const Splat s = load_splat(A.g + (int64_t)gsd::kStride * gid);
    int jlo, jhi;
    row_range(s, y0, nrows, &jlo, &jhi);
    if (jlo > jhi) continue;
    const V dx = vsub(lanes, vset1(s.mx));
    const V adx2 = vmul(vmul(vset1(s.ca), dx), dx);
    const V kk = vset1((float)(kl + 1));
    V gmx = zero, gmy = zero, ga = zero, gb = zero, gc = zero, gop = zero;
    V gr = zero, gg = zero, gbl = zero, gz = zero;
    bool any = false;
    for (int j = jlo; j <= jhi; ++j) {
      if (row_max[j] <= kl) continue;
      const float dy = ((float)(y0 + j) + 0.5f) - s.my;
      if (!row_hits(s, dy, xlo, xhi)) continue;
      V power, gauss, raw, alpha;
      uint32_t m = eval_row(A, s, adx2, dx, dy, &power, &gauss, &raw, &alpha);
      m &= mbits(vle(kk, vload(NC + 16 * j)));
      if (!m) continue;
      any = true;
      const M mm = mfrom(m);
      float* Tj = T + 16 * j;
      float* ACCj = ACC + 16 * j;
      const V one_m = vsub(one, alpha);
      const V Tv = vload(Tj);
      const V Tb = vdiv(Tv, one_m);
      const V w = vselect(mm, vmul(alpha, Tb), zero);
      const V dr = vload(DR + 16 * j), dg = vload(DG + 16 * j), db = vload(DB + 16 * j);
      const V dd = vload(DD + 16 * j);
      const V cd = vadd(vadd(vmul(vset1(s.r), dr), vmul(vset1(s.g), dg)),
                        vadd(vmul(vset1(s.b), db), vmul(vset1(s.z), dd)));
      const V acc = vload(ACCj);
      const V dalpha = vsub(vmul(Tb, cd), vdiv(vadd(acc, vload(FP + 16 * j)), one_m));
      gr = vfma(w, dr, gr);
      gg = vfma(w, dg, gg);
      gbl = vfma(w, db, gbl);
      gz = vfma(w, dd, gz);
      const uint32_t unclamped = m & mbits(vle(raw, amax));
      const V dal = vselect(mfrom(unclamped), dalpha, zero);
      gop = vfma(gauss, dal, gop);
      const V dpow = vmul(raw, dal);
      const V vdy = vset1(dy);
      gmx = vfma(dpow, vadd(vmul(vset1(s.ca), dx), vset1(s.cb * dy)), gmx);
      gmy = vfma(dpow, vadd(vmul(vset1(s.cb), dx), vset1(s.cc * dy)), gmy);
      ga = vfma(vmul(neg_half, vmul(dx, dx)), dpow, ga);
      gb = vfma(vmul(vset1(-dy), dx), dpow, gb);
      gc = vfma(vmul(neg_half, vmul(vdy, vdy)), dpow, gc);
      vstore(ACCj, vfma(w, cd, acc));
      vstore(Tj, vselect(mm, Tb, Tv));
    }
    if (any) {
      float* o = gbuf + (int64_t)gsd::kStride * gid;
      o[0] += vhsum(gmx);
      o[1] += vhsum(gmy);
      o[2] += vhsum(ga);
      o[3] += vhsum(gb);
      o[4] += vhsum(gc);
      o[5] += vhsum(gop);
      o[6] += vhsum(gr);
      o[7] += vhsum(gg);
      o[8] += vhsum(gbl);
      o[9] += vhsum(gz);
    }
  }
}
