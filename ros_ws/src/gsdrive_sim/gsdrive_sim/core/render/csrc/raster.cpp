// Compiled CPU rasterizer of gsdrive_sim.core.render: tile binning (one depth radix sort +
// counting-sort scatter), forward compositing and its backward, with OpenMP over tiles and
// SIMD over the 16 pixels of a tile row. The SIMD kernels are compiled twice, for AVX-512
// and for AVX2 (+FMA), in target-pragma regions; the host code is plain x86-64.
#include <omp.h>
#include <torch/extension.h>
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace gsd {
constexpr int kTile = 16;
// Packed floats per splat (one 64-byte line): mx my a b c opacity r g b z rx ry r2 0 0 0, with
// r2 the support radius^2 in Mahalanobis units (the pixel rule d^2 <= r2 bounds every hit).
constexpr int kStride = 16;
constexpr float kR2Margin = 1.002f;  // slack on r2 for float rounding in culling tests

struct RasterArgs {
  const float* g;
  const int32_t* ids;
  const int64_t* offsets;
  int W, H, TX, TY;
  float alpha_max, alpha_min, power_min, t_min;
  float bg[3];
  float* color;
  float* depth;
  float* alpha;
  float* t_final;
  int32_t* n_contrib;
  const float* g_color;
  const float* g_depth;
  const float* g_alpha;
};
}  // namespace gsd

#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace gsd_avx2 {
#include "simd_avx2.inc"
#include "raster_body.inc"
}  // namespace gsd_avx2
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx512f,avx512dq,avx512bw,avx512vl,avx2,fma")
namespace gsd_avx512 {
#include "simd_avx512.inc"
#include "raster_body.inc"
}  // namespace gsd_avx512
#pragma GCC pop_options

namespace {

bool cpu_has_avx2() { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
bool cpu_has_avx512() {
  return cpu_has_avx2() && __builtin_cpu_supports("avx512f") &&
         __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512vl");
}

void check_packed(const torch::Tensor& packed) {
  TORCH_CHECK(packed.device().is_cpu(), "packed splats must be on the CPU");
  TORCH_CHECK(packed.scalar_type() == torch::kFloat32, "packed splats must be float32");
  TORCH_CHECK((packed.dim() == 3 || packed.dim() == 2) && packed.size(-1) == gsd::kStride,
              "packed splats must be [C, N, 16] or [M, 16], got ", packed.sizes());
  TORCH_CHECK(packed.is_contiguous(), "packed splats must be contiguous");
}

inline void tile_range(const float* q, int TX, int TY, int* x0, int* x1, int* y0, int* y1) {
  const float t = (float)gsd::kTile;
  *x0 = std::clamp((int)std::floor((q[0] - q[10]) / t), 0, TX - 1);
  *x1 = std::clamp((int)std::floor((q[0] + q[10]) / t), -1, TX - 1);
  *y0 = std::clamp((int)std::floor((q[1] - q[11]) / t), 0, TY - 1);
  *y1 = std::clamp((int)std::floor((q[1] + q[11]) / t), -1, TY - 1);
}

// Exact test: does the support ellipse d^2 = a dx^2 + 2 b dx dy + c dy^2 <= r2 meet the box
// of the tile's pixel centres? (The minimum of the quadratic over the box is at the mean if
// it is inside, else on one of the four edges, each a clamped 1D minimisation.)
inline bool tile_hits(const float* q, int tx, int ty, int W, int H) {
  const float mx = q[0], my = q[1], a = q[2], b = q[3], c = q[4];
  const float r2 = q[12] * gsd::kR2Margin + 1e-4f;
  const float X0 = tx * 16 + 0.5f, X1 = std::min(tx * 16 + 15.5f, W - 0.5f);
  const float Y0 = ty * 16 + 0.5f, Y1 = std::min(ty * 16 + 15.5f, H - 0.5f);
  if (mx >= X0 && mx <= X1 && my >= Y0 && my <= Y1) return true;
  const float dxlo = X0 - mx, dxhi = X1 - mx, dylo = Y0 - my, dyhi = Y1 - my;
  auto at_dx = [&](float dx) {
    const float dy = std::clamp(-b * dx / c, dylo, dyhi);
    return a * dx * dx + 2.0f * b * dx * dy + c * dy * dy;
  };
  auto at_dy = [&](float dy) {
    const float dx = std::clamp(-b * dy / a, dxlo, dxhi);
    return a * dx * dx + 2.0f * b * dx * dy + c * dy * dy;
  };
  return std::min(std::min(at_dx(dxlo), at_dx(dxhi)), std::min(at_dy(dylo), at_dy(dyhi))) <= r2;
}

// LSD radix sort of (key, value) by 32-bit key in three 11-bit passes (stable).
void radix_sort(std::vector<uint32_t>& keys, std::vector<int32_t>& vals) {
  const size_t n = keys.size();
  std::vector<uint32_t> k2(n);
  std::vector<int32_t> v2(n);
  for (int pass = 0; pass < 3; ++pass) {
    const int shift = pass * 11;
    uint32_t count[2049] = {0};
    for (size_t i = 0; i < n; ++i) ++count[((keys[i] >> shift) & 2047u) + 1];
    for (int b = 0; b < 2048; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < n; ++i) {
      const uint32_t pos = count[(keys[i] >> shift) & 2047u]++;
      k2[pos] = keys[i];
      v2[pos] = vals[i];
    }
    keys.swap(k2);
    vals.swap(v2);
  }
}

int num_threads() { return std::max(1, at::get_num_threads()); }

}  // namespace

// Tile lists, front to back: [offsets int64 [C*TY*TX + 1], ids int32 [P]] where ids are rows
// of the packed splats viewed as [M, 16] and camera c owns rows cam_rows[c]..cam_rows[c+1].
std::vector<torch::Tensor> bin_splats(const torch::Tensor& packed, const torch::Tensor& cam_rows,
                                      int64_t width, int64_t height) {
  check_packed(packed);
  TORCH_CHECK(cam_rows.scalar_type() == torch::kInt64 && cam_rows.dim() == 1 &&
                  cam_rows.numel() >= 2 && cam_rows.is_contiguous(),
              "cam_rows must be int64 [C + 1]");
  const int C = (int)cam_rows.numel() - 1;
  const int64_t* rows = cam_rows.data_ptr<int64_t>();
  const int64_t M = packed.numel() / gsd::kStride;
  TORCH_CHECK(rows[0] == 0 && rows[C] <= M, "cam_rows out of range");
  TORCH_CHECK(M < (int64_t)INT32_MAX, "too many splats for int32 ids");
  const int TX = (int)((width + gsd::kTile - 1) / gsd::kTile);
  const int TY = (int)((height + gsd::kTile - 1) / gsd::kTile);
  const int64_t per_cam = (int64_t)TX * TY;
  const float* g = packed.data_ptr<float>();
  // Per camera: radix sort by depth, then walk the splats front to back, recording each
  // (tile, splat) hit in order and counting hits per tile.
  std::vector<std::vector<int32_t>> pair_tile(C), pair_splat(C);
  std::vector<int64_t> counts(C * per_cam + 1, 0);
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int c = 0; c < C; ++c) {
    std::vector<uint32_t> keys;
    std::vector<int32_t> vals;
    const int64_t base = rows[c], N = rows[c + 1] - rows[c];
    TORCH_CHECK(N >= 0, "cam_rows must not decrease");
    const float* gc = g + base * gsd::kStride;
    for (int64_t n = 0; n < N; ++n) {
      const float* q = gc + n * gsd::kStride;
      if (!(q[10] > 0.0f)) continue;
      uint32_t key;
      std::memcpy(&key, &q[9], 4);  // z > near > 0: the float bits sort like the floats
      keys.push_back(key);
      vals.push_back((int32_t)n);
    }
    radix_sort(keys, vals);
    int64_t* cnt = counts.data() + 1 + c * per_cam;
    std::vector<int32_t>& pt = pair_tile[c];
    std::vector<int32_t>& ps = pair_splat[c];
    pt.reserve(vals.size() * 2);
    ps.reserve(vals.size() * 2);
    for (int32_t n : vals) {
      int x0, x1, y0, y1;
      const float* q = gc + (int64_t)n * gsd::kStride;
      tile_range(q, TX, TY, &x0, &x1, &y0, &y1);
      for (int ty = y0; ty <= y1; ++ty)
        for (int tx = x0; tx <= x1; ++tx)
          if (tile_hits(q, tx, ty, (int)width, (int)height)) {
            ++cnt[ty * TX + tx];
            pt.push_back(ty * TX + tx);
            ps.push_back((int32_t)(base + n));
          }
    }
  }
  auto offsets = torch::empty({C * per_cam + 1}, torch::kInt64);
  int64_t* off = offsets.data_ptr<int64_t>();
  off[0] = 0;
  for (int64_t t = 0; t < C * per_cam; ++t) off[t + 1] = off[t] + counts[t + 1];
  auto ids = torch::empty({off[C * per_cam]}, torch::kInt32);
  int32_t* id = ids.data_ptr<int32_t>();
  // Counting-sort scatter: pairs arrive front to back, so every tile list stays ordered.
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int c = 0; c < C; ++c) {
    std::vector<int64_t> cursor(off + c * per_cam, off + (c + 1) * per_cam);
    const std::vector<int32_t>& pt = pair_tile[c];
    const std::vector<int32_t>& ps = pair_splat[c];
    for (size_t i = 0; i < pt.size(); ++i) id[cursor[pt[i]]++] = ps[i];
  }
  return {offsets, ids};
}

namespace {

gsd::RasterArgs make_args(const torch::Tensor& packed, const torch::Tensor& offsets,
                          const torch::Tensor& ids, int64_t n_cams, int64_t width, int64_t height,
                          const std::vector<double>& bg, double alpha_max, double alpha_min,
                          double power_min, double t_min) {
  check_packed(packed);
  TORCH_CHECK(offsets.scalar_type() == torch::kInt64 && offsets.is_contiguous(), "offsets");
  TORCH_CHECK(ids.scalar_type() == torch::kInt32 && ids.is_contiguous(), "ids");
  TORCH_CHECK(bg.size() == 3, "background must have 3 values");
  gsd::RasterArgs a{};
  a.g = packed.data_ptr<float>();
  a.ids = ids.data_ptr<int32_t>();
  a.offsets = offsets.data_ptr<int64_t>();
  a.W = (int)width;
  a.H = (int)height;
  a.TX = (int)((width + gsd::kTile - 1) / gsd::kTile);
  a.TY = (int)((height + gsd::kTile - 1) / gsd::kTile);
  TORCH_CHECK(offsets.numel() == n_cams * a.TX * a.TY + 1, "offsets size mismatch");
  a.alpha_max = (float)alpha_max;
  a.alpha_min = (float)alpha_min;
  a.power_min = (float)power_min;
  a.t_min = (float)t_min;
  for (int i = 0; i < 3; ++i) a.bg[i] = (float)bg[i];
  return a;
}

// Tiles ordered by descending list length so the dynamic schedule ends balanced.
std::vector<int64_t> tile_order(const int64_t* off, int64_t n_tiles) {
  std::vector<int64_t> order(n_tiles);
  for (int64_t t = 0; t < n_tiles; ++t) order[t] = t;
  std::stable_sort(order.begin(), order.end(), [off](int64_t a, int64_t b) {
    return off[a + 1] - off[a] > off[b + 1] - off[b];
  });
  return order;
}

bool use_avx512(int64_t simd) {
  TORCH_CHECK(cpu_has_avx2(), "this CPU has no AVX2/FMA: use the torch backend");
  if (simd == 512) {
    TORCH_CHECK(cpu_has_avx512(), "this CPU has no AVX-512");
    return true;
  }
  return false;
}

}  // namespace

// Forward: [color [C,H,W,3], depth [C,H,W], alpha [C,H,W], t_final [C,H,W], n_contrib int32].
std::vector<torch::Tensor> render_fwd(const torch::Tensor& packed, const torch::Tensor& offsets,
                                      const torch::Tensor& ids, int64_t n_cams, int64_t width,
                                      int64_t height, std::vector<double> bg, double alpha_max,
                                      double alpha_min, double power_min, double t_min,
                                      int64_t simd) {
  gsd::RasterArgs a = make_args(packed, offsets, ids, n_cams, width, height, bg, alpha_max,
                                alpha_min, power_min, t_min);
  const bool wide = use_avx512(simd);
  const int64_t C = n_cams;
  auto color = torch::empty({C, height, width, 3}, torch::kFloat32);
  auto depth = torch::empty({C, height, width}, torch::kFloat32);
  auto alpha = torch::empty({C, height, width}, torch::kFloat32);
  auto t_final = torch::empty({C, height, width}, torch::kFloat32);
  auto n_contrib = torch::empty({C, height, width}, torch::kInt32);
  a.color = color.data_ptr<float>();
  a.depth = depth.data_ptr<float>();
  a.alpha = alpha.data_ptr<float>();
  a.t_final = t_final.data_ptr<float>();
  a.n_contrib = n_contrib.data_ptr<int32_t>();
  const int64_t n_tiles = C * a.TX * a.TY;
  const std::vector<int64_t> order = tile_order(a.offsets, n_tiles);
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int64_t i = 0; i < n_tiles; ++i) {
    if (wide)
      gsd_avx512::fwd_tile(a, order[i]);
    else
      gsd_avx2::fwd_tile(a, order[i]);
  }
  return {color, depth, alpha, t_final, n_contrib};
}

// Backward: gradient w.r.t. packed [C, N, 16] (columns 10-15 stay 0).
torch::Tensor render_bwd(const torch::Tensor& packed, const torch::Tensor& offsets,
                         const torch::Tensor& ids, const torch::Tensor& t_final,
                         const torch::Tensor& n_contrib, const torch::Tensor& g_color,
                         const torch::Tensor& g_depth, const torch::Tensor& g_alpha,
                         int64_t n_cams, int64_t width, int64_t height, std::vector<double> bg,
                         double alpha_max, double alpha_min, double power_min, double t_min,
                         int64_t simd) {
  gsd::RasterArgs a = make_args(packed, offsets, ids, n_cams, width, height, bg, alpha_max,
                                alpha_min, power_min, t_min);
  const bool wide = use_avx512(simd);
  const int64_t C = n_cams;
  for (const torch::Tensor* t : {&t_final, &g_color, &g_depth, &g_alpha}) {
    TORCH_CHECK(t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "backward inputs must be contiguous float32");
  }
  TORCH_CHECK(g_color.numel() == C * height * width * 3, "grad color size mismatch");
  TORCH_CHECK(n_contrib.scalar_type() == torch::kInt32 && n_contrib.is_contiguous(), "n_contrib");
  a.t_final = const_cast<float*>(t_final.data_ptr<float>());
  a.n_contrib = const_cast<int32_t*>(n_contrib.data_ptr<int32_t>());
  a.g_color = g_color.data_ptr<float>();
  a.g_depth = g_depth.data_ptr<float>();
  a.g_alpha = g_alpha.data_ptr<float>();
  const int nt = num_threads();
  std::vector<int64_t> gshape{nt};
  for (int64_t d : packed.sizes()) gshape.push_back(d);
  auto gbuf = torch::zeros(gshape, torch::kFloat32);
  float* gb = gbuf.data_ptr<float>();
  const int64_t per_thread = packed.numel();
  const int64_t n_tiles = C * a.TX * a.TY;
  const std::vector<int64_t> order = tile_order(a.offsets, n_tiles);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt)
  for (int64_t i = 0; i < n_tiles; ++i) {
    float* mine = gb + omp_get_thread_num() * per_thread;
    if (wide)
      gsd_avx512::bwd_tile(a, order[i], mine);
    else
      gsd_avx2::bwd_tile(a, order[i], mine);
  }
  return nt == 1 ? gbuf[0] : gbuf.sum(0);
}


namespace {

constexpr float kShC0 = 0.28209479177387814f;
constexpr float kShC1 = 0.4886025119029199f;
constexpr float kShC2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f,
                            -1.0925484305920792f, 0.5462742152960396f};
constexpr float kShC3[7] = {-0.5900435899266435f, 2.890611442640554f, -0.4570457994644658f,
                            0.3731763325901154f, -0.4570457994644658f, 1.445305721320277f,
                            -0.5900435899266435f};

// Real SH basis of a unit direction (the 3DGS convention), degree 0..3.
inline void sh_basis(float x, float y, float z, int degree, float* b) {
  b[0] = kShC0;
  if (degree < 1) return;
  b[1] = -kShC1 * y;
  b[2] = kShC1 * z;
  b[3] = -kShC1 * x;
  if (degree < 2) return;
  const float xx = x * x, yy = y * y, zz = z * z;
  b[4] = kShC2[0] * x * y;
  b[5] = kShC2[1] * y * z;
  b[6] = kShC2[2] * (2.0f * zz - xx - yy);
  b[7] = kShC2[3] * x * z;
  b[8] = kShC2[4] * (xx - yy);
  if (degree < 3) return;
  b[9] = kShC3[0] * y * (3.0f * xx - yy);
  b[10] = kShC3[1] * x * y * z;
  b[11] = kShC3[2] * y * (4.0f * zz - xx - yy);
  b[12] = kShC3[3] * z * (2.0f * zz - 3.0f * xx - 3.0f * yy);
  b[13] = kShC3[4] * x * (4.0f * zz - xx - yy);
  b[14] = kShC3[5] * z * (xx - yy);
  b[15] = kShC3[6] * x * (xx - 3.0f * yy);
}

void check_f32(const torch::Tensor& t, const char* name, std::vector<int64_t> shape) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous(),
              name, " must be a contiguous float32 CPU tensor");
  TORCH_CHECK(t.dim() == (int64_t)shape.size(), name, " has shape ", t.sizes());
  for (size_t i = 0; i < shape.size(); ++i)
    TORCH_CHECK(shape[i] < 0 || t.size(i) == shape[i], name, " has shape ", t.sizes());
}

}  // namespace

namespace {

// Per-Gaussian quantities shared by every camera.
struct GaussPre {
  float q[4];   // normalised quaternion (w, x, y, z)
  float qn;     // its norm before normalising
  float Rg[9];  // rotation, row-major
  float s[3];   // scales
  float M[9];   // Rg diag(s)
  float s_max;  // largest scale
  float opac, r2;
};

inline void gauss_pre(const float* q, const float* ls, float logit, float alpha_min, float cut2,
                      GaussPre* g) {
  g->qn = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
  const float w = q[0] / g->qn, x = q[1] / g->qn, y = q[2] / g->qn, z = q[3] / g->qn;
  g->q[0] = w;
  g->q[1] = x;
  g->q[2] = y;
  g->q[3] = z;
  const float R[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                      2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                      2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)};
  for (int k = 0; k < 3; ++k) g->s[k] = std::exp(ls[k]);
  g->s_max = std::max(g->s[0], std::max(g->s[1], g->s[2]));
  for (int i = 0; i < 9; ++i) {
    g->Rg[i] = R[i];
    g->M[i] = R[i] * g->s[i % 3];
  }
  g->opac = 1.0f / (1.0f + std::exp(-logit));
  g->r2 = std::min(2.0f * std::log(g->opac / alpha_min), cut2);
}

struct ProjOpts {
  float W, H, eps, near_m, far_m;
  bool clamp_jacobian;
};

// Screen-space geometry of one Gaussian in one camera, with the intermediates the backward
// needs. Returns false when culled (the same rules as project() in project.py).
struct Geom {
  float p[3], inv_z, u, v, mx, my;
  bool u_free, v_free;
  float B[9], a0[3], a1[3], sxx, sxy, syy, det, ca, cb, cc, rx, ry;
};

inline bool project_geom(const GaussPre& g, const float* mn, const float* V, const float* K,
                         const ProjOpts& o, Geom* e) {
  if (!(g.r2 > 0.0f)) return false;
  for (int i = 0; i < 3; ++i)
    e->p[i] = V[4 * i] * mn[0] + V[4 * i + 1] * mn[1] + V[4 * i + 2] * mn[2] + V[4 * i + 3];
  const float pz = e->p[2];
  if (!(pz > o.near_m && pz < o.far_m)) return false;
  const float fx = K[0], fy = K[4], cx = K[2], cy = K[5];
  e->inv_z = 1.0f / pz;
  const float u0 = e->p[0] * e->inv_z, v0 = e->p[1] * e->inv_z;
  e->mx = fx * u0 + cx;
  e->my = fy * v0 + cy;
  e->u = u0;
  e->v = v0;
  e->u_free = e->v_free = true;
  if (o.clamp_jacobian) {
    const float tx = 0.5f * o.W / fx, ty = 0.5f * o.H / fy;
    const float ulo = -(cx / fx + 0.3f * tx), uhi = (o.W - cx) / fx + 0.3f * tx;
    const float vlo = -(cy / fy + 0.3f * ty), vhi = (o.H - cy) / fy + 0.3f * ty;
    e->u = std::min(std::max(u0, ulo), uhi);
    e->v = std::min(std::max(v0, vlo), vhi);
    e->u_free = u0 >= ulo && u0 <= uhi;
    e->v_free = v0 >= vlo && v0 <= vhi;
  }
  // Early frustum cull with a bound on the support half-extent (rx = sqrt(r2 sxx)): every
  // row of B = R_cam M has norm <= max scale, so |a0| <= fx / z * s_max * (1 + |u|).
  {
    const float ax = fx * e->inv_z * g.s_max * (1.0f + std::fabs(e->u));
    const float ay = fy * e->inv_z * g.s_max * (1.0f + std::fabs(e->v));
    const float bx = std::sqrt(g.r2 * (ax * ax + o.eps)) * 1.01f + 0.01f;
    const float by = std::sqrt(g.r2 * (ay * ay + o.eps)) * 1.01f + 0.01f;
    if (!(e->mx + bx > 0.0f && e->mx - bx < o.W && e->my + by > 0.0f && e->my - by < o.H))
      return false;
  }
  for (int k = 0; k < 3; ++k) {
    for (int i = 0; i < 3; ++i)
      e->B[3 * i + k] = V[4 * i] * g.M[k] + V[4 * i + 1] * g.M[3 + k] + V[4 * i + 2] * g.M[6 + k];
    e->a0[k] = fx * e->inv_z * (e->B[k] - e->u * e->B[6 + k]);
    e->a1[k] = fy * e->inv_z * (e->B[3 + k] - e->v * e->B[6 + k]);
  }
  e->sxx = e->a0[0] * e->a0[0] + e->a0[1] * e->a0[1] + e->a0[2] * e->a0[2] + o.eps;
  e->sxy = e->a0[0] * e->a1[0] + e->a0[1] * e->a1[1] + e->a0[2] * e->a1[2];
  e->syy = e->a1[0] * e->a1[0] + e->a1[1] * e->a1[1] + e->a1[2] * e->a1[2] + o.eps;
  e->det = e->sxx * e->syy - e->sxy * e->sxy;
  if (!(e->det > 1e-12f)) return false;
  e->rx = std::sqrt(std::max(g.r2 * e->sxx, 0.0f)) * 1.001f + 1e-3f;
  e->ry = std::sqrt(std::max(g.r2 * e->syy, 0.0f)) * 1.001f + 1e-3f;
  if (!(e->mx + e->rx > 0.0f && e->mx - e->rx < o.W && e->my + e->ry > 0.0f &&
        e->my - e->ry < o.H))
    return false;
  const float inv_det = 1.0f / e->det;
  e->ca = e->syy * inv_det;
  e->cb = -e->sxy * inv_det;
  e->cc = e->sxx * inv_det;
  return true;
}

// The 16 packed floats of a visible splat (colours given, or from SH up to `degree`).
inline void fill_splat(const GaussPre& g, const Geom& e, const float* mn, const float* campos,
                       const float* shn, int degree, const float* given_rgb, float* o) {
  o[0] = e.mx;
  o[1] = e.my;
  o[2] = e.ca;
  o[3] = e.cb;
  o[4] = e.cc;
  o[5] = g.opac;
  if (given_rgb != nullptr) {
    for (int ch = 0; ch < 3; ++ch) o[6 + ch] = given_rgb[ch];
  } else {
    float basis[16];
    if (degree > 0) {
      const float d[3] = {mn[0] - campos[0], mn[1] - campos[1], mn[2] - campos[2]};
      const float dn = std::max(std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-12f);
      sh_basis(d[0] / dn, d[1] / dn, d[2] / dn, degree, basis);
    } else {
      basis[0] = kShC0;
    }
    const int n_coeffs = (degree + 1) * (degree + 1);
    for (int ch = 0; ch < 3; ++ch) {
      float acc = 0.0f;
      for (int k = 0; k < n_coeffs; ++k) acc += basis[k] * shn[3 * k + ch];
      o[6 + ch] = std::max(acc + 0.5f, 0.0f);
    }
  }
  o[9] = e.p[2];
  o[10] = e.rx;
  o[11] = e.ry;
  o[12] = g.r2;
  o[13] = o[14] = o[15] = 0.0f;
}

}  // namespace

// Projection of the visible splats only: [packed [V, 16], cam_rows int64 [C + 1], flat int32
// [V]] with camera c's splats in rows cam_rows[c]..cam_rows[c+1], in Gaussian order, and
// flat = c * N + n per row (no [C, N] arrays to fill and scan). With `with_color` false the
// colour columns stay 0 (the autograd path fills them from torch SH).
std::vector<torch::Tensor> project_compact(
    const torch::Tensor& means, const torch::Tensor& log_scales, const torch::Tensor& quats,
    const torch::Tensor& opacity_logits, const torch::Tensor& sh, const torch::Tensor& viewmats,
    const torch::Tensor& Ks, int64_t width, int64_t height, double near_m, double far_m,
    double eps2d, double alpha_min, double sigma_cutoff, bool clamp_jacobian, int64_t degree,
    bool with_color) {
  const int64_t N = means.size(0), C = viewmats.size(0);
  check_f32(means, "means", {N, 3});
  check_f32(log_scales, "log_scales", {N, 3});
  check_f32(quats, "quats", {N, 4});
  check_f32(opacity_logits, "opacity_logits", {N});
  check_f32(sh, "sh", {N, -1, 3});
  check_f32(viewmats, "viewmats", {C, 4, 4});
  check_f32(Ks, "Ks", {C, 3, 3});
  TORCH_CHECK(degree >= 0 && degree <= 3 && sh.size(1) >= (degree + 1) * (degree + 1),
              "bad SH degree");
  const float* mp = means.data_ptr<float>();
  const float* lp = log_scales.data_ptr<float>();
  const float* qp = quats.data_ptr<float>();
  const float* op = opacity_logits.data_ptr<float>();
  const float* shp = sh.data_ptr<float>();
  const float* vp = viewmats.data_ptr<float>();
  const float* kp = Ks.data_ptr<float>();
  const int64_t S = sh.size(1);
  const ProjOpts opts{(float)width, (float)height, (float)eps2d, (float)near_m, (float)far_m,
                      clamp_jacobian};
  const float cut2 = (float)(sigma_cutoff * sigma_cutoff);
  std::vector<float> campos(3 * C);
  for (int64_t c = 0; c < C; ++c) {
    const float* V = vp + 16 * c;
    for (int i = 0; i < 3; ++i)
      campos[3 * c + i] = -(V[0 * 4 + i] * V[3] + V[1 * 4 + i] * V[7] + V[2 * 4 + i] * V[11]);
  }
  constexpr int64_t kChunk = 2048;
  const int64_t n_chunks = (N + kChunk - 1) / kChunk;
  std::vector<std::vector<float>> bufs(n_chunks * C);
  std::vector<std::vector<int32_t>> flats(n_chunks * C);
  const float zero_rgb[3] = {0.0f, 0.0f, 0.0f};
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int64_t ch = 0; ch < n_chunks; ++ch) {
    for (int64_t n = ch * kChunk; n < std::min(N, (ch + 1) * kChunk); ++n) {
      GaussPre g;
      gauss_pre(qp + 4 * n, lp + 3 * n, op[n], (float)alpha_min, cut2, &g);
      const float* mn = mp + 3 * n;
      for (int64_t c = 0; c < C; ++c) {
        Geom e;
        if (!project_geom(g, mn, vp + 16 * c, kp + 9 * c, opts, &e)) continue;
        std::vector<float>& b = bufs[ch * C + c];
        if (b.empty()) b.reserve(kChunk * gsd::kStride / 4);
        b.resize(b.size() + gsd::kStride);
        fill_splat(g, e, mn, campos.data() + 3 * c, shp + n * S * 3, (int)degree,
                   with_color ? nullptr : zero_rgb, b.data() + b.size() - gsd::kStride);
        flats[ch * C + c].push_back((int32_t)(c * N + n));
      }
    }
  }
  auto cam_rows = torch::empty({C + 1}, torch::kInt64);
  int64_t* rows = cam_rows.data_ptr<int64_t>();
  std::vector<int64_t> start(n_chunks * C);
  rows[0] = 0;
  for (int64_t c = 0; c < C; ++c) {
    int64_t at = rows[c];
    for (int64_t ch = 0; ch < n_chunks; ++ch) {
      start[ch * C + c] = at;
      at += (int64_t)bufs[ch * C + c].size() / gsd::kStride;
    }
    rows[c + 1] = at;
  }
  TORCH_CHECK(C * N < (int64_t)INT32_MAX, "too many splats for int32 ids");
  auto packed = torch::empty({rows[C], gsd::kStride}, torch::kFloat32);
  auto flat = torch::empty({rows[C]}, torch::kInt32);
  float* out = packed.data_ptr<float>();
  int32_t* fl = flat.data_ptr<int32_t>();
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int64_t i = 0; i < n_chunks * C; ++i) {
    if (bufs[i].empty()) continue;
    std::memcpy(out + start[i] * gsd::kStride, bufs[i].data(), bufs[i].size() * 4);
    std::memcpy(fl + start[i], flats[i].data(), flats[i].size() * 4);
  }
  return {packed, cam_rows, flat};
}

// Backward of the geometric projection: from grad_packed [V, 16] of the rows that
// project_compact returned (flat = c * N + n per row; the colour columns are handled by the
// caller) to [g_means [N,3], g_log_scales [N,3], g_quats [N,4], g_opacity_logits [N]].
std::vector<torch::Tensor> project_bwd(const torch::Tensor& means, const torch::Tensor& log_scales,
                                       const torch::Tensor& quats,
                                       const torch::Tensor& opacity_logits,
                                       const torch::Tensor& viewmats, const torch::Tensor& Ks,
                                       const torch::Tensor& flat,
                                       const torch::Tensor& grad_packed, int64_t width,
                                       int64_t height, double near_m, double far_m,
                                       double eps2d, double alpha_min, double sigma_cutoff,
                                       bool clamp_jacobian) {
  const int64_t N = means.size(0), C = viewmats.size(0);
  check_f32(means, "means", {N, 3});
  check_f32(log_scales, "log_scales", {N, 3});
  check_f32(quats, "quats", {N, 4});
  check_f32(opacity_logits, "opacity_logits", {N});
  check_f32(viewmats, "viewmats", {C, 4, 4});
  check_f32(Ks, "Ks", {C, 3, 3});
  const int64_t V = flat.numel();
  TORCH_CHECK(flat.scalar_type() == torch::kInt32 && flat.is_contiguous(), "flat must be int32");
  check_f32(grad_packed, "grad_packed", {V, gsd::kStride});
  // Rows of each Gaussian (CSR by n), so the loop below owns one Gaussian per iteration.
  const int32_t* fl = flat.data_ptr<int32_t>();
  std::vector<int64_t> first(N + 1, 0);
  for (int64_t r = 0; r < V; ++r) {
    TORCH_CHECK(fl[r] >= 0 && fl[r] < C * N, "flat index out of range");
    ++first[fl[r] % N + 1];
  }
  for (int64_t n = 0; n < N; ++n) first[n + 1] += first[n];
  std::vector<int64_t> rows_of(V);
  {
    std::vector<int64_t> cursor(first.begin(), first.end() - 1);
    for (int64_t r = 0; r < V; ++r) rows_of[cursor[fl[r] % N]++] = r;
  }
  auto g_means = torch::zeros({N, 3}, torch::kFloat32);
  auto g_ls = torch::zeros({N, 3}, torch::kFloat32);
  auto g_q = torch::zeros({N, 4}, torch::kFloat32);
  auto g_logit = torch::zeros({N}, torch::kFloat32);
  const float* mp = means.data_ptr<float>();
  const float* lp = log_scales.data_ptr<float>();
  const float* qp = quats.data_ptr<float>();
  const float* op = opacity_logits.data_ptr<float>();
  const float* vp = viewmats.data_ptr<float>();
  const float* kp = Ks.data_ptr<float>();
  const float* gp = grad_packed.data_ptr<float>();
  float* gm = g_means.data_ptr<float>();
  float* gl = g_ls.data_ptr<float>();
  float* gq = g_q.data_ptr<float>();
  float* go = g_logit.data_ptr<float>();
  const ProjOpts opts{(float)width, (float)height, (float)eps2d, (float)near_m, (float)far_m,
                      clamp_jacobian};
  const float cut2 = (float)(sigma_cutoff * sigma_cutoff);
#pragma omp parallel for schedule(dynamic, 512) num_threads(num_threads())
  for (int64_t n = 0; n < N; ++n) {
    if (first[n] == first[n + 1]) continue;
    GaussPre g;
    gauss_pre(qp + 4 * n, lp + 3 * n, op[n], (float)alpha_min, cut2, &g);
    const float* mn = mp + 3 * n;
    float gM[9] = {0}, gmean[3] = {0, 0, 0}, gop = 0.0f;
    bool any = false;
    for (int64_t i = first[n]; i < first[n + 1]; ++i) {
      const int64_t row = rows_of[i];
      const int64_t c = fl[row] / N;
      const int64_t idx = row * gsd::kStride;
      const float* V = vp + 16 * c;
      const float* K = kp + 9 * c;
      Geom e;
      if (!project_geom(g, mn, V, K, opts, &e)) continue;
      any = true;
      const float* gr = gp + idx;
      const float fx = K[0], fy = K[4];
      gop += gr[5];
      // conic (a, b, c) = (syy, -sxy, sxx) / det
      const float inv_det = 1.0f / e.det;
      const float gd = -(gr[2] * e.ca + gr[3] * e.cb + gr[4] * e.cc) * inv_det;
      const float g_sxx = gr[4] * inv_det + gd * e.syy;
      const float g_syy = gr[2] * inv_det + gd * e.sxx;
      const float g_sxy = -gr[3] * inv_det - 2.0f * gd * e.sxy;
      float ga0[3], ga1[3];
      for (int k = 0; k < 3; ++k) {
        ga0[k] = 2.0f * g_sxx * e.a0[k] + g_sxy * e.a1[k];
        ga1[k] = 2.0f * g_syy * e.a1[k] + g_sxy * e.a0[k];
      }
      // a0 = fx inv_z (B0 - u B2), a1 = fy inv_z (B1 - v B2)
      float gB[9], g_u = 0.0f, g_v = 0.0f, g_invz = 0.0f;
      for (int k = 0; k < 3; ++k) {
        gB[k] = fx * e.inv_z * ga0[k];
        gB[3 + k] = fy * e.inv_z * ga1[k];
        gB[6 + k] = -(fx * e.inv_z * e.u * ga0[k] + fy * e.inv_z * e.v * ga1[k]);
        g_u -= fx * e.inv_z * ga0[k] * e.B[6 + k];
        g_v -= fy * e.inv_z * ga1[k] * e.B[6 + k];
        g_invz += fx * ga0[k] * (e.B[k] - e.u * e.B[6 + k]) +
                  fy * ga1[k] * (e.B[3 + k] - e.v * e.B[6 + k]);
      }
      float g_u0 = fx * gr[0] + (e.u_free ? g_u : 0.0f);
      float g_v0 = fy * gr[1] + (e.v_free ? g_v : 0.0f);
      // u0 = x inv_z, v0 = y inv_z, inv_z = 1 / z; z is also the depth output.
      g_invz += g_u0 * e.p[0] + g_v0 * e.p[1];
      const float gp3[3] = {g_u0 * e.inv_z, g_v0 * e.inv_z,
                            gr[9] - g_invz * e.inv_z * e.inv_z};
      for (int j = 0; j < 3; ++j) {
        gmean[j] += V[j] * gp3[0] + V[4 + j] * gp3[1] + V[8 + j] * gp3[2];
        for (int k = 0; k < 3; ++k)
          gM[3 * j + k] += V[j] * gB[k] + V[4 + j] * gB[3 + k] + V[8 + j] * gB[6 + k];
      }
    }
    if (!any) continue;
    for (int j = 0; j < 3; ++j) gm[3 * n + j] = gmean[j];
    go[n] = gop * g.opac * (1.0f - g.opac);
    // M = Rg diag(s): g_Rg = g_M diag(s), g_s_k = sum_i g_M[i][k] Rg[i][k].
    float gR[9];
    for (int k = 0; k < 3; ++k) {
      float gs = 0.0f;
      for (int i = 0; i < 3; ++i) {
        gR[3 * i + k] = gM[3 * i + k] * g.s[k];
        gs += gM[3 * i + k] * g.Rg[3 * i + k];
      }
      gl[3 * n + k] = gs * g.s[k];
    }
    const float w = g.q[0], x = g.q[1], y = g.q[2], z = g.q[3];
    const float gw = 2.0f * (-z * gR[1] + y * gR[2] + z * gR[3] - x * gR[5] - y * gR[6] +
                             x * gR[7]);
    const float gx = 2.0f * (y * gR[1] + z * gR[2] + y * gR[3] - 2.0f * x * gR[4] - w * gR[5] +
                             z * gR[6] + w * gR[7] - 2.0f * x * gR[8]);
    const float gy = 2.0f * (-2.0f * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + z * gR[5] -
                             w * gR[6] + z * gR[7] - 2.0f * y * gR[8]);
    const float gz = 2.0f * (-2.0f * z * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] -
                             2.0f * z * gR[4] + y * gR[5] + x * gR[6] + y * gR[7]);
    // q_hat = q / |q|: g_q = (g_hat - q_hat (q_hat . g_hat)) / |q|
    const float dot = w * gw + x * gx + y * gy + z * gz;
    gq[4 * n + 0] = (gw - w * dot) / g.qn;
    gq[4 * n + 1] = (gx - x * dot) / g.qn;
    gq[4 * n + 2] = (gy - y * dot) / g.qn;
    gq[4 * n + 3] = (gz - z * dot) / g.qn;
  }
  return {g_means, g_ls, g_q, g_logit};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("bin_splats", &bin_splats, "tile lists, front to back");
  m.def("render_fwd", &render_fwd, "forward compositing");
  m.def("render_bwd", &render_bwd, "backward compositing");
  m.def("project_bwd", &project_bwd, "backward of the geometric projection");
  m.def("project_compact", &project_compact, "forward-only projection of visible splats");
  m.def("has_avx2", &cpu_has_avx2, "CPU has AVX2 and FMA");
  m.def("has_avx512", &cpu_has_avx512, "CPU has AVX-512 F/DQ/BW/VL");
}
