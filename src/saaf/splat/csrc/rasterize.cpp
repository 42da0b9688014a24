// CPU tile rasterizer for 3D Gaussian splatting: binning, front-to-back compositing and its backward.
//
// Inputs are the projected Gaussians (means2d, conics, per-camera opacities and colours); the projection
// itself runs in PyTorch so that autograd differentiates it. The rules match gsplat 1.5
// (RasterizeToPixels3DGSFwd.cu): pixel centres at +0.5, alpha = min(0.999, o * exp(-sigma)), skip
// alpha < 1/255 and sigma < 0, stop a pixel (exclusively) when T would reach 1e-4.
//
// Each 16x16 tile keeps its pixels in flat arrays and every per-Gaussian step is a loop over the 256
// pixels with selects instead of branches, which GCC auto-vectorises at -O3 with the baseline ISA (no
// -march=native: the build is cached and may be reused on another machine).
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <vector>

namespace {

constexpr int TS = 16;
constexpr int TP = TS * TS;
constexpr float ALPHA_THRESHOLD = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.999f;
constexpr float T_STOP = 1e-4f;

// exp(x) for x <= 0, written by hand because glibc's vectorised expf is only declared under
// -ffast-math; Cephes' polynomial, within ~2 ulp of expf on [-87, 0].
inline float exp_nonpos(float x) {
  x = std::max(x, -87.0f);
  // Round to nearest by the 1.5 * 2^23 trick: std::floor does not vectorise on baseline SSE2.
  const float k = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  const float r = (x - k * 0.693359375f) + k * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const float y = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(float));
  return y * scale;
}

// Gaussians of one camera grouped by tile, each group sorted front to back (by depth).
void bin_camera(const float* m2d, const int32_t* radii, const float* depth, int64_t N, int tw, int th,
                int64_t base, int64_t* offsets, std::vector<int32_t>& ids) {
  std::vector<int32_t> order;
  order.reserve(N);
  for (int64_t g = 0; g < N; ++g)
    if (radii[2 * g] > 0 && radii[2 * g + 1] > 0) order.push_back(static_cast<int32_t>(g));
  std::stable_sort(order.begin(), order.end(), [&](int32_t a, int32_t b) { return depth[a] < depth[b]; });
  const int T = tw * th;
  std::vector<int32_t> rect(order.size() * 4);
  std::vector<int64_t> count(T + 1, 0);
  for (size_t i = 0; i < order.size(); ++i) {
    const int32_t g = order[i];
    const float mx = m2d[2 * g] / TS, my = m2d[2 * g + 1] / TS;
    const float rx = static_cast<float>(radii[2 * g]) / TS, ry = static_cast<float>(radii[2 * g + 1]) / TS;
    const int x0 = std::min(std::max(0, static_cast<int>(std::floor(mx - rx))), tw);
    const int y0 = std::min(std::max(0, static_cast<int>(std::floor(my - ry))), th);
    const int x1 = std::min(std::max(0, static_cast<int>(std::ceil(mx + rx))), tw);
    const int y1 = std::min(std::max(0, static_cast<int>(std::ceil(my + ry))), th);
    rect[4 * i] = x0, rect[4 * i + 1] = y0, rect[4 * i + 2] = x1, rect[4 * i + 3] = y1;
    for (int y = y0; y < y1; ++y)
      for (int x = x0; x < x1; ++x) ++count[y * tw + x + 1];
  }
  for (int t = 0; t < T; ++t) count[t + 1] += count[t];
  const size_t start = ids.size();
  ids.resize(start + count[T]);
  std::vector<int64_t> cursor(count.begin(), count.end() - 1);
  for (size_t i = 0; i < order.size(); ++i)
    for (int y = rect[4 * i + 1]; y < rect[4 * i + 3]; ++y)
      for (int x = rect[4 * i]; x < rect[4 * i + 2]; ++x) ids[start + cursor[y * tw + x]++] = order[i];
  for (int t = 0; t <= T; ++t) offsets[t] = base + count[t];
}

// Rows [r0, r1) of tile row ty that can hold pixel centres within the Gaussian's y radius: its alpha is
// below 1/255 outside its opacity-aware box, so skipping the other rows changes nothing.
inline void row_range(float my, int32_t ry, int ty, int& r0, int& r1) {
  const float r = static_cast<float>(ry);
  r0 = std::max(0, static_cast<int>(std::floor(my - r - 0.5f)) - ty * TS);
  r1 = std::min(TS, static_cast<int>(std::ceil(my + r - 0.5f)) - ty * TS + 1);
}

struct TilePixels {
  alignas(64) float px[TP];
  alignas(64) float py[TP];
  alignas(64) float inside[TP];
  TilePixels(int tx, int ty, int W, int H) {
    for (int p = 0; p < TP; ++p) {
      const int x = tx * TS + p % TS, y = ty * TS + p / TS;
      px[p] = x + 0.5f;
      py[p] = y + 0.5f;
      inside[p] = (x < W && y < H) ? 1.0f : 0.0f;
    }
  }
};

// Built twice (AVX2+FMA and baseline) and picked at load time by the CPU's features: as fast as
// -march=native on current machines, but the cached library still runs on any x86-64.
#if defined(__x86_64__) && defined(__GNUC__)
#define SAAF_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define SAAF_CLONES
#endif

// One compositing weight w = alpha * T of a (pixel, Gaussian) pair; pixels are indices into the H x W image.
struct Weight {
  int32_t pixel;
  int32_t gaussian;
  float w;
};

// ``record`` (may be null) receives every non-zero weight: the render is sum_i w_i c_i + T bg with weights
// that depend on the geometry only, so a frozen splat's render is linear in its colours.
SAAF_CLONES void forward_tile(int tx, int ty, int W, int H, int D, const int32_t* ids, int64_t begin, int64_t end,
                  const float* m2d, const float* con, const float* col, const float* opa, const int32_t* radii,
                  const float* bg, float* out, float* out_a, int32_t* ncon,
                  std::vector<Weight>* record = nullptr) {
  const TilePixels tp(tx, ty, W, H);
  alignas(64) float T[TP], w[TP], done[TP], nc[TP];
  std::vector<float> acc(static_cast<size_t>(D) * TP, 0.0f);
  int32_t ndone = 0;
  for (int p = 0; p < TP; ++p) {
    T[p] = 1.0f, done[p] = 1.0f - tp.inside[p], nc[p] = 0.0f;
    ndone += tp.inside[p] == 0.0f ? 1 : 0;
  }
  for (int64_t k = begin; k < end; ++k) {
    const int32_t g = ids[k];
    const float mx = m2d[2 * g], my = m2d[2 * g + 1];
    const float a = con[3 * g], b = con[3 * g + 1], c = con[3 * g + 2], o = opa[g];
    const float kk = static_cast<float>(k - begin + 1);
    int r0, r1;
    row_range(my, radii[2 * g + 1], ty, r0, r1);
    if (r0 >= r1) continue;
    const int p0 = r0 * TS, p1 = r1 * TS;
    int32_t nstop = 0;
    // Masks are 0/1 floats and every update is arithmetic or a max: GCC's if-conversion gives up on
    // this loop when it holds several selects, and then nothing vectorises.
#pragma GCC ivdep
    for (int p = p0; p < p1; ++p) {
      const float dx = tp.px[p] - mx, dy = tp.py[p] - my;
      const float s = 0.5f * (a * dx * dx + c * dy * dy) + b * dx * dy;
      const float al = std::min(ALPHA_MAX, o * exp_nonpos(std::min(-s, 0.0f)));
      const float cand = (done[p] == 0.0f ? 1.0f : 0.0f) * (s >= 0.0f ? 1.0f : 0.0f) *
                         (al >= ALPHA_THRESHOLD ? 1.0f : 0.0f);
      const float nT = T[p] * (1.0f - al);
      const float stop = nT <= T_STOP ? cand : 0.0f;
      const float use = cand - stop;
      w[p] = use * al * T[p];
      T[p] = use != 0.0f ? nT : T[p];
      done[p] += stop;
      nc[p] = std::max(nc[p], use * kk);
      nstop += stop != 0.0f ? 1 : 0;
    }
    ndone += nstop;
    if (record != nullptr)
      for (int p = p0; p < p1; ++p)
        if (w[p] != 0.0f)
          record->push_back({(ty * TS + p / TS) * W + (tx * TS + p % TS), g, w[p]});
    const float* cg = col + static_cast<int64_t>(g) * D;
    for (int d = 0; d < D; ++d) {
      const float cd = cg[d];
      float* ad = acc.data() + static_cast<size_t>(d) * TP;
#pragma GCC ivdep
      for (int p = p0; p < p1; ++p) ad[p] += w[p] * cd;
    }
    if (ndone == TP) break;
  }
  for (int p = 0; p < TP; ++p) {
    if (tp.inside[p] == 0.0f) continue;
    const int64_t pix = static_cast<int64_t>(ty * TS + p / TS) * W + (tx * TS + p % TS);
    for (int d = 0; d < D; ++d) out[pix * D + d] = acc[static_cast<size_t>(d) * TP + p] + T[p] * bg[d];
    out_a[pix] = 1.0f - T[p];
    ncon[pix] = static_cast<int32_t>(nc[p]);
  }
}

SAAF_CLONES void backward_tile(int tx, int ty, int W, int H, int D, const int32_t* ids, int64_t begin, const float* m2d,
                   const float* con, const float* col, const float* opa, const int32_t* radii,
                   const float* out, const float* out_a,
                   const int32_t* ncon, const float* g_out, const float* g_alpha, float* v_m2d,
                   float* v_m2d_abs, float* v_con, float* v_col, float* v_opa) {
  const TilePixels tp(tx, ty, W, H);
  alignas(64) float T[TP], Tfin[TP], gA[TP], w[TP], inv[TP], dal[TP], usef[TP], ex[TP], ncf[TP];
  std::vector<float> G(static_cast<size_t>(D) * TP, 0.0f), rem(static_cast<size_t>(D) * TP, 0.0f);
  int32_t maxn = 0;
  for (int p = 0; p < TP; ++p) {
    T[p] = 1.0f, Tfin[p] = 1.0f, gA[p] = 0.0f, ncf[p] = 0.0f;
    if (tp.inside[p] == 0.0f) continue;
    const int64_t pix = static_cast<int64_t>(ty * TS + p / TS) * W + (tx * TS + p % TS);
    ncf[p] = static_cast<float>(ncon[pix]);
    maxn = std::max(maxn, ncon[pix]);
    Tfin[p] = 1.0f - out_a[pix];
    gA[p] = g_alpha[pix];
    for (int d = 0; d < D; ++d) {
      G[static_cast<size_t>(d) * TP + p] = g_out[pix * D + d];
      rem[static_cast<size_t>(d) * TP + p] = out[pix * D + d];
    }
  }
  for (int32_t k = 0; k < maxn; ++k) {
    const int32_t g = ids[begin + k];
    const float mx = m2d[2 * g], my = m2d[2 * g + 1];
    const float a = con[3 * g], b = con[3 * g + 1], c = con[3 * g + 2], o = opa[g];
    const float kf = static_cast<float>(k);
    int r0, r1;
    row_range(my, radii[2 * g + 1], ty, r0, r1);
    if (r0 >= r1) continue;
    const int p0 = r0 * TS, p1 = r1 * TS;
#pragma GCC ivdep
    for (int p = p0; p < p1; ++p) {
      const float dx = tp.px[p] - mx, dy = tp.py[p] - my;
      const float s = 0.5f * (a * dx * dx + c * dy * dy) + b * dx * dy;
      ex[p] = exp_nonpos(std::min(-s, 0.0f));
      const float al = std::min(ALPHA_MAX, o * ex[p]);
      // 0/1 float masks, as in the forward pass, keep this loop vectorisable.
      const float use = (kf < ncf[p] ? 1.0f : 0.0f) * (s >= 0.0f ? 1.0f : 0.0f) *
                        (al >= ALPHA_THRESHOLD ? 1.0f : 0.0f);
      usef[p] = use;
      w[p] = use * al * T[p];
      inv[p] = 1.0f / (1.0f - al);
      // d(alpha_out)/d(alpha_j) = T_final / (1 - alpha_j)
      dal[p] = use * gA[p] * Tfin[p] * inv[p];
    }
    const float* cg = col + static_cast<int64_t>(g) * D;
    float* vc = v_col + static_cast<int64_t>(g) * D;
    for (int d = 0; d < D; ++d) {
      const float cd = cg[d];
      const float* Gd = G.data() + static_cast<size_t>(d) * TP;
      float* rd = rem.data() + static_cast<size_t>(d) * TP;
      float gc = 0.0f;
      // An OpenMP simd reduction may reassociate the sum; without it GCC keeps float sums scalar.
#pragma omp simd reduction(+ : gc)
      for (int p = p0; p < p1; ++p) {
        // rd becomes S_j: what lies behind Gaussian j (later Gaussians plus the background)
        rd[p] -= w[p] * cd;
        gc += Gd[p] * w[p];
        dal[p] += usef[p] * Gd[p] * (T[p] * cd - rd[p] * inv[p]);
      }
      vc[d] += gc;
    }
    float gmx = 0, gmy = 0, gax = 0, gay = 0, ga = 0, gb = 0, gcc = 0, go = 0;
#pragma omp simd reduction(+ : gmx, gmy, gax, gay, ga, gb, gcc, go)
    for (int p = p0; p < p1; ++p) {
      const float dx = tp.px[p] - mx, dy = tp.py[p] - my;
      const float e = ex[p];
      const float alr = o * e;
      // Clamped alphas do not depend on the Gaussian's parameters.
      const float d_al = alr > ALPHA_MAX ? 0.0f : dal[p];
      const float ds = -d_al * alr;
      const float vmx = -ds * (a * dx + b * dy), vmy = -ds * (b * dx + c * dy);
      go += d_al * e;
      gmx += vmx, gmy += vmy;
      gax += std::fabs(vmx), gay += std::fabs(vmy);
      ga += 0.5f * ds * dx * dx, gb += ds * dx * dy, gcc += 0.5f * ds * dy * dy;
      const float al = std::min(ALPHA_MAX, alr);
      T[p] = usef[p] != 0.0f ? T[p] * (1.0f - al) : T[p];
    }
    v_m2d[2 * g] += gmx, v_m2d[2 * g + 1] += gmy;
    v_m2d_abs[2 * g] += gax, v_m2d_abs[2 * g + 1] += gay;
    v_con[3 * g] += ga, v_con[3 * g + 1] += gb, v_con[3 * g + 2] += gcc;
    v_opa[g] += go;
  }
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics, const torch::Tensor& colors,
                  const torch::Tensor& opacities) {
  TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2, "means2d must be [C,N,2]");
  TORCH_CHECK(conics.dim() == 3 && conics.size(2) == 3, "conics must be [C,N,3]");
  TORCH_CHECK(colors.dim() == 3, "colors must be [C,N,D]");
  TORCH_CHECK(opacities.dim() == 2, "opacities must be [C,N]");
  for (const auto* t : {&means2d, &conics, &colors, &opacities})
    TORCH_CHECK(t->scalar_type() == torch::kFloat32 && t->is_contiguous() && t->device().is_cpu(),
                "inputs must be contiguous float32 CPU tensors");
}

}  // namespace

// Returns render [C,H,W,D], alpha [C,H,W,1], n_contrib [C,H,W] int32, tile offsets [C,T+1] int64 into
// the flat Gaussian ids [M] int32 (front to back within each tile).
std::vector<torch::Tensor> forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                   torch::Tensor opacities, torch::Tensor backgrounds, torch::Tensor radii,
                                   torch::Tensor depths, int64_t width, int64_t height) {
  check_inputs(means2d, conics, colors, opacities);
  const int64_t C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int tw = (W + TS - 1) / TS, th = (H + TS - 1) / TS, T = tw * th;
  radii = radii.to(torch::kInt32).contiguous();
  depths = depths.to(torch::kFloat32).contiguous();
  auto offsets = torch::empty({C, T + 1}, torch::kInt64);
  std::vector<int32_t> ids;
  for (int64_t ci = 0; ci < C; ++ci)
    bin_camera(means2d.data_ptr<float>() + ci * N * 2, radii.data_ptr<int32_t>() + ci * N * 2,
               depths.data_ptr<float>() + ci * N, N, tw, th, static_cast<int64_t>(ids.size()),
               offsets.data_ptr<int64_t>() + ci * (T + 1), ids);
  auto flat = torch::from_blob(ids.data(), {static_cast<int64_t>(ids.size())}, torch::kInt32).clone();
  auto bg = backgrounds.numel() ? backgrounds.to(torch::kFloat32).contiguous() : torch::zeros({C, D});
  auto out = torch::empty({C, H, W, D}, torch::kFloat32);
  auto out_a = torch::empty({C, H, W, 1}, torch::kFloat32);
  auto ncon = torch::empty({C, H, W}, torch::kInt32);
  const int64_t* off = offsets.data_ptr<int64_t>();
  const int32_t* fid = flat.data_ptr<int32_t>();
  at::parallel_for(0, C * T, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t job = lo; job < hi; ++job) {
      const int64_t ci = job / T, t = job % T;
      forward_tile(static_cast<int>(t % tw), static_cast<int>(t / tw), W, H, static_cast<int>(D), fid,
                   off[ci * (T + 1) + t], off[ci * (T + 1) + t + 1], means2d.data_ptr<float>() + ci * N * 2,
                   conics.data_ptr<float>() + ci * N * 3, colors.data_ptr<float>() + ci * N * D,
                   opacities.data_ptr<float>() + ci * N, radii.data_ptr<int32_t>() + ci * N * 2,
                   bg.data_ptr<float>() + ci * D,
                   out.data_ptr<float>() + ci * H * W * D, out_a.data_ptr<float>() + ci * H * W,
                   ncon.data_ptr<int32_t>() + ci * H * W);
    }
  });
  return {out, out_a, ncon, offsets, flat};
}

// The compositing weights of one camera at the pixels ``pixels`` [P] int64 (y * W + x), as a sparse matrix
// [P, N] in CSR form and its transpose [N, P]: (crow [P+1], cols [M], vals [M], tcrow [N+1], trows [M],
// tvals [M]), int64 indices, columns ascending within a row (rows within a column). render[pixels[r]] =
// sum over row r of vals * colour[cols] (+ T bg). Same binning, order and stopping rules as forward(),
// whose forward_tile it shares; counting sorts (two passes over the M weights) build both layouts.
std::vector<torch::Tensor> weights(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                   torch::Tensor radii, torch::Tensor depths, int64_t width, int64_t height,
                                   torch::Tensor pixels) {
  auto colors = torch::empty({means2d.size(0), means2d.size(1), 0}, torch::kFloat32);
  check_inputs(means2d, conics, colors, opacities);
  TORCH_CHECK(means2d.size(0) == 1, "weights() takes one camera");
  const int64_t N = means2d.size(1);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  TORCH_CHECK(static_cast<int64_t>(W) * H < (int64_t{1} << 31), "image too large for int32 pixel ids");
  const int tw = (W + TS - 1) / TS, th = (H + TS - 1) / TS, T = tw * th;
  radii = radii.to(torch::kInt32).contiguous();
  depths = depths.to(torch::kFloat32).contiguous();
  pixels = pixels.to(torch::kInt64).contiguous();
  const int64_t P = pixels.numel();
  std::vector<int32_t> row_of(static_cast<size_t>(W) * H, -1);
  for (int64_t r = 0; r < P; ++r) {
    const int64_t q = pixels.data_ptr<int64_t>()[r];
    TORCH_CHECK(q >= 0 && q < static_cast<int64_t>(W) * H, "pixel index out of the image");
    row_of[q] = static_cast<int32_t>(r);
  }
  std::vector<int64_t> offsets(T + 1);
  std::vector<int32_t> ids;
  bin_camera(means2d.data_ptr<float>(), radii.data_ptr<int32_t>(), depths.data_ptr<float>(), N, tw, th, 0,
             offsets.data(), ids);
  std::vector<std::vector<Weight>> per_tile(T);
  std::vector<float> out_a(static_cast<size_t>(W) * H);
  std::vector<int32_t> ncon(static_cast<size_t>(W) * H);
  const float bg = 0.0f;
  at::parallel_for(0, T, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t)
      forward_tile(static_cast<int>(t % tw), static_cast<int>(t / tw), W, H, 0, ids.data(), offsets[t],
                   offsets[t + 1], means2d.data_ptr<float>(), conics.data_ptr<float>(), nullptr,
                   opacities.data_ptr<float>(), radii.data_ptr<int32_t>(), &bg, nullptr, out_a.data(),
                   ncon.data(), &per_tile[t]);
  });
  // Three counting-sort passes: entries by row (in tile order within a row), then by column visiting rows
  // in order (rows ascending within each column), then by row again visiting columns in order (columns
  // ascending within each row), which is what a CSR layout wants of both.
  auto tcrow = torch::zeros({N + 1}, torch::kInt64);
  int64_t* tc = tcrow.data_ptr<int64_t>();
  int64_t M = 0;
  for (const auto& v : per_tile)
    for (const auto& e : v)
      if (row_of[e.pixel] >= 0) ++tc[e.gaussian + 1], ++M;
  for (int64_t g = 0; g < N; ++g) tc[g + 1] += tc[g];
  auto crow = torch::zeros({P + 1}, torch::kInt64);
  int64_t* rc = crow.data_ptr<int64_t>();
  for (const auto& v : per_tile)
    for (const auto& e : v)
      if (row_of[e.pixel] >= 0) ++rc[row_of[e.pixel] + 1];
  for (int64_t r = 0; r < P; ++r) rc[r + 1] += rc[r];
  std::vector<int32_t> by_row_g(M);
  std::vector<float> by_row_w(M);
  {
    std::vector<int64_t> cur(rc, rc + P);
    for (const auto& v : per_tile)
      for (const auto& e : v) {
        const int32_t r = row_of[e.pixel];
        if (r < 0) continue;
        by_row_g[cur[r]] = e.gaussian, by_row_w[cur[r]++] = e.w;
      }
  }
  auto trows = torch::empty({M}, torch::kInt64);
  auto tvals = torch::empty({M}, torch::kFloat32);
  {
    std::vector<int64_t> cur(tc, tc + N);
    for (int64_t r = 0; r < P; ++r)
      for (int64_t k = rc[r]; k < rc[r + 1]; ++k) {
        const int64_t at = cur[by_row_g[k]]++;
        trows.data_ptr<int64_t>()[at] = r, tvals.data_ptr<float>()[at] = by_row_w[k];
      }
  }
  auto cols = torch::empty({M}, torch::kInt64);
  auto vals = torch::empty({M}, torch::kFloat32);
  {
    std::vector<int64_t> cur(rc, rc + P);
    for (int64_t g = 0; g < N; ++g)
      for (int64_t k = tc[g]; k < tc[g + 1]; ++k) {
        const int64_t r = trows.data_ptr<int64_t>()[k];
        const int64_t at = cur[r]++;
        cols.data_ptr<int64_t>()[at] = g, vals.data_ptr<float>()[at] = tvals.data_ptr<float>()[k];
      }
  }
  return {crow, cols, vals, tcrow, trows, tvals};
}

// Gradients w.r.t. means2d [C,N,2], |means2d| per pixel summed [C,N,2] (absgrad), conics [C,N,3],
// colors [C,N,D] and opacities [C,N]. Each worker accumulates into its own buffers (no atomics).
std::vector<torch::Tensor> backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                    torch::Tensor opacities, torch::Tensor radii, torch::Tensor out,
                                    torch::Tensor out_a,
                                    torch::Tensor ncon, torch::Tensor offsets, torch::Tensor flat,
                                    torch::Tensor g_out, torch::Tensor g_alpha, int64_t width, int64_t height) {
  check_inputs(means2d, conics, colors, opacities);
  const int64_t C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int tw = (W + TS - 1) / TS, th = (H + TS - 1) / TS, T = tw * th;
  g_out = g_out.to(torch::kFloat32).contiguous();
  g_alpha = g_alpha.to(torch::kFloat32).contiguous();
  radii = radii.to(torch::kInt32).contiguous();
  const int64_t per = N * (2 + 2 + 3 + D + 1);
  const int nthreads = at::get_num_threads();
  auto buf = torch::zeros({nthreads, C, per}, torch::kFloat32);
  const int64_t* off = offsets.data_ptr<int64_t>();
  const int32_t* fid = flat.data_ptr<int32_t>();
  at::parallel_for(0, C * T, 1, [&](int64_t lo, int64_t hi) {
    float* mine = buf.data_ptr<float>() + static_cast<int64_t>(at::get_thread_num()) * C * per;
    for (int64_t job = lo; job < hi; ++job) {
      const int64_t ci = job / T, t = job % T;
      float* base = mine + ci * per;
      backward_tile(static_cast<int>(t % tw), static_cast<int>(t / tw), W, H, static_cast<int>(D), fid,
                    off[ci * (T + 1) + t], means2d.data_ptr<float>() + ci * N * 2,
                    conics.data_ptr<float>() + ci * N * 3, colors.data_ptr<float>() + ci * N * D,
                    opacities.data_ptr<float>() + ci * N, radii.data_ptr<int32_t>() + ci * N * 2,
                    out.data_ptr<float>() + ci * H * W * D,
                    out_a.data_ptr<float>() + ci * H * W, ncon.data_ptr<int32_t>() + ci * H * W,
                    g_out.data_ptr<float>() + ci * H * W * D, g_alpha.data_ptr<float>() + ci * H * W, base,
                    base + 2 * N, base + 4 * N, base + 7 * N, base + (7 + D) * N);
    }
  });
  auto sum = buf.sum(0);  // [C, per]
  auto v_m2d = sum.narrow(1, 0, 2 * N).reshape({C, N, 2});
  auto v_abs = sum.narrow(1, 2 * N, 2 * N).reshape({C, N, 2});
  auto v_con = sum.narrow(1, 4 * N, 3 * N).reshape({C, N, 3});
  auto v_col = sum.narrow(1, 7 * N, D * N).reshape({C, N, D});
  auto v_opa = sum.narrow(1, (7 + D) * N, N).reshape({C, N});
  return {v_m2d, v_abs, v_con, v_col, v_opa};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "tile rasterizer forward (CPU)");
  m.def("backward", &backward, "tile rasterizer backward (CPU)");
  m.def("weights", &weights, "per-pixel compositing weights of one camera (CPU)");
}
