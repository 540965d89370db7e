// The mapping loss of losses.py (mapping_loss_torch is its twin; tests hold the two equal) in one
// pass with its gradient: L1 + SSIM colour term and the masked depth term, (1 - P)-weighted.
//
// The SSIM window is the separable 11-tap Gaussian (sigma 1.5) with replicate borders, as the
// twin's banded matrices By, Bx: blur(X) = By X Bx^T. Its adjoint By^T Y Bx equals the plain
// kernel on the interior [5, n - 5) too (the kernel is symmetric and only the first and last
// index collect clamped taps), so both directions run the kernel there and a per-index tap
// table on the five indices at each border.
//
// Gradient of S = A1 A2 / (B1 B2), A1 = 2 mu_a mu_b + C1, A2 = 2 cov + C2,
// B1 = mu_a^2 + mu_b^2 + C1, B2 = var_a + var_b + C2 (var_a = E[aa] - mu_a^2, cov = E[ab] - mu_a mu_b):
//   dS/dmu_a = S (2 mu_b / A1 - 2 mu_b / A2 - 2 mu_a / B1 + 2 mu_a / B2),
//   dS/dE[aa] = -S / B2,   dS/dE[ab] = 2 S / A2,
// and dL/da = blur^T(G dS/dmu_a) + 2 a blur^T(G dS/dE[aa]) + b blur^T(G dS/dE[ab]).
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int TAPS = 11;
constexpr int HALF = TAPS / 2;
constexpr double SIGMA = 1.5;
constexpr double C1 = 0.01 * 0.01;
constexpr double C2 = 0.03 * 0.03;

// One direction of the 1D blur (or its adjoint) over n samples.
template <typename scalar_t>
struct Band {
  int lo = 0, hi = 0;                   // outputs in [lo, hi) use the plain kernel
  scalar_t g[TAPS];                     // the normalised window
  std::vector<int> idx;                 // [n][TAPS] input index per tap (border outputs)
  std::vector<scalar_t> w;              // [n][TAPS] weight per tap (0 for unused taps)

  Band(int n, bool adjoint) : idx((size_t)n * TAPS, 0), w((size_t)n * TAPS, 0) {
    double gd[TAPS], sum = 0;
    for (int t = 0; t < TAPS; ++t) sum += gd[t] = std::exp(-double((t - HALF) * (t - HALF)) / (2 * SIGMA * SIGMA));
    for (int t = 0; t < TAPS; ++t) g[t] = scalar_t(gd[t] / sum);
    lo = std::min(HALF, n);
    hi = std::max(lo, n - HALF);
    // the matrix B[i][j] = sum_t g_t [clamp(i + t - HALF) == j], entries merged per (output, input)
    std::vector<int> fill(n, 0);
    auto put = [&](int out, int in, double v) {
      for (int k = 0; k < fill[out]; ++k)
        if (idx[(size_t)out * TAPS + k] == in) {
          w[(size_t)out * TAPS + k] += scalar_t(v);
          return;
        }
      TORCH_CHECK(fill[out] < TAPS, "ssim band overflow");
      idx[(size_t)out * TAPS + fill[out]] = in;
      w[(size_t)out * TAPS + fill[out]++] = scalar_t(v);
    };
    for (int i = 0; i < n; ++i)
      for (int t = 0; t < TAPS; ++t) {
        const int j = std::clamp(i + t - HALF, 0, n - 1);
        if (adjoint) put(j, i, gd[t] / sum);
        else put(i, j, gd[t] / sum);
      }
  }
};

// out = blur along x of one [h, w] plane (rows contiguous); each output summed in a register
template <typename scalar_t>
void pass_x(const Band<scalar_t>& b, const scalar_t* in, scalar_t* out, int h, int w) {
  scalar_t g[TAPS];
  std::copy(b.g, b.g + TAPS, g);
  auto table = [&](const scalar_t* r, scalar_t* o, int x) {
    scalar_t s = 0;
    for (int k = 0; k < TAPS; ++k) s += b.w[(size_t)x * TAPS + k] * r[b.idx[(size_t)x * TAPS + k]];
    o[x] = s;
  };
  for (int y = 0; y < h; ++y) {
    const scalar_t* __restrict__ r = in + (size_t)y * w;
    scalar_t* __restrict__ o = out + (size_t)y * w;
    for (int x = 0; x < b.lo; ++x) table(r, o, x);
#pragma omp simd
    for (int x = b.lo; x < b.hi; ++x) {
      scalar_t sum = 0;
      for (int t = 0; t < TAPS; ++t) sum += g[t] * r[x + t - HALF];
      o[x] = sum;
    }
    for (int x = b.hi; x < w; ++x) table(r, o, x);
  }
}

// out = blur along y of one [h, w] plane
template <typename scalar_t>
void pass_y(const Band<scalar_t>& b, const scalar_t* in, scalar_t* out, int h, int w) {
  for (int y = 0; y < h; ++y) {
    const bool plain = y >= b.lo && y < b.hi;
    const scalar_t* rows[TAPS];
    scalar_t c[TAPS];
    for (int k = 0; k < TAPS; ++k) {
      c[k] = plain ? b.g[k] : b.w[(size_t)y * TAPS + k];
      rows[k] = in + (size_t)(plain ? y + k - HALF : b.idx[(size_t)y * TAPS + k]) * w;
    }
    scalar_t* __restrict__ o = out + (size_t)y * w;
#pragma omp simd
    for (int x = 0; x < w; ++x) {
      scalar_t sum = 0;
      for (int k = 0; k < TAPS; ++k) sum += c[k] * rows[k][x];
      o[x] = sum;
    }
  }
}

// SSIM of one channel from its five blurred planes; with grad, G dS/d{mu_a, E[aa], E[ab]} into g0..g2
// (G = gscale w_p). Planar and branch-free so that it vectorises.
template <typename scalar_t>
void ssim_channel(const scalar_t* __restrict__ ma_, const scalar_t* __restrict__ mb_, const scalar_t* __restrict__ eaa,
                  const scalar_t* __restrict__ ebb, const scalar_t* __restrict__ eab, const scalar_t* __restrict__ W,
                  double gscale, bool need_grad, scalar_t* __restrict__ ssum, scalar_t* __restrict__ g0,
                  scalar_t* __restrict__ g1, scalar_t* __restrict__ g2, int64_t p0, int64_t p1) {
#pragma omp simd
  for (int64_t p = p0; p < p1; ++p) {
    const double ma = ma_[p], mb = mb_[p];
    const double va = eaa[p] - ma * ma, vb = ebb[p] - mb * mb, cov = eab[p] - ma * mb;
    const double a1 = 2 * ma * mb + C1, a2 = 2 * cov + C2, b1 = ma * ma + mb * mb + C1, b2 = va + vb + C2;
    // one division: 1 / (a1 a2 b1 b2) gives S and the four reciprocals of the gradient
    const double a12 = a1 * a2, b12 = b1 * b2, inv = 1.0 / (a12 * b12);
    const double s = a12 * a12 * inv;
    ssum[p] += scalar_t(s);
    if (need_grad) {
      const double gs = gscale * double(W[p]) * s;
      const double ia1 = a2 * b12 * inv, ia2 = a1 * b12 * inv, ib1 = a12 * b2 * inv, ib2 = a12 * b1 * inv;
      g0[p] = scalar_t(2 * gs * (mb * (ia1 - ia2) + ma * (ib2 - ib1)));
      g1[p] = scalar_t(-gs * ib2);
      g2[p] = scalar_t(2 * gs * ia2);
    }
  }
}

template <typename scalar_t>
std::vector<torch::Tensor> loss_impl(const torch::Tensor& color, const torch::Tensor& depth,
                                     const torch::Tensor& tcolor, const torch::Tensor& tdepth,
                                     const torch::Tensor& weight, double lambda_c, double lambda_ssim,
                                     bool need_grad, int threads) {
  const int h = (int)color.size(0), w = (int)color.size(1);
  const int64_t hw = (int64_t)h * w;
  const bool has_depth = tdepth.numel() > 0;
  const scalar_t* A = color.data_ptr<scalar_t>();
  const scalar_t* Bc = tcolor.data_ptr<scalar_t>();
  const scalar_t* W = weight.data_ptr<scalar_t>();
  const scalar_t* D = depth.data_ptr<scalar_t>();
  const scalar_t* TD = has_depth ? tdepth.data_ptr<scalar_t>() : nullptr;
  const double lc = has_depth ? lambda_c : 1.0;  // share of the colour term
  const double inv_n = 1.0 / double(hw);

  const Band<scalar_t> by(h, false), bx(w, false), byT(h, true), bxT(w, true);
  // planes [channel][quantity][pixel]: a, b, aa, bb, ab, blurred into bl (through tmp); ssum: sum of S
  // over the channels. Kept between calls (fresh pages cost more than the arithmetic here).
  thread_local std::vector<scalar_t> buffer;
  buffer.resize((size_t)31 * hw);
  scalar_t* raw = buffer.data();
  scalar_t* bl = raw + (size_t)15 * hw;
  scalar_t* ssum = raw + (size_t)30 * hw;
  auto g_color = torch::empty({h, w, 3}, color.options());
  auto g_depth = torch::zeros({h, w}, color.options());
  scalar_t* GA = g_color.data_ptr<scalar_t>();
  scalar_t* GD = g_depth.data_ptr<scalar_t>();
  const double g_ssim = -lc * lambda_ssim * inv_n / 3.0;       // dL/dS per unit weight
  const double g_l1 = lc * (1 - lambda_ssim) * inv_n / 3.0;     // dL/d|a - b| per unit weight
  const double g_dep = (1 - lambda_c) * inv_n;                  // dL/d|D - T| per unit weight
  double total = 0;

#pragma omp parallel num_threads(std::max(1, threads)) reduction(+ : total)
  {
    const int nt = omp_get_num_threads(), id = omp_get_thread_num();
    const int64_t p0 = hw * id / nt, p1 = hw * (id + 1) / nt;  // this thread's pixels
    for (int64_t p = p0; p < p1; ++p) {
      ssum[p] = 0;
      for (int c = 0; c < 3; ++c) {
        const scalar_t a = A[p * 3 + c], b = Bc[p * 3 + c];
        scalar_t* q = raw + (size_t)c * 5 * hw + p;
        q[0] = a;
        q[hw] = b;
        q[2 * hw] = a * a;
        q[3 * hw] = b * b;
        q[4 * hw] = a * b;
      }
    }
#pragma omp barrier
    // the tmp of plane k is bl's slot of plane k; the blur ends in raw's slot, read as bl below
#pragma omp for schedule(dynamic, 1)
    for (int k = 0; k < 15; ++k) {
      pass_x(bx, raw + (size_t)k * hw, bl + (size_t)k * hw, h, w);
      pass_y(by, bl + (size_t)k * hw, raw + (size_t)k * hw, h, w);
    }
    // blurred planes now in raw; SSIM per channel, gradient planes into bl (slots 0..2 of each channel)
    for (int c = 0; c < 3; ++c) {
      const scalar_t* m = raw + (size_t)c * 5 * hw;
      scalar_t* g = bl + (size_t)c * 5 * hw;
      ssim_channel(m, m + hw, m + 2 * hw, m + 3 * hw, m + 4 * hw, W, g_ssim, need_grad, ssum, g, g + hw, g + 2 * hw,
                   p0, p1);
    }
    for (int64_t p = p0; p < p1; ++p) {
      double l1 = 0;
      for (int c = 0; c < 3; ++c) l1 += std::abs(double(A[p * 3 + c]) - double(Bc[p * 3 + c]));
      double lp = lc * ((1 - lambda_ssim) * l1 / 3.0 + lambda_ssim * (1 - double(ssum[p]) / 3.0));
      if (has_depth && TD[p] > 0) {
        const double d = double(D[p]) - double(TD[p]);
        lp += (1 - lambda_c) * std::abs(d);
        if (need_grad) GD[p] = scalar_t(g_dep * double(W[p]) * double((d > 0) - (d < 0)));
      }
      total += double(W[p]) * lp;
    }
    if (need_grad) {
#pragma omp barrier
      // adjoint blur of the three gradient planes of each channel (through raw, whose planes are read no more)
#pragma omp for schedule(dynamic, 1)
      for (int k = 0; k < 9; ++k) {
        const size_t slot = (size_t)(k / 3) * 5 + k % 3;
        pass_y(byT, bl + slot * hw, raw + slot * hw, h, w);
        pass_x(bxT, raw + slot * hw, bl + slot * hw, h, w);
      }
      for (int64_t p = p0; p < p1; ++p)
        for (int c = 0; c < 3; ++c) {
          const scalar_t* g = bl + (size_t)c * 5 * hw + p;
          const scalar_t a = A[p * 3 + c], b = Bc[p * 3 + c], d = a - b;
          GA[p * 3 + c] = scalar_t(g_l1 * double(W[p]) * double((d > 0) - (d < 0))) + g[0] + 2 * a * g[hw] + b * g[2 * hw];
        }
    }
  }
  auto loss = torch::full({}, total * inv_n, color.options());
  if (!need_grad) g_color.zero_();
  return {loss, g_color, g_depth};
}

}  // namespace

// Returns {loss (0-dim), dL/dcolor [H, W, 3], dL/ddepth [H, W]} (gradients zero unless need_grad).
// tdepth empty: no depth term (the colour term then has weight 1, as in the twin).
std::vector<torch::Tensor> mapping_loss(torch::Tensor color, torch::Tensor depth, torch::Tensor tcolor,
                                        torch::Tensor tdepth, torch::Tensor weight, double lambda_c,
                                        double lambda_ssim, bool need_grad, int64_t num_threads) {
  TORCH_CHECK(color.dim() == 3 && color.size(2) == 3, "color must be [H, W, 3]");
  const int64_t h = color.size(0), w = color.size(1);
  TORCH_CHECK(tcolor.sizes() == color.sizes(), "target_color must be [H, W, 3] like color");
  TORCH_CHECK(depth.sizes() == torch::IntArrayRef({h, w}), "depth must be [H, W]");
  TORCH_CHECK(weight.sizes() == torch::IntArrayRef({h, w}), "weight must be [H, W]");
  TORCH_CHECK(tdepth.numel() == 0 || tdepth.sizes() == torch::IntArrayRef({h, w}), "target_depth must be [H, W]");
  for (const auto* t : {&color, &depth, &tcolor, &tdepth, &weight}) {
    TORCH_CHECK(t->is_contiguous() && t->device().is_cpu(), "inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->numel() == 0 || t->scalar_type() == color.scalar_type(), "inputs must share one dtype");
  }
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(color.scalar_type(), "mapping_loss", [&] {
    out = loss_impl<scalar_t>(color, depth, tcolor, tdepth, weight, lambda_c, lambda_ssim, need_grad,
                              (int)num_threads);
  });
  return out;
}
