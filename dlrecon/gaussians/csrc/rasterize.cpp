// Tile-based front-to-back rasterization of 2D Gaussians on the CPU, forward and
// hand-written backward (the 3DGS scheme). The readable twin is reference.py;
// tests hold the two equal. Conventions: pixel (u, v) has its centre at
// (u + 0.5, v + 0.5); conic (a, b, c) gives power = -(a dx^2 + c dy^2)/2 - b dx dy
// with d = mean - pixel centre.
//
// Work layout: OpenMP over 16x16 tiles (dynamic). Inside a tile the loop is
// Gaussian-major: each Gaussian visits only its alpha >= 1/255 box clipped to the
// tile, per-pixel state lives in tile-local buffers. Backward writes one gradient
// slot per (tile, Gaussian) pair and sums the slots per Gaussian afterwards.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <utility>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double ALPHA_MAX = 0.99;
constexpr double T_MIN = 1e-4;
constexpr int PREFETCH = 8;  // tile-list entries fetched ahead

struct Box {
  int32_t x0, x1, y0, y1;  // inclusive pixel index ranges; x0 > x1 when empty
};

// Depth-sorted Gaussian lists per tile, plus the (tile, Gaussian) pair slots of each Gaussian.
struct Bins {
  int tiles_x, tiles_y;
  std::vector<Box> boxes;              // [N]
  std::vector<int64_t> tile_start;     // [tiles + 1] into tile_gauss
  std::vector<int32_t> tile_gauss;     // [pairs] Gaussian ids
  std::vector<int64_t> gauss_start;    // [N + 1] into gauss_pair
  std::vector<int64_t> gauss_pair;     // [pairs] pair slot of each (Gaussian, tile)
};

template <typename scalar_t>
Bins bin_gaussians(const scalar_t* means2d, const scalar_t* conics, const scalar_t* opac,
                   const int64_t* order, int64_t n, int width, int height, int num_threads) {
  Bins bins;
  bins.tiles_x = (width + TILE - 1) / TILE;
  bins.tiles_y = (height + TILE - 1) / TILE;
  const int64_t ntiles = (int64_t)bins.tiles_x * bins.tiles_y;
  bins.boxes.resize(n);
  bins.gauss_start.assign(n + 1, 0);
  // The boxes (logs and square roots in double) in parallel; the counts and the fill below are integer work.
#pragma omp parallel for schedule(static) num_threads(num_threads)
  for (int64_t g = 0; g < n; ++g) {
    Box box{1, 0, 1, 0};
    const double o = opac[g];
    const double a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2];
    const double det = a * c - b * b;
    if (o >= ALPHA_MIN && det > 0) {
      // Ellipse where o exp(power) >= 1/255: d^T conic d <= r2; padded against rounding.
      const double r2 = 2.0 * std::log(o / ALPHA_MIN);
      const double ex = std::sqrt(r2 * c / det) * 1.001 + 1e-3;
      const double ey = std::sqrt(r2 * a / det) * 1.001 + 1e-3;
      const double mx = means2d[2 * g], my = means2d[2 * g + 1];
      if (std::isfinite(mx) && std::isfinite(my) && std::isfinite(ex) && std::isfinite(ey)) {
        // pixel u is inside when |u + 0.5 - mx| <= ex
        const double fx0 = std::ceil(mx - ex - 0.5), fx1 = std::floor(mx + ex - 0.5);
        const double fy0 = std::ceil(my - ey - 0.5), fy1 = std::floor(my + ey - 0.5);
        if (fx1 >= 0 && fy1 >= 0 && fx0 <= width - 1 && fy0 <= height - 1 && fx0 <= fx1 && fy0 <= fy1) {
          box.x0 = (int32_t)std::max(0.0, fx0);
          box.x1 = (int32_t)std::min((double)width - 1, fx1);
          box.y0 = (int32_t)std::max(0.0, fy0);
          box.y1 = (int32_t)std::min((double)height - 1, fy1);
        }
      }
    }
    bins.boxes[g] = box;
    if (box.x0 <= box.x1)
      bins.gauss_start[g + 1] = (int64_t)(box.x1 / TILE - box.x0 / TILE + 1) * (box.y1 / TILE - box.y0 / TILE + 1);
  }
  std::vector<int64_t> count(ntiles + 1, 0);
  for (int64_t g = 0; g < n; ++g) {
    const Box& box = bins.boxes[g];
    if (box.x0 > box.x1) continue;
    for (int ty = box.y0 / TILE; ty <= box.y1 / TILE; ++ty)
      for (int tx = box.x0 / TILE; tx <= box.x1 / TILE; ++tx) count[(int64_t)ty * bins.tiles_x + tx + 1]++;
  }
  for (int64_t t = 0; t < ntiles; ++t) count[t + 1] += count[t];
  for (int64_t g = 0; g < n; ++g) bins.gauss_start[g + 1] += bins.gauss_start[g];
  bins.tile_start = count;
  const int64_t pairs = count[ntiles];
  bins.tile_gauss.resize(pairs);
  bins.gauss_pair.resize(pairs);
  std::vector<int64_t> cursor(count.begin(), count.end() - 1);
  // Filling in depth order leaves every tile's list sorted front to back.
  for (int64_t i = 0; i < n; ++i) {
    const int64_t g = order[i];
    const Box& box = bins.boxes[g];
    if (box.x0 > box.x1) continue;
    int64_t k = bins.gauss_start[g];
    for (int ty = box.y0 / TILE; ty <= box.y1 / TILE; ++ty)
      for (int tx = box.x0 / TILE; tx <= box.x1 / TILE; ++tx) {
        const int64_t slot = cursor[(int64_t)ty * bins.tiles_x + tx]++;
        bins.tile_gauss[slot] = (int32_t)g;
        bins.gauss_pair[k++] = slot;
      }
  }
  return bins;
}

template <typename T>
torch::Tensor to_tensor(const std::vector<T>& v, torch::ScalarType type) {
  auto t = torch::empty({(int64_t)v.size()}, torch::TensorOptions().dtype(type));
  std::copy(v.begin(), v.end(), t.data_ptr<T>());
  return t;
}

// Below this power, o exp(power) < 1/255 for sure (margin 1e-3 >> rounding): nothing to draw.
// Pixels above it still take the exact alpha test, so decisions match the twin's.
template <typename scalar_t>
inline scalar_t power_floor(scalar_t o) {
  return (scalar_t)(std::log(ALPHA_MIN / (double)o) - 1e-3);
}

// Pixel box of Gaussian g clipped to the tile at (px0, py0); false when they miss.
inline bool clip(const Box& b, int px0, int py0, int width, int height, int& x0, int& x1, int& y0, int& y1) {
  x0 = std::max(b.x0, px0);
  x1 = std::min({b.x1, px0 + TILE - 1, width - 1});
  y0 = std::max(b.y0, py0);
  y1 = std::min({b.y1, py0 + TILE - 1, height - 1});
  return x0 <= x1 && y0 <= y1;
}

// The columns [xa, xb] of row y (within [x0, x1]) where power >= pmin: the exact chord of the
// ellipse a dx^2 + 2 b dx dy + c dy^2 <= -2 pmin, widened by 1e-3 px against rounding.
// False when the row misses the ellipse. inv_a = 1 / a, taken once per Gaussian: two divisions a row were a
// tenth of the backward's time. Its rounding moves the chord by ~1e-14 px; a pixel that close to the widened
// chord fails the exact alpha test anyway, so the rendered bits do not change.
inline bool row_span(double mx, double dy, double a, double inv_a, double b, double det, double r, int x0, int x1,
                     int& xa, int& xb) {
  if (!(a > 0)) {  // not an ellipse (cannot happen for a positive definite conic): keep the whole row
    xa = x0, xb = x1;
    return true;
  }
  const double disc = r * a - det * dy * dy;
  if (!(disc >= 0)) return false;
  const double h = std::sqrt(disc) * inv_a, m = -b * dy * inv_a;  // dx in [m - h, m + h]
  // dx = mx - (x + 0.5)  =>  x in [mx - 0.5 - (m + h), mx - 0.5 - (m - h)]
  xa = std::max(x0, (int)std::ceil(mx - 0.5 - m - h - 1e-3));
  xb = std::min(x1, (int)std::floor(mx - 0.5 - m + h + 1e-3));
  return xa <= xb;
}

// exp(x) for x <= 0 without libm calls, so `omp simd` loops vectorise: Cody-Waite reduction
// x = n ln2 + r, |r| <= ln2/2, then Taylor to degree 7 (float, truncation 5e-9 relative)
// or 13 (double, 4e-18): within two ulps of std::exp. Inputs below -80 give exp(-80).
template <typename T>
inline T fast_exp(T x);

// The row loops' per-lane updates: `a` where the lane flag f (0 or 1) is set, else `b`, as arithmetic. Exact for
// f in {0, 1} and finite values. Not `x[i] = c ? y : x[i]`: GCC makes masked stores of that form, and
// vmaskmovps stores are slow on AMD cores (a quarter of the forward's time).
template <typename T>
inline T pick(T f, T a, T b) {
  return f * a + (T(1) - f) * b;
}
inline int32_t pick(int32_t f, int32_t a, int32_t b) {
  return b + f * (a - b);
}

// By-value min/max: std::min binds references, which makes `omp simd` loops spill and not vectorise.
template <typename T>
inline T vmin(T x, T y) {
  return x < y ? x : y;
}
template <typename T>
inline T vmax(T x, T y) {
  return x > y ? x : y;
}

template <>
inline float fast_exp<float>(float x) {
  x = vmax(x, -80.0f);
  const float t = x * 1.44269504088896341f;
  const float n = (t + 12582912.0f) - 12582912.0f;  // round to nearest (1.5 * 2^23 trick)
  const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.0f / 5040.0f;
  p = p * r + 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t bits = ((int32_t)n + 127) << 23;
  float s;
  std::memcpy(&s, &bits, sizeof s);
  return p * s;
}

template <>
inline double fast_exp<double>(double x) {
  x = vmax(x, -80.0);
  const double t = x * 1.4426950408889634074;
  const double n = (t + 6755399441055744.0) - 6755399441055744.0;  // 1.5 * 2^52
  const double r = (x - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
  double p = 1.0 / 6227020800.0;
  p = p * r + 1.0 / 479001600.0;
  p = p * r + 1.0 / 39916800.0;
  p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0;
  p = p * r + 1.0 / 40320.0;
  p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0;
  p = p * r + 1.0 / 120.0;
  p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0;
  p = p * r + 0.5;
  p = p * r + 1.0;
  p = p * r + 1.0;
  const int64_t bits = ((int64_t)n + 1023) << 52;
  double s;
  std::memcpy(&s, &bits, sizeof s);
  return p * s;
}

// Label votes. Dense: labels spanning fewer than VOTE_DENSE values get one weight per value and
// pixel (a branch-free add per contribution). Otherwise (label, weight) pairs per pixel:
// VOTE_SLOTS inline, more spill to a vector.
constexpr int VOTE_DENSE = 32;
constexpr int VOTE_SLOTS = 8;
enum Vote { VOTE_NONE = 0, VOTE_DENSE_MODE = 1, VOTE_PAIRS = 2 };

// Per-thread tile state of the forward, structure of arrays [channel][pixel].
template <typename scalar_t>
struct FwdTile {
  alignas(64) scalar_t T[TILE_PIX];
  alignas(64) scalar_t topw[TILE_PIX];
  alignas(64) int32_t last[TILE_PIX];
  alignas(64) int32_t ncon[TILE_PIX];
  alignas(64) int32_t top[TILE_PIX];
  alignas(64) int32_t done[TILE_PIX];
  alignas(64) scalar_t w[TILE];  // weights of the current row span
  std::vector<scalar_t> acc;     // [k][TILE_PIX]
  // label votes: (label, summed weight) pairs per pixel
  std::vector<int64_t> vlab;    // [TILE_PIX][VOTE_SLOTS]
  std::vector<scalar_t> vw;     // [TILE_PIX][VOTE_SLOTS]
  std::vector<int32_t> vn;      // [TILE_PIX]
  std::vector<scalar_t> vdense;  // [TILE_PIX][span] weight per label value (dense mode)
  std::vector<std::vector<std::pair<int64_t, scalar_t>>> spill;  // [TILE_PIX], rarely used
};

template <typename scalar_t>
inline void add_vote(FwdTile<scalar_t>& st, int p, int64_t lab, scalar_t w) {
  int64_t* L = st.vlab.data() + p * VOTE_SLOTS;
  scalar_t* V = st.vw.data() + p * VOTE_SLOTS;
  const int nv = st.vn[p];
  for (int i = 0; i < nv; ++i)
    if (L[i] == lab) {
      V[i] += w;
      return;
    }
  if (nv < VOTE_SLOTS) {
    L[nv] = lab;
    V[nv] = w;
    st.vn[p] = nv + 1;
    return;
  }
  auto& v = st.spill[p];
  for (auto& e : v)
    if (e.first == lab) {
      e.second += w;
      return;
    }
  v.emplace_back(lab, w);
}

// Columns [ws, ws + L) of one tile row of one Gaussian, pixels outside [la, lb] masked (all
// tile-local). Branch-free so that it vectorises; returns how many pixels stopped. FULL: also the
// contributor count and the most-contributing Gaussian (the optimiser's renders need neither).
template <typename scalar_t, int KT, int L, bool FULL>
__attribute__((always_inline)) inline int forward_row(FwdTile<scalar_t>& st, int row, int ws, int la, int lb, int px0, scalar_t mx, scalar_t dy,
                       scalar_t a, scalar_t b, scalar_t c, scalar_t o, const scalar_t* f, int k_rt, int32_t j,
                       int32_t g, int& any) {
  const int k = KT > 0 ? KT : k_rt;
  scalar_t* __restrict__ T = st.T + row + ws;
  scalar_t* __restrict__ topw = st.topw + row + ws;
  int32_t* __restrict__ last = st.last + row + ws;
  int32_t* __restrict__ ncon = st.ncon + row + ws;
  int32_t* __restrict__ top = st.top + row + ws;
  int32_t* __restrict__ done = st.done + row + ws;
  scalar_t* __restrict__ wrow = st.w + ws;
  int stops = 0, an = 0;
#pragma omp simd reduction(+ : stops) reduction(| : an)
  for (int i = 0; i < L; ++i) {
    const int lx = ws + i;
    const scalar_t dx = mx - (scalar_t(px0 + lx) + scalar_t(0.5));
    const scalar_t power = scalar_t(-0.5) * (a * dx * dx + c * dy * dy) - b * dx * dy;
    const scalar_t alpha = vmin(scalar_t(ALPHA_MAX), o * fast_exp(power));
    const scalar_t Tp = T[i];
    const scalar_t test_T = Tp * (scalar_t(1) - alpha);
    const bool ok = (lx >= la) && (lx <= lb) && (power <= scalar_t(0)) && (alpha >= scalar_t(ALPHA_MIN)) && (done[i] == 0);
    const bool stop = ok && (test_T < scalar_t(T_MIN));
    const bool con = ok && !stop;
    // per-lane updates through pick(), so that every store is a plain one
    const scalar_t cf = con ? scalar_t(1) : scalar_t(0);
    const int32_t ci = con;
    const scalar_t w = alpha * Tp * cf;
    wrow[i] = w;
    T[i] = Tp * (scalar_t(1) - alpha * cf);
    done[i] |= stop;
    last[i] = pick(ci, j, last[i]);
    if (FULL) {
      ncon[i] += ci;
      const scalar_t tw = topw[i];
      const bool better = w > tw;
      const scalar_t bf = better ? scalar_t(1) : scalar_t(0);
      const int32_t bi = better;
      topw[i] = pick(bf, w, tw);
      top[i] = pick(bi, g, top[i]);
    }
    stops += stop;
    an |= con;
  }
  for (int ch = 0; ch < k; ++ch) {
    scalar_t* __restrict__ ac = st.acc.data() + ch * TILE_PIX + row + ws;
    const scalar_t fc = f[ch];
#pragma omp simd
    for (int i = 0; i < L; ++i) ac[i] += wrow[i] * fc;
  }
  any |= an;
  return stops;
}

// One tile of the forward; KT > 0 fixes the channel count at compile time (KT == 0: runtime k).
// FULL: see forward_row (label votes need it).
template <typename scalar_t, int KT, int VOTE, bool FULL>
void forward_tile(FwdTile<scalar_t>& st, const Bins& bins, int64_t tile, const scalar_t* means2d,
                  const scalar_t* conics, const scalar_t* opac, const scalar_t* feat, const int64_t* labels, int64_t lmin, int lspan, int k_rt,
                  int width, int height, uint8_t* hit) {
  const int k = KT > 0 ? KT : k_rt;
  const int px0 = (int)(tile % bins.tiles_x) * TILE, py0 = (int)(tile / bins.tiles_x) * TILE;
  const int tw = std::min(TILE, width - px0), th = std::min(TILE, height - py0);
  scalar_t* __restrict__ T = st.T;
  scalar_t* __restrict__ topw = st.topw;
  int32_t* __restrict__ last = st.last;
  int32_t* __restrict__ ncon = st.ncon;
  int32_t* __restrict__ top = st.top;
  int32_t* __restrict__ done = st.done;
  scalar_t* __restrict__ wrow = st.w;
  scalar_t* __restrict__ acc = st.acc.data();
  for (int p = 0; p < TILE_PIX; ++p) {
    T[p] = 1, topw[p] = 0, last[p] = -1, ncon[p] = 0, top[p] = -1;
    // pixels outside the image count as done from the start
    done[p] = ((p % TILE) < tw && (p / TILE) < th) ? 0 : 1;
  }
  std::fill(acc, acc + (size_t)k * TILE_PIX, scalar_t(0));
  if (VOTE == VOTE_DENSE_MODE) std::fill(st.vdense.begin(), st.vdense.end(), scalar_t(0));
  if (VOTE == VOTE_PAIRS) {
    std::fill(st.vn.begin(), st.vn.end(), 0);
    for (auto& v : st.spill) v.clear();
  }
  int alive = tw * th;
  const int64_t s0 = bins.tile_start[tile], s1 = bins.tile_start[tile + 1];
  for (int64_t s = s0; s < s1 && alive > 0; ++s) {
    if (s + PREFETCH < s1) {  // the tile's Gaussians are scattered in memory: fetch ahead
      const int32_t h = bins.tile_gauss[s + PREFETCH];
      __builtin_prefetch(&bins.boxes[h]);
      __builtin_prefetch(means2d + 2 * h);
      __builtin_prefetch(conics + 3 * h);
      __builtin_prefetch(opac + h);
      __builtin_prefetch(feat + (int64_t)h * k);
    }
    const int32_t g = bins.tile_gauss[s];
    int x0, x1, y0, y1;
    if (!clip(bins.boxes[g], px0, py0, width, height, x0, x1, y0, y1)) continue;
    const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
    const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2], o = opac[g];
    const scalar_t* f = feat + (int64_t)g * k;
    const double r = -2.0 * (double)power_floor<scalar_t>(o), det = (double)a * c - (double)b * b;
    const double inv_a = 1.0 / (double)a;
    const int32_t j = (int32_t)(s - s0);
    int any = 0;
    for (int y = y0; y <= y1; ++y) {
      const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
      int xa, xb;
      if (!row_span(mx, dy, a, inv_a, b, det, r, x0, x1, xa, xb)) continue;
      // A fixed window of 8 (or all 16) tile columns holding [xa, xb]: fixed trip counts vectorise
      // fully, lanes outside the span are masked.
      const int la = xa - px0, lb = xb - px0, row = (y - py0) * TILE;
      if (lb - la < 8) {
        const int ws = std::min(la, TILE - 8);
        alive -= forward_row<scalar_t, KT, 8, FULL>(st, row, ws, la, lb, px0, mx, dy, a, b, c, o, f, k, j, g, any);
      } else {
        alive -= forward_row<scalar_t, KT, TILE, FULL>(st, row, 0, la, lb, px0, mx, dy, a, b, c, o, f, k, j, g, any);
      }
      if (VOTE == VOTE_DENSE_MODE) {  // lanes outside the span add zero
        scalar_t* __restrict__ V = st.vdense.data() + (size_t)(row + (lb - la < 8 ? std::min(la, TILE - 8) : 0)) * lspan +
                                   (labels[g] - lmin);
        const scalar_t* __restrict__ w = st.w + (lb - la < 8 ? std::min(la, TILE - 8) : 0);
        const int L = lb - la < 8 ? 8 : TILE;
        for (int i = 0; i < L; ++i) V[(size_t)i * lspan] += w[i];
      }
      if (VOTE == VOTE_PAIRS) {
        const int64_t lab = labels[g];
        for (int lx = la; lx <= lb; ++lx)
          if (st.w[lx] > 0) add_vote(st, row + lx, lab, st.w[lx]);
      }
    }
    if (any) hit[s] = 1;
  }
}

template <typename scalar_t>
std::vector<torch::Tensor> forward_impl(torch::Tensor means2d_t, torch::Tensor conics_t, torch::Tensor opac_t,
                                        torch::Tensor feat_t, torch::Tensor order_t, torch::Tensor labels_t,
                                        int width, int height, bool full, int num_threads) {
  const int64_t n = means2d_t.size(0);
  const int k = (int)feat_t.size(1);
  const scalar_t* means2d = means2d_t.data_ptr<scalar_t>();
  const scalar_t* conics = conics_t.data_ptr<scalar_t>();
  const scalar_t* opac = opac_t.data_ptr<scalar_t>();
  const scalar_t* feat = feat_t.data_ptr<scalar_t>();
  const bool vote = labels_t.numel() > 0;
  const int64_t* labels = vote ? labels_t.data_ptr<int64_t>() : nullptr;
  int64_t lmin = 0, lmax = 0;
  if (vote) {
    lmin = lmax = labels[0];
    for (int64_t g = 1; g < n; ++g) lmin = std::min(lmin, labels[g]), lmax = std::max(lmax, labels[g]);
  }
  const int mode = !vote ? VOTE_NONE : (lmax - lmin < VOTE_DENSE ? VOTE_DENSE_MODE : VOTE_PAIRS);
  const int lspan = mode == VOTE_DENSE_MODE ? (int)(lmax - lmin + 1) : 0;

  Bins bins = bin_gaussians<scalar_t>(means2d, conics, opac, order_t.data_ptr<int64_t>(), n, width, height, num_threads);
  const int64_t ntiles = (int64_t)bins.tiles_x * bins.tiles_y;
  const int64_t pairs = bins.tile_start[ntiles];

  auto fopt = feat_t.options();
  auto out_feat_t = torch::empty({height, width, k}, fopt);
  auto out_t_t = torch::empty({height, width}, fopt);
  auto last_t = torch::empty({height, width}, torch::dtype(torch::kInt32));
  auto ncon_t = torch::empty({full ? height : 0, full ? width : 0}, torch::dtype(torch::kInt32));
  auto top_t = torch::empty({full ? height : 0, full ? width : 0}, torch::dtype(torch::kInt64));
  auto label_t = torch::empty({vote ? height : 0, vote ? width : 0}, torch::dtype(torch::kInt64));
  auto hit_t = torch::zeros({pairs}, torch::dtype(torch::kUInt8));
  scalar_t* out_feat = out_feat_t.data_ptr<scalar_t>();
  scalar_t* out_T = out_t_t.data_ptr<scalar_t>();
  int32_t* out_last = last_t.data_ptr<int32_t>();
  int32_t* out_ncon = ncon_t.data_ptr<int32_t>();
  int64_t* out_top = top_t.data_ptr<int64_t>();
  int64_t* out_label = label_t.data_ptr<int64_t>();
  uint8_t* hit = hit_t.data_ptr<uint8_t>();

#pragma omp parallel num_threads(num_threads)
  {
    auto st = std::make_unique<FwdTile<scalar_t>>();
    st->acc.resize((size_t)k * TILE_PIX);
    if (mode == VOTE_DENSE_MODE) st->vdense.resize((size_t)TILE_PIX * lspan);
    if (mode == VOTE_PAIRS) {
      st->vlab.resize(TILE_PIX * VOTE_SLOTS);
      st->vw.resize(TILE_PIX * VOTE_SLOTS);
      st->vn.resize(TILE_PIX);
      st->spill.resize(TILE_PIX);
    }
#pragma omp for schedule(dynamic, 2)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
#define DLRECON_FWD_V(KT, V, F)                                                                                \
  forward_tile<scalar_t, KT, V, F>(*st, bins, tile, means2d, conics, opac, feat, labels, lmin, lspan, k, width, height, \
                                   hit)
#define DLRECON_FWD(KT)                                                                               \
  (!full ? DLRECON_FWD_V(KT, VOTE_NONE, false)                                                        \
   : mode == VOTE_NONE ? DLRECON_FWD_V(KT, VOTE_NONE, true)                                           \
   : (mode == VOTE_DENSE_MODE ? DLRECON_FWD_V(KT, VOTE_DENSE_MODE, true) : DLRECON_FWD_V(KT, VOTE_PAIRS, true)))
      switch (k) {
        case 4: DLRECON_FWD(4); break;
        case 5: DLRECON_FWD(5); break;
        case 6: DLRECON_FWD(6); break;
        case 7: DLRECON_FWD(7); break;
        default: DLRECON_FWD(0);
      }
#undef DLRECON_FWD
#undef DLRECON_FWD_V
      const int px0 = (int)(tile % bins.tiles_x) * TILE, py0 = (int)(tile / bins.tiles_x) * TILE;
      const int tw = std::min(TILE, width - px0), th = std::min(TILE, height - py0);
      for (int ly = 0; ly < th; ++ly)
        for (int lx = 0; lx < tw; ++lx) {
          const int p = ly * TILE + lx;
          const int64_t q = (int64_t)(py0 + ly) * width + (px0 + lx);
          for (int ch = 0; ch < k; ++ch) out_feat[q * k + ch] = st->acc[ch * TILE_PIX + p];
          out_T[q] = st->T[p];
          out_last[q] = st->last[p];
          if (full) {
            out_ncon[q] = st->ncon[p];
            out_top[q] = st->top[p];
          }
          if (vote) {
            // Label with the largest summed weight; ties go to the smaller label; 0 if none.
            int64_t best = 0;
            scalar_t best_w = 0;
            auto consider = [&](int64_t lab, scalar_t w) {
              if (w > best_w || (w == best_w && best_w > 0 && lab < best)) {
                best_w = w;
                best = lab;
              }
            };
            if (mode == VOTE_DENSE_MODE)  // ascending label values: a tie keeps the smaller one
              for (int v = 0; v < lspan; ++v) consider(lmin + v, st->vdense[(size_t)p * lspan + v]);
            if (mode == VOTE_PAIRS)
              for (int i = 0; i < st->vn[p]; ++i) consider(st->vlab[p * VOTE_SLOTS + i], st->vw[p * VOTE_SLOTS + i]);
            if (mode == VOTE_PAIRS)
              for (const auto& e : st->spill[p]) consider(e.first, e.second);
            out_label[q] = best;
          }
        }
    }
  }

  // visible[g]: some pair of g contributed to a pixel
  auto visible_t = torch::zeros({n}, torch::dtype(torch::kBool));
  bool* visible = visible_t.data_ptr<bool>();
#pragma omp parallel for schedule(static) num_threads(num_threads)
  for (int64_t g = 0; g < n; ++g)
    for (int64_t i = bins.gauss_start[g]; i < bins.gauss_start[g + 1]; ++i)
      if (hit[bins.gauss_pair[i]]) {
        visible[g] = true;
        break;
      }

  std::vector<int32_t> boxes_flat(4 * n);
  for (int64_t g = 0; g < n; ++g) {
    const Box& b = bins.boxes[g];
    boxes_flat[4 * g] = b.x0;
    boxes_flat[4 * g + 1] = b.x1;
    boxes_flat[4 * g + 2] = b.y0;
    boxes_flat[4 * g + 3] = b.y1;
  }
  return {out_feat_t, out_t_t, last_t, ncon_t, top_t, label_t, visible_t,
          // binning state for backward
          to_tensor(boxes_flat, torch::kInt32), to_tensor(bins.tile_start, torch::kInt64),
          to_tensor(bins.tile_gauss, torch::kInt32), to_tensor(bins.gauss_start, torch::kInt64),
          to_tensor(bins.gauss_pair, torch::kInt64), hit_t};
}

// Per-thread tile state of the backward, [channel][pixel].
template <typename scalar_t>
struct BwdTile {
  alignas(64) scalar_t T[TILE_PIX];
  alignas(64) scalar_t last_alpha[TILE_PIX];
  alignas(64) int32_t last[TILE_PIX];
  std::vector<scalar_t> accum, last_f, dL;  // [k][TILE_PIX]
  // one Gaussian's gradient sums per tile column, [6 + k][TILE]: mean x, y, conic a, b, c, opacity, features;
  // summed over the columns once per (tile, Gaussian) instead of a horizontal sum per row
  std::vector<scalar_t> gacc;
};

// The backward of forward_row: columns [ws, ws + L) of one tile row, walking Gaussians back to front.
template <typename scalar_t, int KT, int L>
__attribute__((always_inline)) inline void backward_row(BwdTile<scalar_t>& st, int row, int ws, int la, int lb, int px0, int32_t j, scalar_t mx,
                         scalar_t dy, scalar_t a, scalar_t b, scalar_t c, scalar_t o, const scalar_t* f, int k_rt,
                         scalar_t* __restrict__ gacc, int& any) {
  const int k = KT > 0 ? KT : k_rt;
  scalar_t* __restrict__ T = st.T + row + ws;
  scalar_t* __restrict__ last_alpha = st.last_alpha + row + ws;
  const int32_t* __restrict__ last = st.last + row + ws;
  alignas(64) scalar_t okm[L], lam[L], wl[L], Tl[L], dlda[L], dx_[L], G_[L], raw_[L];
  int an = 0;
#pragma omp simd reduction(| : an)
  for (int i = 0; i < L; ++i) {
    const int lx = ws + i;
    const scalar_t dx = mx - (scalar_t(px0 + lx) + scalar_t(0.5));
    const scalar_t power = scalar_t(-0.5) * (a * dx * dx + c * dy * dy) - b * dx * dy;
    const scalar_t G = fast_exp(power);
    const scalar_t raw = o * G;
    const scalar_t alpha = vmin(scalar_t(ALPHA_MAX), raw);
    const bool ok = (lx >= la) && (lx <= lb) && (j <= last[i]) && (power <= scalar_t(0)) && (alpha >= scalar_t(ALPHA_MIN));
    // per-lane updates through pick(), as in forward_row
    const scalar_t okf = ok ? scalar_t(1) : scalar_t(0);
    const scalar_t Tp = T[i] / (scalar_t(1) - alpha * okf);  // transmittance in front of g
    T[i] = Tp;
    okm[i] = okf;
    const scalar_t la0 = last_alpha[i];
    lam[i] = la0;
    last_alpha[i] = pick(okf, alpha, la0);
    wl[i] = alpha * Tp * okf;
    Tl[i] = Tp;
    dlda[i] = 0;
    dx_[i] = dx;
    G_[i] = G;
    raw_[i] = raw;
    an |= ok;
  }
  if (!an) return;
  any = 1;
  for (int ch = 0; ch < k; ++ch) {
    // accum: what the Gaussians behind g add, relative to T just behind g
    scalar_t* __restrict__ accum = st.accum.data() + ch * TILE_PIX + row + ws;
    scalar_t* __restrict__ last_f = st.last_f.data() + ch * TILE_PIX + row + ws;
    const scalar_t* __restrict__ dL = st.dL.data() + ch * TILE_PIX + row + ws;
    const scalar_t fc = f[ch];
    scalar_t* __restrict__ gf = gacc + (6 + ch) * TILE + ws;
#pragma omp simd
    for (int i = 0; i < L; ++i) {
      const scalar_t okf = okm[i];
      const scalar_t a0 = accum[i], l0 = last_f[i];
      const scalar_t acc = lam[i] * l0 + (scalar_t(1) - lam[i]) * a0;
      accum[i] = pick(okf, acc, a0);
      last_f[i] = pick(okf, fc, l0);
      dlda[i] += okf * ((fc - acc) * dL[i]);
      gf[i] += wl[i] * dL[i];
    }
  }
  scalar_t* __restrict__ g0 = gacc + ws;
  scalar_t* __restrict__ g1 = g0 + TILE;
  scalar_t* __restrict__ g2 = g0 + 2 * TILE;
  scalar_t* __restrict__ g3 = g0 + 3 * TILE;
  scalar_t* __restrict__ g4 = g0 + 4 * TILE;
  scalar_t* __restrict__ g5 = g0 + 5 * TILE;
#pragma omp simd
  for (int i = 0; i < L; ++i) {
    // clamped alpha has no gradient
    const bool free = (okm[i] != scalar_t(0)) && (raw_[i] <= scalar_t(ALPHA_MAX));
    const scalar_t dL_dalpha = dlda[i] * Tl[i];
    const scalar_t dL_dpower = free ? dL_dalpha * raw_[i] : scalar_t(0);
    const scalar_t dx = dx_[i];
    g0[i] += dL_dpower * (-a * dx - b * dy);
    g1[i] += dL_dpower * (-c * dy - b * dx);
    g2[i] += dL_dpower * scalar_t(-0.5) * dx * dx;
    g3[i] += dL_dpower * (-dx * dy);
    g4[i] += dL_dpower * scalar_t(-0.5) * dy * dy;
    g5[i] += free ? dL_dalpha * G_[i] : scalar_t(0);
  }
}

template <typename scalar_t, int KT>
void backward_tile(BwdTile<scalar_t>& st, int64_t tile, int tiles_x, const scalar_t* means2d, const scalar_t* conics,
                   const scalar_t* opac, const scalar_t* feat, const Box* boxes, const int64_t* tile_start,
                   const int32_t* tile_gauss, const scalar_t* final_T, const int32_t* last_in,
                   const scalar_t* grad_feat, const uint8_t* hit, int k_rt, int width, int height,
                   const int64_t* rank, scalar_t* slots) {
  const int k = KT > 0 ? KT : k_rt;
  const int G = 6 + k;
  const int px0 = (int)(tile % tiles_x) * TILE, py0 = (int)(tile / tiles_x) * TILE;
  const int tw = std::min(TILE, width - px0), th = std::min(TILE, height - py0);
  scalar_t* __restrict__ T = st.T;
  scalar_t* __restrict__ last_alpha = st.last_alpha;
  int32_t* __restrict__ last = st.last;
  scalar_t* __restrict__ accum = st.accum.data();
  scalar_t* __restrict__ last_f = st.last_f.data();
  scalar_t* __restrict__ dL = st.dL.data();
  for (int p = 0; p < TILE_PIX; ++p) last[p] = -1, last_alpha[p] = 0, T[p] = 1;
  std::fill(accum, accum + (size_t)k * TILE_PIX, scalar_t(0));
  std::fill(last_f, last_f + (size_t)k * TILE_PIX, scalar_t(0));
  std::fill(dL, dL + (size_t)k * TILE_PIX, scalar_t(0));
  int max_last = -1;
  for (int ly = 0; ly < th; ++ly)
    for (int lx = 0; lx < tw; ++lx) {
      const int p = ly * TILE + lx;
      const int64_t q = (int64_t)(py0 + ly) * width + (px0 + lx);
      T[p] = final_T[q];
      last[p] = last_in[q];
      max_last = std::max(max_last, last[p]);
      for (int ch = 0; ch < k; ++ch) dL[ch * TILE_PIX + p] = grad_feat[q * k + ch];
    }
  const int64_t s0 = tile_start[tile];
  scalar_t* __restrict__ gacc = st.gacc.data();
  for (int j = max_last; j >= 0; --j) {
    const int64_t s = s0 + j;
    if (j >= PREFETCH) {
      const int32_t h = tile_gauss[s - PREFETCH];
      __builtin_prefetch(&boxes[h]);
      __builtin_prefetch(means2d + 2 * h);
      __builtin_prefetch(conics + 3 * h);
      __builtin_prefetch(opac + h);
      __builtin_prefetch(feat + (int64_t)h * k);
    }
    // a pair that blended no pixel in the forward has no gradient (and leaves T and last_alpha as they are)
    if (!hit[s]) continue;
    const int32_t g = tile_gauss[s];
    int x0, x1, y0, y1;
    if (!clip(boxes[g], px0, py0, width, height, x0, x1, y0, y1)) continue;
    const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
    const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2], o = opac[g];
    const scalar_t* f = feat + (int64_t)g * k;
    const double r = -2.0 * (double)power_floor<scalar_t>(o), det = (double)a * c - (double)b * b;
    const double inv_a = 1.0 / (double)a;
    // the tile columns the row windows below can touch (a window of 8 starts at min(la, TILE - 8) >= c0 and
    // ends before c1); only they are zeroed and summed: the other columns would add zeros
    const bool wide = x1 - x0 >= 8;
    const int c0 = wide ? 0 : std::min(x0 - px0, TILE - 8), c1 = wide ? TILE : std::min(TILE, x1 - px0 + 8);
    for (int e = 0; e < G; ++e)
      for (int i = c0; i < c1; ++i) gacc[e * TILE + i] = scalar_t(0);
    int any = 0;
    for (int y = y0; y <= y1; ++y) {
      const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
      int xa, xb;
      if (!row_span(mx, dy, a, inv_a, b, det, r, x0, x1, xa, xb)) continue;
      const int la = xa - px0, lb = xb - px0, row = (y - py0) * TILE;
      if (lb - la < 8) {
        const int ws = std::min(la, TILE - 8);
        backward_row<scalar_t, KT, 8>(st, row, ws, la, lb, px0, j, mx, dy, a, b, c, o, f, k, gacc, any);
      } else {
        backward_row<scalar_t, KT, TILE>(st, row, 0, la, lb, px0, j, mx, dy, a, b, c, o, f, k, gacc, any);
      }
    }
    if (any) {
      scalar_t* sl = slots + (size_t)rank[s] * G;
      for (int e = 0; e < G; ++e) {
        scalar_t sum = 0;
        for (int i = c0; i < c1; ++i) sum += gacc[e * TILE + i];
        sl[e] = sum;
      }
    }
  }
}

template <typename scalar_t>
std::vector<torch::Tensor> backward_impl(torch::Tensor means2d_t, torch::Tensor conics_t, torch::Tensor opac_t,
                                         torch::Tensor feat_t, torch::Tensor boxes_t, torch::Tensor tile_start_t,
                                         torch::Tensor tile_gauss_t, torch::Tensor gauss_start_t,
                                         torch::Tensor gauss_pair_t, torch::Tensor final_T_t, torch::Tensor last_t,
                                         torch::Tensor grad_feat_t, torch::Tensor hit_t, int width, int height,
                                         int num_threads) {
  const int64_t n = means2d_t.size(0);
  const int k = (int)feat_t.size(1);
  const int G = 6 + k;  // slot layout: mean x, mean y, conic a, b, c, opacity, features
  const scalar_t* means2d = means2d_t.data_ptr<scalar_t>();
  const scalar_t* conics = conics_t.data_ptr<scalar_t>();
  const scalar_t* opac = opac_t.data_ptr<scalar_t>();
  const scalar_t* feat = feat_t.data_ptr<scalar_t>();
  const Box* boxes = reinterpret_cast<const Box*>(boxes_t.data_ptr<int32_t>());
  const int64_t* tile_start = tile_start_t.data_ptr<int64_t>();
  const int32_t* tile_gauss = tile_gauss_t.data_ptr<int32_t>();
  const int64_t* gauss_start = gauss_start_t.data_ptr<int64_t>();
  const int64_t* gauss_pair = gauss_pair_t.data_ptr<int64_t>();
  const scalar_t* final_T = final_T_t.data_ptr<scalar_t>();
  const int32_t* last_in = last_t.data_ptr<int32_t>();
  const scalar_t* grad_feat = grad_feat_t.data_ptr<scalar_t>();
  const uint8_t* hit = hit_t.data_ptr<uint8_t>();
  const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
  const int64_t ntiles = (int64_t)tiles_x * tiles_y;
  const int64_t pairs = tile_start[ntiles];
  // Slots in Gaussian-major order (rank of pair s = its position in gauss_pair), so the per-Gaussian
  // sums below read memory in order; a slot no tile writes stays zero.
  std::vector<int64_t> rank(pairs);
#pragma omp parallel for schedule(static) num_threads(num_threads)
  for (int64_t i = 0; i < pairs; ++i) rank[gauss_pair[i]] = i;
  std::vector<scalar_t> slots((size_t)pairs * G, scalar_t(0));

#pragma omp parallel num_threads(num_threads)
  {
    auto st = std::make_unique<BwdTile<scalar_t>>();
    st->accum.resize((size_t)k * TILE_PIX);
    st->last_f.resize((size_t)k * TILE_PIX);
    st->dL.resize((size_t)k * TILE_PIX);
    st->gacc.resize((size_t)G * TILE);
#pragma omp for schedule(dynamic, 2)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
#define DLRECON_BWD(KT)                                                                                          \
  backward_tile<scalar_t, KT>(*st, tile, tiles_x, means2d, conics, opac, feat, boxes, tile_start, tile_gauss,  \
                              final_T, last_in, grad_feat, hit, k, width, height, rank.data(), slots.data())
      switch (k) {
        case 4: DLRECON_BWD(4); break;
        case 5: DLRECON_BWD(5); break;
        case 6: DLRECON_BWD(6); break;
        case 7: DLRECON_BWD(7); break;
        default: DLRECON_BWD(0);
      }
#undef DLRECON_BWD
    }
  }

  auto opt = means2d_t.options();
  auto g_means = torch::empty({n, 2}, opt), g_conics = torch::empty({n, 3}, opt), g_opac = torch::empty({n}, opt),
       g_feat = torch::empty({n, k}, opt);
  scalar_t* gm = g_means.data_ptr<scalar_t>();
  scalar_t* gc = g_conics.data_ptr<scalar_t>();
  scalar_t* go = g_opac.data_ptr<scalar_t>();
  scalar_t* gf = g_feat.data_ptr<scalar_t>();
#pragma omp parallel num_threads(num_threads)
  {
    std::vector<scalar_t> sum(G);
#pragma omp for schedule(static)
    for (int64_t g = 0; g < n; ++g) {
      std::fill(sum.begin(), sum.end(), scalar_t(0));
      for (int64_t i = gauss_start[g]; i < gauss_start[g + 1]; ++i) {
        const scalar_t* sl = slots.data() + (size_t)i * G;
        for (int e = 0; e < G; ++e) sum[e] += sl[e];
      }
      gm[2 * g] = sum[0];
      gm[2 * g + 1] = sum[1];
      gc[3 * g] = sum[2];
      gc[3 * g + 1] = sum[3];
      gc[3 * g + 2] = sum[4];
      go[g] = sum[5];
      for (int ch = 0; ch < k; ++ch) gf[(int64_t)g * k + ch] = sum[6 + ch];
    }
  }
  return {g_means, g_conics, g_opac, g_feat};
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics, const torch::Tensor& opac,
                  const torch::Tensor& feat) {
  TORCH_CHECK(means2d.dim() == 2 && means2d.size(1) == 2, "means2d must be [N, 2]");
  const int64_t n = means2d.size(0);
  TORCH_CHECK(conics.sizes() == torch::IntArrayRef({n, 3}), "conics must be [N, 3]");
  TORCH_CHECK(opac.dim() == 1 && opac.size(0) == n, "opacities must be [N]");
  TORCH_CHECK(feat.dim() == 2 && feat.size(0) == n, "features must be [N, K]");
  for (const auto* t : {&means2d, &conics, &opac, &feat}) {
    TORCH_CHECK(t->is_contiguous() && t->device().is_cpu(), "inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->scalar_type() == means2d.scalar_type(), "inputs must share one dtype");
  }
}

// Stable ascending order of the depths (torch.argsort(depths, stable=True)): LSD radix sort on the
// float bits mapped to unsigned integers of the same order (sign bit flipped for positives, all bits
// for negatives), 8 bits a pass, passes whose digit is the same for every key skipped.
template <typename scalar_t, typename key_t>
torch::Tensor depth_order_impl(const torch::Tensor& depths) {
  const int64_t n = depths.numel();
  const scalar_t* d = depths.data_ptr<scalar_t>();
  constexpr int BITS = 8 * sizeof(key_t);
  std::vector<key_t> key(n), key2(n);
  std::vector<int64_t> idx(n), idx2(n);
  for (int64_t i = 0; i < n; ++i) {
    key_t u = 0;  // -0 sorts as +0, a tie as in torch
    if (d[i] != scalar_t(0)) std::memcpy(&u, d + i, sizeof(key_t));
    key[i] = (u >> (BITS - 1)) ? ~u : (u | (key_t(1) << (BITS - 1)));
    idx[i] = i;
  }
  for (int shift = 0; shift < BITS; shift += 8) {
    int64_t count[257] = {0};
    for (int64_t i = 0; i < n; ++i) ++count[((key[i] >> shift) & 255) + 1];
    bool one_digit = false;
    for (int b = 1; b <= 256; ++b) one_digit |= count[b] == n;
    if (one_digit) continue;
    for (int b = 1; b <= 256; ++b) count[b] += count[b - 1];
    for (int64_t i = 0; i < n; ++i) {
      const int64_t dst = count[(key[i] >> shift) & 255]++;
      key2[dst] = key[i];
      idx2[dst] = idx[i];
    }
    key.swap(key2);
    idx.swap(idx2);
  }
  auto out = torch::empty({n}, torch::kInt64);
  std::memcpy(out.data_ptr<int64_t>(), idx.data(), n * sizeof(int64_t));
  return out;
}

}  // namespace

torch::Tensor depth_order(torch::Tensor depths) {
  TORCH_CHECK(depths.dim() == 1 && depths.device().is_cpu(), "depths must be a [N] CPU tensor");
  depths = depths.contiguous();
  if (depths.scalar_type() == torch::kFloat32) return depth_order_impl<float, uint32_t>(depths);
  TORCH_CHECK(depths.scalar_type() == torch::kFloat64, "depths must be float32 or float64");
  return depth_order_impl<double, uint64_t>(depths);
}

std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                             torch::Tensor features, torch::Tensor order, torch::Tensor labels,
                                             int64_t width, int64_t height, bool full, int64_t num_threads) {
  check_inputs(means2d, conics, opacities, features);
  TORCH_CHECK(order.scalar_type() == torch::kInt64 && order.numel() == means2d.size(0), "order must be [N] int64");
  TORCH_CHECK(labels.numel() == 0 || (labels.scalar_type() == torch::kInt64 && labels.numel() == means2d.size(0)),
              "labels must be empty or [N] int64");
  TORCH_CHECK(full || labels.numel() == 0, "label votes need the full forward");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "rasterize_forward", [&] {
    out = forward_impl<scalar_t>(means2d, conics, opacities, features, order.contiguous(), labels.contiguous(),
                                 (int)width, (int)height, full, (int)num_threads);
  });
  return out;
}

std::vector<torch::Tensor> rasterize_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                              torch::Tensor features, torch::Tensor boxes, torch::Tensor tile_start,
                                              torch::Tensor tile_gauss, torch::Tensor gauss_start,
                                              torch::Tensor gauss_pair, torch::Tensor final_T, torch::Tensor last,
                                              torch::Tensor hit, torch::Tensor grad_features, int64_t width,
                                              int64_t height, int64_t num_threads) {
  check_inputs(means2d, conics, opacities, features);
  TORCH_CHECK(grad_features.sizes() == torch::IntArrayRef({height, width, features.size(1)}),
              "grad_features must be [H, W, K]");
  TORCH_CHECK(hit.scalar_type() == torch::kUInt8 && hit.numel() == tile_gauss.numel(), "hit must be [pairs] uint8");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "rasterize_backward", [&] {
    out = backward_impl<scalar_t>(means2d, conics, opacities, features, boxes, tile_start, tile_gauss, gauss_start,
                                  gauss_pair, final_T.contiguous(), last, grad_features.contiguous(), hit, (int)width,
                                  (int)height, (int)num_threads);
  });
  return out;
}

// projection.cpp
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor log_scales, torch::Tensor quats,
                                           torch::Tensor logits, torch::Tensor viewmat, double fx, double fy,
                                           double cx, double cy, int64_t width, int64_t height, double near,
                                           int64_t num_threads);
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor log_scales, torch::Tensor quats,
                                            torch::Tensor logits, torch::Tensor viewmat, double fx, double fy,
                                            double cx, double cy, int64_t width, int64_t height, double near,
                                            torch::Tensor g_means2d, torch::Tensor g_conics, torch::Tensor g_depths,
                                            torch::Tensor g_opacities, int64_t num_threads);

// loss.cpp
std::vector<torch::Tensor> mapping_loss(torch::Tensor color, torch::Tensor depth, torch::Tensor tcolor,
                                        torch::Tensor tdepth, torch::Tensor weight, double lambda_c,
                                        double lambda_ssim, bool need_grad, int64_t num_threads);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // The kernels touch no Python object: let other Python threads run meanwhile.
  m.def("forward", &rasterize_forward, "Rasterize 2D Gaussians (forward)",
        py::call_guard<py::gil_scoped_release>());
  m.def("backward", &rasterize_backward, "Rasterize 2D Gaussians (backward)",
        py::call_guard<py::gil_scoped_release>());
  m.def("project_forward", &project_forward, "EWA projection of 3D Gaussians (forward)",
        py::call_guard<py::gil_scoped_release>());
  m.def("project_backward", &project_backward, "EWA projection of 3D Gaussians (backward)",
        py::call_guard<py::gil_scoped_release>());
  m.def("depth_order", &depth_order, "Stable ascending order of [N] depths (radix sort)",
        py::call_guard<py::gil_scoped_release>());
  m.def("mapping_loss", &mapping_loss, "The mapping loss (L1 + SSIM colour, masked depth) and its gradient",
        py::call_guard<py::gil_scoped_release>());
}
