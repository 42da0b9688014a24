// CPU tile rasterizer for 3D Gaussian splatting: binning, front-to-back compositing and its backward; at the
// end of the file the EWA projection (torch_ref.project's arithmetic) and a training step's SSIM, each with
// its hand-written backward (the tests hold both to the PyTorch versions under autograd).
//
// The compositor's inputs are the projected Gaussians (means2d, conics, per-camera opacities and colours).
// The rules match gsplat 1.5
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

// The projected Gaussians of C cameras ([C,N,...] float32 tensors, checked) and their images' tile grid:
// what the compositor's forward, backward and weights read. ``camera(ci)`` is one camera's slice.
struct Splats {
  const float *m2d, *con, *col, *opa;
  const int32_t* radii;
  int64_t C, N, D;
  int W, H, tw, th, T;
  torch::Tensor radii_i32;  // owns the int32 copy that ``radii`` points into
  Splats(const torch::Tensor& means2d, const torch::Tensor& conics, const torch::Tensor& colors,
         const torch::Tensor& opacities, const torch::Tensor& radii_in, int64_t width, int64_t height) {
    check_inputs(means2d, conics, colors, opacities);
    C = means2d.size(0), N = means2d.size(1), D = colors.size(2);
    W = static_cast<int>(width), H = static_cast<int>(height);
    tw = (W + TS - 1) / TS, th = (H + TS - 1) / TS, T = tw * th;
    radii_i32 = radii_in.to(torch::kInt32).contiguous();
    m2d = means2d.data_ptr<float>(), con = conics.data_ptr<float>(), col = colors.data_ptr<float>();
    opa = opacities.data_ptr<float>(), radii = radii_i32.data_ptr<int32_t>();
  }
  Splats camera(int64_t ci) const {
    Splats s = *this;
    s.m2d += ci * N * 2, s.con += ci * N * 3, s.col += ci * N * D, s.opa += ci * N, s.radii += ci * N * 2;
    s.C = 1;
    return s;
  }
};

// One compositing weight w = alpha * T of a (pixel, Gaussian) pair; pixels are indices into the H x W image.
struct Weight {
  int32_t pixel;
  int32_t gaussian;
  float w;
};

// ``record`` (may be null) receives every non-zero weight: the render is sum_i w_i c_i + T bg with weights
// that depend on the geometry only, so a frozen splat's render is linear in its colours.
SAAF_CLONES void forward_tile(int tx, int ty, const Splats& sp, const int32_t* ids, int64_t begin, int64_t end,
                              const float* bg, float* out, float* out_a, int32_t* ncon,
                              std::vector<Weight>* record = nullptr) {
  const TilePixels tp(tx, ty, sp.W, sp.H);
  alignas(64) float T[TP], w[TP], done[TP], nc[TP];
  std::vector<float> acc(static_cast<size_t>(sp.D) * TP, 0.0f);
  int32_t ndone = 0;
  for (int p = 0; p < TP; ++p) {
    T[p] = 1.0f, done[p] = 1.0f - tp.inside[p], nc[p] = 0.0f;
    ndone += tp.inside[p] == 0.0f ? 1 : 0;
  }
  for (int64_t k = begin; k < end; ++k) {
    const int32_t g = ids[k];
    const float mx = sp.m2d[2 * g], my = sp.m2d[2 * g + 1];
    const float a = sp.con[3 * g], b = sp.con[3 * g + 1], c = sp.con[3 * g + 2], o = sp.opa[g];
    const float kk = static_cast<float>(k - begin + 1);
    int r0, r1;
    row_range(my, sp.radii[2 * g + 1], ty, r0, r1);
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
          record->push_back({(ty * TS + p / TS) * sp.W + (tx * TS + p % TS), g, w[p]});
    const float* cg = sp.col + static_cast<int64_t>(g) * sp.D;
    for (int d = 0; d < sp.D; ++d) {
      const float cd = cg[d];
      float* ad = acc.data() + static_cast<size_t>(d) * TP;
#pragma GCC ivdep
      for (int p = p0; p < p1; ++p) ad[p] += w[p] * cd;
    }
    if (ndone == TP) break;
  }
  for (int p = 0; p < TP; ++p) {
    if (tp.inside[p] == 0.0f) continue;
    const int64_t pix = static_cast<int64_t>(ty * TS + p / TS) * sp.W + (tx * TS + p % TS);
    for (int d = 0; d < sp.D; ++d) out[pix * sp.D + d] = acc[static_cast<size_t>(d) * TP + p] + T[p] * bg[d];
    out_a[pix] = 1.0f - T[p];
    ncon[pix] = static_cast<int32_t>(nc[p]);
  }
}

// ``rows`` holds one row of 8 + D gradients for each of the tile's Gaussians [begin, end), all written here.
SAAF_CLONES void backward_tile(int tx, int ty, const Splats& sp, const int32_t* ids, int64_t begin, int64_t end,
                               const float* out, const float* out_a, const int32_t* ncon, const float* g_out,
                               const float* g_alpha, float* rows) {
  const TilePixels tp(tx, ty, sp.W, sp.H);
  alignas(64) float T[TP], Tfin[TP], gA[TP], w[TP], inv[TP], dal[TP], usef[TP], ex[TP], ncf[TP];
  std::vector<float> G(static_cast<size_t>(sp.D) * TP, 0.0f), rem(static_cast<size_t>(sp.D) * TP, 0.0f);
  int32_t maxn = 0;
  for (int p = 0; p < TP; ++p) {
    T[p] = 1.0f, Tfin[p] = 1.0f, gA[p] = 0.0f, ncf[p] = 0.0f;
    if (tp.inside[p] == 0.0f) continue;
    const int64_t pix = static_cast<int64_t>(ty * TS + p / TS) * sp.W + (tx * TS + p % TS);
    ncf[p] = static_cast<float>(ncon[pix]);
    maxn = std::max(maxn, ncon[pix]);
    Tfin[p] = 1.0f - out_a[pix];
    gA[p] = g_alpha[pix];
    for (int d = 0; d < sp.D; ++d) {
      G[static_cast<size_t>(d) * TP + p] = g_out[pix * sp.D + d];
      rem[static_cast<size_t>(d) * TP + p] = out[pix * sp.D + d];
    }
  }
  const int64_t E = 8 + sp.D;
  // Rows of Gaussians no pixel reaches (behind every pixel's last contributor, or outside the rows) stay 0.
  std::fill(rows, rows + (end - begin) * E, 0.0f);
  for (int32_t k = 0; k < maxn; ++k) {
    const int32_t g = ids[begin + k];
    const float mx = sp.m2d[2 * g], my = sp.m2d[2 * g + 1];
    const float a = sp.con[3 * g], b = sp.con[3 * g + 1], c = sp.con[3 * g + 2], o = sp.opa[g];
    const float kf = static_cast<float>(k);
    int r0, r1;
    row_range(my, sp.radii[2 * g + 1], ty, r0, r1);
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
    const float* cg = sp.col + static_cast<int64_t>(g) * sp.D;
    float* row = rows + k * E;  // this (tile, Gaussian) pair's gradients, see backward()
    for (int d = 0; d < sp.D; ++d) {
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
      row[7 + d] = gc;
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
    row[0] = gmx, row[1] = gmy, row[2] = gax, row[3] = gay, row[4] = ga, row[5] = gb, row[6] = gcc;
    row[7 + sp.D] = go;
  }
}

}  // namespace

// Returns render [C,H,W,D], alpha [C,H,W,1], n_contrib [C,H,W] int32, tile offsets [C,T+1] int64 into
// the flat Gaussian ids [M] int32 (front to back within each tile).
std::vector<torch::Tensor> forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                   torch::Tensor opacities, torch::Tensor backgrounds, torch::Tensor radii,
                                   torch::Tensor depths, int64_t width, int64_t height) {
  const Splats sp(means2d, conics, colors, opacities, radii, width, height);
  const int64_t C = sp.C, N = sp.N, D = sp.D, T = sp.T;
  const int W = sp.W, H = sp.H;
  depths = depths.to(torch::kFloat32).contiguous();
  auto offsets = torch::empty({C, T + 1}, torch::kInt64);
  std::vector<int32_t> ids;
  for (int64_t ci = 0; ci < C; ++ci)
    bin_camera(sp.m2d + ci * N * 2, sp.radii + ci * N * 2, depths.data_ptr<float>() + ci * N, N, sp.tw, sp.th,
               static_cast<int64_t>(ids.size()), offsets.data_ptr<int64_t>() + ci * (T + 1), ids);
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
      forward_tile(static_cast<int>(t % sp.tw), static_cast<int>(t / sp.tw), sp.camera(ci), fid,
                   off[ci * (T + 1) + t], off[ci * (T + 1) + t + 1], bg.data_ptr<float>() + ci * D,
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
  const Splats sp(means2d, conics, colors, opacities, radii, width, height);
  TORCH_CHECK(sp.C == 1, "weights() takes one camera");
  const int64_t N = sp.N;
  const int W = sp.W, H = sp.H, T = sp.T;
  TORCH_CHECK(static_cast<int64_t>(W) * H < (int64_t{1} << 31), "image too large for int32 pixel ids");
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
  bin_camera(sp.m2d, sp.radii, depths.data_ptr<float>(), N, sp.tw, sp.th, 0, offsets.data(), ids);
  std::vector<std::vector<Weight>> per_tile(T);
  std::vector<float> out_a(static_cast<size_t>(W) * H);
  std::vector<int32_t> ncon(static_cast<size_t>(W) * H);
  const float bg = 0.0f;
  at::parallel_for(0, T, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t)
      forward_tile(static_cast<int>(t % sp.tw), static_cast<int>(t / sp.tw), sp, ids.data(), offsets[t],
                   offsets[t + 1], &bg, nullptr, out_a.data(), ncon.data(), &per_tile[t]);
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
// colors [C,N,D] and opacities [C,N].
//
// Each (tile, Gaussian) pair of the flat ids writes its own row of gradients and the rows are summed per
// Gaussian afterwards, in tile order: the one-thread order whatever the thread count, so a fit is bitwise
// the same with any number of threads (per-thread buffers summed at the end made it depend on the count).
std::vector<torch::Tensor> backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                    torch::Tensor opacities, torch::Tensor radii, torch::Tensor out,
                                    torch::Tensor out_a,
                                    torch::Tensor ncon, torch::Tensor offsets, torch::Tensor flat,
                                    torch::Tensor g_out, torch::Tensor g_alpha, int64_t width, int64_t height) {
  const Splats sp(means2d, conics, colors, opacities, radii, width, height);
  const int64_t C = sp.C, N = sp.N, D = sp.D, T = sp.T;
  const int W = sp.W, H = sp.H;
  g_out = g_out.to(torch::kFloat32).contiguous();
  g_alpha = g_alpha.to(torch::kFloat32).contiguous();
  const int64_t E = 2 + 2 + 3 + D + 1;  // a row: means2d, |means2d| (absgrad), conics, colours, opacity
  auto pairs = torch::empty({flat.numel(), E}, torch::kFloat32);  // every row written by its tile
  const int64_t* off = offsets.data_ptr<int64_t>();
  const int32_t* fid = flat.data_ptr<int32_t>();
  float* rows = pairs.data_ptr<float>();
  at::parallel_for(0, C * T, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t job = lo; job < hi; ++job) {
      const int64_t ci = job / T, t = job % T, begin = off[ci * (T + 1) + t];
      backward_tile(static_cast<int>(t % sp.tw), static_cast<int>(t / sp.tw), sp.camera(ci), fid, begin,
                    off[ci * (T + 1) + t + 1], out.data_ptr<float>() + ci * H * W * D,
                    out_a.data_ptr<float>() + ci * H * W,
                    ncon.data_ptr<int32_t>() + ci * H * W, g_out.data_ptr<float>() + ci * H * W * D,
                    g_alpha.data_ptr<float>() + ci * H * W, rows + begin * E);
    }
  });
  auto grads = torch::zeros({C, N, E}, torch::kFloat32);
  float* gp = grads.data_ptr<float>();
  for (int64_t ci = 0; ci < C; ++ci)
    for (int64_t j = off[ci * (T + 1)]; j < off[ci * (T + 1) + T]; ++j) {
      float* dst = gp + (ci * N + fid[j]) * E;
      const float* src = rows + j * E;
      for (int64_t e = 0; e < E; ++e) dst[e] += src[e];
    }
  auto part = [&](int64_t at, int64_t n) { return grads.narrow(2, at, n).contiguous(); };
  return {part(0, 2), part(2, 2), part(4, 3), part(7, D), part(7 + D, 1).reshape({C, N})};
}

// ---------------------------------------------------------------------------------------------------------
// EWA projection (torch_ref.project's arithmetic, in float32) and its backward, written out by hand: as
// torch ops it was ~60 small [C,N,3,3] kernels per step (bmm on 3x3 matrices, stacks, autograd nodes),
// which cost more than the compositor at 20k Gaussians; gsplat fuses it the same way on CUDA.

namespace {

struct Cam {
  float R[9], t[3], fx, fy, cx, cy, lxp, lxn, lyp, lyn;
  Cam(const float* vm, const float* K, int W, int H) {
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) R[3 * i + j] = vm[4 * i + j];
      t[i] = vm[4 * i + 3];
    }
    fx = K[0], fy = K[4], cx = K[2], cy = K[5];
    const float tfx = 0.5f * W / fx, tfy = 0.5f * H / fy;
    lxp = (W - cx) / fx + 0.3f * tfx, lxn = cx / fx + 0.3f * tfx;
    lyp = (H - cy) / fy + 0.3f * tfy, lyn = cy / fy + 0.3f * tfy;
  }
};

// Normalised quaternion (wxyz) -> rotation matrix, row-major.
inline void rotmat(const float* qr, float* q, float* R, float& inv_norm) {
  const float n = std::sqrt(qr[0] * qr[0] + qr[1] * qr[1] + qr[2] * qr[2] + qr[3] * qr[3]);
  inv_norm = 1.0f / std::max(n, 1e-12f);
  for (int i = 0; i < 4; ++i) q[i] = qr[i] * inv_norm;
  const float w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// World covariance M M^T with M = R diag(s) (symmetric, full 3x3).
inline void world_cov(const float* R, const float* s, float* M, float* S) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * s[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      S[3 * i + j] = M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1] + M[3 * i + 2] * M[3 * j + 2];
}

// Everything of one (camera, Gaussian) pair that the forward and backward passes share.
struct Proj {
  float pc[3], tz, txc, tyc, J00, J02, J11, J12, Sc[9], Tm[6], a, b, c, det;
  bool in_depth, clamp_x, clamp_y;
};

inline void project_one(const Cam& k, const float* p, const float* S, float near, float far, float eps2d,
                        Proj& o) {
  for (int i = 0; i < 3; ++i)
    o.pc[i] = k.R[3 * i] * p[0] + k.R[3 * i + 1] * p[1] + k.R[3 * i + 2] * p[2] + k.t[i];
  o.in_depth = o.pc[2] > near && o.pc[2] < far;
  o.tz = o.in_depth ? o.pc[2] : 1.0f;
  const float ux = o.pc[0] / o.tz, uy = o.pc[1] / o.tz;
  const float cxl = std::min(std::max(ux, -k.lxn), k.lxp), cyl = std::min(std::max(uy, -k.lyn), k.lyp);
  o.clamp_x = !(ux > -k.lxn && ux < k.lxp), o.clamp_y = !(uy > -k.lyn && uy < k.lyp);
  o.txc = o.tz * cxl, o.tyc = o.tz * cyl;
  const float tz2 = o.tz * o.tz;
  o.J00 = k.fx / o.tz, o.J02 = -k.fx * o.txc / tz2, o.J11 = k.fy / o.tz, o.J12 = -k.fy * o.tyc / tz2;
  float RS[9];  // Rv S
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      RS[3 * i + j] = k.R[3 * i] * S[j] + k.R[3 * i + 1] * S[3 + j] + k.R[3 * i + 2] * S[6 + j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      o.Sc[3 * i + j] = RS[3 * i] * k.R[3 * j] + RS[3 * i + 1] * k.R[3 * j + 1] + RS[3 * i + 2] * k.R[3 * j + 2];
  for (int j = 0; j < 3; ++j) {  // Tm = J Sc (2x3)
    o.Tm[j] = o.J00 * o.Sc[j] + o.J02 * o.Sc[6 + j];
    o.Tm[3 + j] = o.J11 * o.Sc[3 + j] + o.J12 * o.Sc[6 + j];
  }
  const float c00 = o.Tm[0] * o.J00 + o.Tm[2] * o.J02;
  const float c01 = o.Tm[1] * o.J11 + o.Tm[2] * o.J12;
  const float c10 = o.Tm[3] * o.J00 + o.Tm[5] * o.J02;
  const float c11 = o.Tm[4] * o.J11 + o.Tm[5] * o.J12;
  o.a = c00 + eps2d, o.b = 0.5f * (c01 + c10), o.c = c11 + eps2d;
  o.det = o.a * o.c - o.b * o.b;
}

void check_projection_inputs(const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
                             const torch::Tensor& viewmats, const torch::Tensor& Ks) {
  for (const auto* t : {&means, &quats, &scales, &viewmats, &Ks})
    TORCH_CHECK(t->scalar_type() == torch::kFloat32 && t->is_contiguous() && t->device().is_cpu(),
                "inputs must be contiguous float32 CPU tensors");
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must be [N,3]");
  TORCH_CHECK(quats.sizes() == torch::IntArrayRef({means.size(0), 4}), "quats must be [N,4]");
  TORCH_CHECK(scales.sizes() == means.sizes(), "scales must be [N,3]");
  TORCH_CHECK(viewmats.dim() == 3 && viewmats.size(1) == 4 && viewmats.size(2) == 4, "viewmats must be [C,4,4]");
  TORCH_CHECK(Ks.dim() == 3 && Ks.size(0) == viewmats.size(0) && Ks.size(1) == 3 && Ks.size(2) == 3,
              "Ks must be [C,3,3]");
}

}  // namespace

// Returns radii [C,N,2] int32 (0 = culled), means2d [C,N,2], depths [C,N], conics [C,N,3].
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor opacities, torch::Tensor viewmats, torch::Tensor Ks,
                                           int64_t width, int64_t height, double near_plane, double far_plane,
                                           double eps2d, double radius_clip) {
  check_projection_inputs(means, quats, scales, viewmats, Ks);
  TORCH_CHECK(opacities.scalar_type() == torch::kFloat32 && opacities.is_contiguous() &&
                  opacities.numel() == means.size(0), "opacities must be [N] float32");
  const int64_t C = viewmats.size(0), N = means.size(0);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  auto radii = torch::empty({C, N, 2}, torch::kInt32);
  auto m2d = torch::empty({C, N, 2}, torch::kFloat32);
  auto depths = torch::empty({C, N}, torch::kFloat32);
  auto conics = torch::empty({C, N, 3}, torch::kFloat32);
  std::vector<Cam> cams;
  for (int64_t ci = 0; ci < C; ++ci)
    cams.emplace_back(viewmats.data_ptr<float>() + 16 * ci, Ks.data_ptr<float>() + 9 * ci, W, H);
  const float near = static_cast<float>(near_plane), far = static_cast<float>(far_plane);
  const float e2d = static_cast<float>(eps2d), rclip = static_cast<float>(radius_clip);
  const float* P = means.data_ptr<float>();
  const float* Q = quats.data_ptr<float>();
  const float* Sd = scales.data_ptr<float>();
  const float* O = opacities.data_ptr<float>();
  float *conp = conics.data_ptr<float>(), *m2p = m2d.data_ptr<float>(), *dep = depths.data_ptr<float>();
  int32_t* rad = radii.data_ptr<int32_t>();
  at::parallel_for(0, N, 1024, [&](int64_t lo, int64_t hi) {
    for (int64_t n = lo; n < hi; ++n) {
      float q[4], R[9], M[9], S[9], inv;
      rotmat(Q + 4 * n, q, R, inv);
      world_cov(R, Sd + 3 * n, M, S);
      const float op = O[n];
      const float extend = std::min(
          std::sqrt(2.0f * std::log(std::max(op, ALPHA_THRESHOLD) / ALPHA_THRESHOLD)), 3.33f);
      for (int64_t ci = 0; ci < C; ++ci) {
        const Cam& k = cams[ci];
        Proj o;
        project_one(k, P + 3 * n, S, near, far, e2d, o);
        const float ds = o.det > 0 ? o.det : 1.0f;
        const int64_t cn = ci * N + n;
        float* con = conp + 3 * cn;
        con[0] = o.c / ds, con[1] = -o.b / ds, con[2] = o.a / ds;
        float* mm = m2p + 2 * cn;
        mm[0] = k.fx * o.pc[0] / o.tz + k.cx, mm[1] = k.fy * o.pc[1] / o.tz + k.cy;
        dep[cn] = o.pc[2];
        const float rx = std::ceil(extend * std::sqrt(std::max(o.a, 0.0f)));
        const float ry = std::ceil(extend * std::sqrt(std::max(o.c, 0.0f)));
        bool valid = o.in_depth && o.det > 0 && op >= ALPHA_THRESHOLD && (rx > rclip || ry > rclip);
        valid = valid && mm[0] + rx > 0 && mm[0] - rx < W && mm[1] + ry > 0 && mm[1] - ry < H;
        int32_t* rr = rad + 2 * cn;
        rr[0] = valid ? static_cast<int32_t>(rx) : 0, rr[1] = valid ? static_cast<int32_t>(ry) : 0;
      }
    }
  });
  return {radii, m2d, depths, conics};
}

// Gradients of the projection w.r.t. means [N,3], quats [N,4] (raw, through the normalisation) and scales
// [N,3] (activated), given those of means2d [C,N,2], depths [C,N] and conics [C,N,3]. The forward pass is
// recomputed per pair; each Gaussian's cameras are summed in one thread (no atomics).
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor viewmats, torch::Tensor Ks, int64_t width,
                                            int64_t height, double near_plane, double far_plane, double eps2d,
                                            torch::Tensor v_m2d, torch::Tensor v_depths, torch::Tensor v_conics) {
  check_projection_inputs(means, quats, scales, viewmats, Ks);
  const int64_t C = viewmats.size(0), N = means.size(0);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  v_m2d = v_m2d.to(torch::kFloat32).contiguous();
  v_depths = v_depths.to(torch::kFloat32).contiguous();
  v_conics = v_conics.to(torch::kFloat32).contiguous();
  TORCH_CHECK(v_m2d.numel() == C * N * 2 && v_depths.numel() == C * N && v_conics.numel() == C * N * 3,
              "gradient shapes do not match [C,N,...]");
  auto v_means = torch::zeros({N, 3}, torch::kFloat32);
  auto v_quats = torch::zeros({N, 4}, torch::kFloat32);
  auto v_scales = torch::zeros({N, 3}, torch::kFloat32);
  std::vector<Cam> cams;
  for (int64_t ci = 0; ci < C; ++ci)
    cams.emplace_back(viewmats.data_ptr<float>() + 16 * ci, Ks.data_ptr<float>() + 9 * ci, W, H);
  const float near = static_cast<float>(near_plane), far = static_cast<float>(far_plane);
  const float e2d = static_cast<float>(eps2d);
  const float* P = means.data_ptr<float>();
  const float* Qr = quats.data_ptr<float>();
  const float* Sd = scales.data_ptr<float>();
  const float* gm = v_m2d.data_ptr<float>();
  const float* gd = v_depths.data_ptr<float>();
  const float* gc = v_conics.data_ptr<float>();
  float *vmp = v_means.data_ptr<float>(), *vqp = v_quats.data_ptr<float>(), *vsp = v_scales.data_ptr<float>();
  at::parallel_for(0, N, 1024, [&](int64_t lo, int64_t hi) {
    for (int64_t n = lo; n < hi; ++n) {
      float q[4], R[9], M[9], S[9], inv;
      rotmat(Qr + 4 * n, q, R, inv);
      const float* s = Sd + 3 * n;
      world_cov(R, s, M, S);
      float vS[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, vp[3] = {0, 0, 0};
      for (int64_t ci = 0; ci < C; ++ci) {
        const int64_t cn = ci * N + n;
        const float v0 = gc[3 * cn], v1 = gc[3 * cn + 1], v2 = gc[3 * cn + 2];
        const float vm0 = gm[2 * cn], vm1 = gm[2 * cn + 1], vdep = gd[cn];
        if (v0 == 0 && v1 == 0 && v2 == 0 && vm0 == 0 && vm1 == 0 && vdep == 0) continue;
        const Cam& k = cams[ci];
        Proj o;
        project_one(k, P + 3 * n, S, near, far, e2d, o);
        // conics -> 2D covariance [[a, b], [b, c]] (b stands for both off-diagonal entries)
        float va, vb, vc;
        if (o.det > 0) {
          const float q0 = o.c / o.det, q1 = -o.b / o.det, q2 = o.a / o.det;
          const float m00 = q0 * v0 + q1 * 0.5f * v1, m01 = q0 * 0.5f * v1 + q1 * v2;
          const float m10 = q1 * v0 + q2 * 0.5f * v1, m11 = q1 * 0.5f * v1 + q2 * v2;
          va = -(m00 * q0 + m01 * q1), vb = -(m00 * q1 + m01 * q2), vc = -(m10 * q1 + m11 * q2);
        } else {  // conics = (c, -b, a) with det_safe = 1
          va = v2, vb = -0.5f * v1, vc = v0;
        }
        // cov2d = J Sc J^T: v_J = 2 vcov J Sc, v_Sc = J^T vcov J (J has entries 00, 02, 11, 12)
        const float vJ00 = 2 * (va * o.Tm[0] + vb * o.Tm[3]), vJ02 = 2 * (va * o.Tm[2] + vb * o.Tm[5]);
        const float vJ11 = 2 * (vb * o.Tm[1] + vc * o.Tm[4]), vJ12 = 2 * (vb * o.Tm[2] + vc * o.Tm[5]);
        const float U[6] = {va * o.J00, vb * o.J11, va * o.J02 + vb * o.J12,
                            vb * o.J00, vc * o.J11, vb * o.J02 + vc * o.J12};  // vcov J (2x3)
        const float Jc0[3] = {o.J00, 0.0f, o.J02}, Jc1[3] = {0.0f, o.J11, o.J12};
        float vSc[9];
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) vSc[3 * i + j] = Jc0[i] * U[j] + Jc1[i] * U[3 + j];
        // Sc = Rv S Rv^T -> v_S += Rv^T vSc Rv
        float A[9];
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j)
            A[3 * i + j] = k.R[i] * vSc[j] + k.R[3 + i] * vSc[3 + j] + k.R[6 + i] * vSc[6 + j];
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j)
            vS[3 * i + j] += A[3 * i] * k.R[j] + A[3 * i + 1] * k.R[3 + j] + A[3 * i + 2] * k.R[6 + j];
        // camera-space centre
        const float tz = o.tz, tz2 = tz * tz, tz3 = tz2 * tz;
        float vx = k.fx / tz * vm0, vy = k.fy / tz * vm1, vz = vdep;
        float vtz = -k.fx * o.pc[0] / tz2 * vm0 - k.fy * o.pc[1] / tz2 * vm1;
        vtz += -k.fx / tz2 * vJ00 + 2 * k.fx * o.txc / tz3 * vJ02 - k.fy / tz2 * vJ11 + 2 * k.fy * o.tyc / tz3 * vJ12;
        const float vtxc = -k.fx / tz2 * vJ02, vtyc = -k.fy / tz2 * vJ12;
        if (o.clamp_x) vtz += o.txc / tz * vtxc; else vx += vtxc;
        if (o.clamp_y) vtz += o.tyc / tz * vtyc; else vy += vtyc;
        if (o.in_depth) vz += vtz;
        for (int j = 0; j < 3; ++j) vp[j] += k.R[j] * vx + k.R[3 + j] * vy + k.R[6 + j] * vz;
      }
      float* vmn = vmp + 3 * n;
      vmn[0] = vp[0], vmn[1] = vp[1], vmn[2] = vp[2];
      // S = M M^T -> v_M = (vS + vS^T) M; M = R diag(s)
      float vM[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          float acc = 0;
          for (int l = 0; l < 3; ++l) acc += (vS[3 * i + l] + vS[3 * l + i]) * M[3 * l + j];
          vM[3 * i + j] = acc;
        }
      float vR[9];
      float* vsc = vsp + 3 * n;
      for (int j = 0; j < 3; ++j) {
        vsc[j] = vM[j] * R[j] + vM[3 + j] * R[3 + j] + vM[6 + j] * R[6 + j];
        for (int i = 0; i < 3; ++i) vR[3 * i + j] = vM[3 * i + j] * s[j];
      }
      const float w = q[0], x = q[1], y = q[2], z = q[3];
      float vq[4];
      vq[0] = 2 * (x * (vR[7] - vR[5]) + y * (vR[2] - vR[6]) + z * (vR[3] - vR[1]));
      vq[1] = 2 * (-2 * x * (vR[4] + vR[8]) + y * (vR[3] + vR[1]) + z * (vR[6] + vR[2]) + w * (vR[7] - vR[5]));
      vq[2] = 2 * (x * (vR[3] + vR[1]) - 2 * y * (vR[0] + vR[8]) + z * (vR[7] + vR[5]) + w * (vR[2] - vR[6]));
      vq[3] = 2 * (x * (vR[6] + vR[2]) + y * (vR[7] + vR[5]) - 2 * z * (vR[0] + vR[4]) + w * (vR[3] - vR[1]));
      const float dot = vq[0] * q[0] + vq[1] * q[1] + vq[2] * q[2] + vq[3] * q[3];
      float* vqo = vqp + 4 * n;
      for (int i = 0; i < 4; ++i) vqo[i] = (vq[i] - dot * q[i]) * inv;
    }
  });
  return {v_means, v_quats, v_scales};
}

// ---------------------------------------------------------------------------------------------------------
// SSIM of one image pair [C,H,W] with a separable Gaussian window and zero padding (the arithmetic of
// fit.ssim_torch, which runs it as grouped convolutions) and its gradient w.r.t. the first image. As torch
// ops it was ~10 ms per 160x120 step, forward and backward (depthwise convolutions are slow on one
// thread); a direct separable blur of the five maps is a few 11-tap loops.

namespace {

// out = G * in (same size, zero padding), G = w (x) w; tmp is a [H, W + 2 pad] scratch row buffer.
SAAF_CLONES void blur(const float* in, float* out, int H, int W, const float* w, int k, std::vector<float>& tmp) {
  const int pad = k / 2, Wp = W + 2 * pad;
  tmp.assign(static_cast<size_t>(H) * W, 0.0f);
  std::vector<float> row(Wp, 0.0f);
  for (int y = 0; y < H; ++y) {  // along x
    std::copy(in + static_cast<int64_t>(y) * W, in + static_cast<int64_t>(y + 1) * W, row.begin() + pad);
    float* t = tmp.data() + static_cast<int64_t>(y) * W;
    for (int j = 0; j < k; ++j) {
      const float wj = w[j];
      const float* r = row.data() + j;
      for (int x = 0; x < W; ++x) t[x] += wj * r[x];
    }
  }
  for (int y = 0; y < H; ++y) {  // along y
    float* o = out + static_cast<int64_t>(y) * W;
    std::fill(o, o + W, 0.0f);
    for (int j = 0; j < k; ++j) {
      const int yy = y + j - pad;
      if (yy < 0 || yy >= H) continue;
      const float wj = w[j];
      const float* t = tmp.data() + static_cast<int64_t>(yy) * W;
      for (int x = 0; x < W; ++x) o[x] += wj * t[x];
    }
  }
}

constexpr float SSIM_C1 = 0.01f * 0.01f, SSIM_C2 = 0.03f * 0.03f;

}  // namespace

// Mean SSIM of a and b ([C,H,W] float32) with window w [k]; returns {ssim (scalar), blurred maps [5,C,H,W]}.
std::vector<torch::Tensor> ssim_forward(torch::Tensor a, torch::Tensor b, torch::Tensor w) {
  TORCH_CHECK(a.dim() == 3 && a.sizes() == b.sizes(), "a and b must be [C,H,W] of one size");
  for (const auto* t : {&a, &b, &w})
    TORCH_CHECK(t->scalar_type() == torch::kFloat32 && t->is_contiguous() && t->device().is_cpu(),
                "inputs must be contiguous float32 CPU tensors");
  const int64_t C = a.size(0);
  const int H = static_cast<int>(a.size(1)), W = static_cast<int>(a.size(2));
  const int64_t P = static_cast<int64_t>(H) * W;
  const int k = static_cast<int>(w.numel());
  auto maps = torch::empty({5, C, H, W}, torch::kFloat32);
  float* mp = maps.data_ptr<float>();
  const float *pa = a.data_ptr<float>(), *pb = b.data_ptr<float>(), *pw = w.data_ptr<float>();
  double total = 0.0;
  std::vector<float> tmp, prod(P);
  for (int64_t c = 0; c < C; ++c) {
    const float *ac = pa + c * P, *bc = pb + c * P;
    float* m[5];
    for (int i = 0; i < 5; ++i) m[i] = mp + (i * C + c) * P;
    blur(ac, m[0], H, W, pw, k, tmp);
    blur(bc, m[1], H, W, pw, k, tmp);
    for (int64_t p = 0; p < P; ++p) prod[p] = ac[p] * ac[p];
    blur(prod.data(), m[2], H, W, pw, k, tmp);
    for (int64_t p = 0; p < P; ++p) prod[p] = bc[p] * bc[p];
    blur(prod.data(), m[3], H, W, pw, k, tmp);
    for (int64_t p = 0; p < P; ++p) prod[p] = ac[p] * bc[p];
    blur(prod.data(), m[4], H, W, pw, k, tmp);
    double sum = 0.0;
    for (int64_t p = 0; p < P; ++p) {
      const float mua = m[0][p], mub = m[1][p];
      const float saa = m[2][p] - mua * mua, sbb = m[3][p] - mub * mub, sab = m[4][p] - mua * mub;
      sum += ((2 * mua * mub + SSIM_C1) * (2 * sab + SSIM_C2)) /
             ((mua * mua + mub * mub + SSIM_C1) * (saa + sbb + SSIM_C2));
    }
    total += sum;
  }
  return {torch::tensor(static_cast<float>(total / static_cast<double>(C * P))), maps};
}

// d(mean SSIM)/da times g (a scalar), from forward's blurred maps.
torch::Tensor ssim_backward(torch::Tensor a, torch::Tensor b, torch::Tensor w, torch::Tensor maps, double g) {
  const int64_t C = a.size(0);
  const int H = static_cast<int>(a.size(1)), W = static_cast<int>(a.size(2));
  const int64_t P = static_cast<int64_t>(H) * W;
  const int k = static_cast<int>(w.numel());
  auto grad = torch::empty_like(a);
  const float *pa = a.data_ptr<float>(), *pb = b.data_ptr<float>(), *pw = w.data_ptr<float>();
  const float* mp = maps.data_ptr<float>();
  const float scale = static_cast<float>(g / static_cast<double>(C * P));
  std::vector<float> tmp, gmu(P), gaa(P), gab(P), bmu(P), baa(P), bab(P);
  for (int64_t c = 0; c < C; ++c) {
    const float* m[5];
    for (int i = 0; i < 5; ++i) m[i] = mp + (i * C + c) * P;
    for (int64_t p = 0; p < P; ++p) {
      const float mua = m[0][p], mub = m[1][p];
      const float saa = m[2][p] - mua * mua, sbb = m[3][p] - mub * mub, sab = m[4][p] - mua * mub;
      const float A1 = 2 * mua * mub + SSIM_C1, A2 = 2 * sab + SSIM_C2;
      const float B1 = mua * mua + mub * mub + SSIM_C1, B2 = saa + sbb + SSIM_C2;
      const float inv = 1.0f / (B1 * B2), val = A1 * A2 * inv;
      // through mu_a (with s_aa and s_ab depending on it), e_aa and e_ab
      gmu[p] = scale * ((2 * mub * A2 - 2 * mub * A1) * inv - val * (2 * mua / B1 - 2 * mua / B2));
      gaa[p] = scale * (-val / B2);
      gab[p] = scale * (2 * A1 * inv);
    }
    // the adjoint of a zero-padded blur with a symmetric window is the same blur
    blur(gmu.data(), bmu.data(), H, W, pw, k, tmp);
    blur(gaa.data(), baa.data(), H, W, pw, k, tmp);
    blur(gab.data(), bab.data(), H, W, pw, k, tmp);
    const float *ac = pa + c * P, *bc = pb + c * P;
    float* gc = grad.data_ptr<float>() + c * P;
    for (int64_t p = 0; p < P; ++p) gc[p] = bmu[p] + 2 * ac[p] * baa[p] + bc[p] * bab[p];
  }
  return grad;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "tile rasterizer forward (CPU)");
  m.def("backward", &backward, "tile rasterizer backward (CPU)");
  m.def("project_forward", &project_forward, "EWA projection of 3D Gaussians (CPU)");
  m.def("project_backward", &project_backward, "backward of project_forward (CPU)");
  m.def("ssim_forward", &ssim_forward, "mean SSIM of two [C,H,W] images (CPU)");
  m.def("ssim_backward", &ssim_backward, "gradient of ssim_forward w.r.t. its first image (CPU)");
  m.def("weights", &weights, "per-pixel compositing weights of one camera (CPU)");
}
