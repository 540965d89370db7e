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
#include <utility>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double ALPHA_MAX = 0.99;
constexpr double T_MIN = 1e-4;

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
                   const int64_t* order, int64_t n, int width, int height) {
  Bins bins;
  bins.tiles_x = (width + TILE - 1) / TILE;
  bins.tiles_y = (height + TILE - 1) / TILE;
  const int64_t ntiles = (int64_t)bins.tiles_x * bins.tiles_y;
  bins.boxes.resize(n);
  std::vector<int64_t> count(ntiles + 1, 0);
  bins.gauss_start.assign(n + 1, 0);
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
    if (box.x0 <= box.x1) {
      const int tx0 = box.x0 / TILE, tx1 = box.x1 / TILE, ty0 = box.y0 / TILE, ty1 = box.y1 / TILE;
      for (int ty = ty0; ty <= ty1; ++ty)
        for (int tx = tx0; tx <= tx1; ++tx) count[(int64_t)ty * bins.tiles_x + tx + 1]++;
      bins.gauss_start[g + 1] = (int64_t)(tx1 - tx0 + 1) * (ty1 - ty0 + 1);
    }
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

// Below this power, o exp(power) < 1/255 for sure (margin 1e-3 >> rounding): skip the exp.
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

template <typename scalar_t>
std::vector<torch::Tensor> forward_impl(torch::Tensor means2d_t, torch::Tensor conics_t, torch::Tensor opac_t,
                                        torch::Tensor feat_t, torch::Tensor order_t, torch::Tensor labels_t,
                                        int width, int height, int num_threads) {
  const int64_t n = means2d_t.size(0);
  const int k = (int)feat_t.size(1);
  const scalar_t* means2d = means2d_t.data_ptr<scalar_t>();
  const scalar_t* conics = conics_t.data_ptr<scalar_t>();
  const scalar_t* opac = opac_t.data_ptr<scalar_t>();
  const scalar_t* feat = feat_t.data_ptr<scalar_t>();
  const bool vote = labels_t.numel() > 0;
  const int64_t* labels = vote ? labels_t.data_ptr<int64_t>() : nullptr;

  Bins bins = bin_gaussians<scalar_t>(means2d, conics, opac, order_t.data_ptr<int64_t>(), n, width, height);
  const int64_t ntiles = (int64_t)bins.tiles_x * bins.tiles_y;
  const int64_t pairs = bins.tile_start[ntiles];

  auto fopt = feat_t.options();
  auto out_feat_t = torch::zeros({height, width, k}, fopt);
  auto out_t_t = torch::ones({height, width}, fopt);
  auto last_t = torch::full({height, width}, -1, torch::dtype(torch::kInt32));
  auto ncon_t = torch::zeros({height, width}, torch::dtype(torch::kInt32));
  auto top_t = torch::full({height, width}, -1, torch::dtype(torch::kInt64));
  auto label_t = torch::zeros({vote ? height : 0, vote ? width : 0}, torch::dtype(torch::kInt64));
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
    std::vector<scalar_t> T(TILE_PIX), acc(TILE_PIX * k), topw(TILE_PIX);
    std::vector<int32_t> last(TILE_PIX), ncon(TILE_PIX), top(TILE_PIX);
    std::vector<uint8_t> done(TILE_PIX);
    std::vector<std::vector<std::pair<int64_t, scalar_t>>> votes(vote ? TILE_PIX : 0);
#pragma omp for schedule(dynamic, 1)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
      const int px0 = (int)(tile % bins.tiles_x) * TILE, py0 = (int)(tile / bins.tiles_x) * TILE;
      const int tw = std::min(TILE, width - px0), th = std::min(TILE, height - py0);
      std::fill(T.begin(), T.end(), scalar_t(1));
      std::fill(acc.begin(), acc.end(), scalar_t(0));
      std::fill(topw.begin(), topw.end(), scalar_t(0));
      std::fill(last.begin(), last.end(), -1);
      std::fill(ncon.begin(), ncon.end(), 0);
      std::fill(top.begin(), top.end(), -1);
      std::fill(done.begin(), done.end(), 0);
      for (auto& v : votes) v.clear();
      int alive = tw * th;
      const int64_t s0 = bins.tile_start[tile], s1 = bins.tile_start[tile + 1];
      for (int64_t s = s0; s < s1 && alive > 0; ++s) {
        const int32_t g = bins.tile_gauss[s];
        int x0, x1, y0, y1;
        if (!clip(bins.boxes[g], px0, py0, width, height, x0, x1, y0, y1)) continue;
        const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
        const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2], o = opac[g];
        const scalar_t* f = feat + (int64_t)g * k;
        const scalar_t pmin = power_floor<scalar_t>(o);
        const int j = (int)(s - s0);
        bool any = false;
        for (int y = y0; y <= y1; ++y) {
          const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
          const int row = (y - py0) * TILE - px0;
          for (int x = x0; x <= x1; ++x) {
            const int p = row + x;
            if (done[p]) continue;
            const scalar_t dx = mx - (scalar_t(x) + scalar_t(0.5));
            const scalar_t power = scalar_t(-0.5) * (a * dx * dx + c * dy * dy) - b * dx * dy;
            if (power > 0 || power < pmin) continue;
            const scalar_t alpha = std::min(scalar_t(ALPHA_MAX), o * std::exp(power));
            if (alpha < scalar_t(ALPHA_MIN)) continue;
            const scalar_t test_T = T[p] * (scalar_t(1) - alpha);
            if (test_T < scalar_t(T_MIN)) {
              done[p] = 1;
              --alive;
              continue;
            }
            const scalar_t w = alpha * T[p];
            scalar_t* __restrict__ ap = acc.data() + p * k;
            for (int ch = 0; ch < k; ++ch) ap[ch] += w * f[ch];
            T[p] = test_T;
            last[p] = j;
            ncon[p]++;
            if (w > topw[p]) {
              topw[p] = w;
              top[p] = g;
            }
            if (vote) {  // few distinct labels per pixel: a linear scan beats sorting
              auto& v = votes[p];
              const int64_t lab = labels[g];
              auto it = std::find_if(v.begin(), v.end(), [lab](const auto& e) { return e.first == lab; });
              if (it == v.end()) v.emplace_back(lab, w);
              else it->second += w;
            }
            any = true;
          }
        }
        if (any) hit[s] = 1;
      }
      for (int ly = 0; ly < th; ++ly)
        for (int lx = 0; lx < tw; ++lx) {
          const int p = ly * TILE + lx;
          const int64_t q = (int64_t)(py0 + ly) * width + (px0 + lx);
          for (int ch = 0; ch < k; ++ch) out_feat[q * k + ch] = acc[p * k + ch];
          out_T[q] = T[p];
          out_last[q] = last[p];
          out_ncon[q] = ncon[p];
          out_top[q] = top[p];
          if (vote) {
            // Label with the largest summed weight; ties go to the smaller label; 0 if none.
            int64_t best = 0;
            scalar_t best_w = 0;
            for (const auto& e : votes[p])
              if (e.second > best_w || (e.second == best_w && best_w > 0 && e.first < best)) {
                best_w = e.second;
                best = e.first;
              }
            out_label[q] = best;
          }
        }
    }
  }

  // visible[g]: some pair of g contributed to a pixel
  auto visible_t = torch::zeros({n}, torch::dtype(torch::kBool));
  bool* visible = visible_t.data_ptr<bool>();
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
          to_tensor(bins.gauss_pair, torch::kInt64)};
}

template <typename scalar_t>
std::vector<torch::Tensor> backward_impl(torch::Tensor means2d_t, torch::Tensor conics_t, torch::Tensor opac_t,
                                         torch::Tensor feat_t, torch::Tensor boxes_t, torch::Tensor tile_start_t,
                                         torch::Tensor tile_gauss_t, torch::Tensor gauss_start_t,
                                         torch::Tensor gauss_pair_t, torch::Tensor final_T_t, torch::Tensor last_t,
                                         torch::Tensor grad_feat_t, int width, int height, int num_threads) {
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
  const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
  const int64_t ntiles = (int64_t)tiles_x * tiles_y;
  const int64_t pairs = tile_start[ntiles];
  std::vector<scalar_t> slots((size_t)pairs * G, scalar_t(0));

#pragma omp parallel num_threads(num_threads)
  {
    std::vector<scalar_t> T(TILE_PIX), last_alpha(TILE_PIX), accum(TILE_PIX * k), last_f(TILE_PIX * k),
        dL(TILE_PIX * k), gsum(G);
    std::vector<int32_t> last(TILE_PIX);
#pragma omp for schedule(dynamic, 1)
    for (int64_t tile = 0; tile < ntiles; ++tile) {
      const int px0 = (int)(tile % tiles_x) * TILE, py0 = (int)(tile / tiles_x) * TILE;
      const int tw = std::min(TILE, width - px0), th = std::min(TILE, height - py0);
      std::fill(last.begin(), last.end(), -1);
      std::fill(last_alpha.begin(), last_alpha.end(), scalar_t(0));
      std::fill(accum.begin(), accum.end(), scalar_t(0));
      std::fill(last_f.begin(), last_f.end(), scalar_t(0));
      std::fill(dL.begin(), dL.end(), scalar_t(0));
      int max_last = -1;
      for (int ly = 0; ly < th; ++ly)
        for (int lx = 0; lx < tw; ++lx) {
          const int p = ly * TILE + lx;
          const int64_t q = (int64_t)(py0 + ly) * width + (px0 + lx);
          T[p] = final_T[q];
          last[p] = last_in[q];
          max_last = std::max(max_last, last[p]);
          for (int ch = 0; ch < k; ++ch) dL[p * k + ch] = grad_feat[q * k + ch];
        }
      const int64_t s0 = tile_start[tile];
      for (int j = max_last; j >= 0; --j) {
        const int64_t s = s0 + j;
        const int32_t g = tile_gauss[s];
        int x0, x1, y0, y1;
        if (!clip(boxes[g], px0, py0, width, height, x0, x1, y0, y1)) continue;
        const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
        const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2], o = opac[g];
        const scalar_t* f = feat + (int64_t)g * k;
        const scalar_t pmin = power_floor<scalar_t>(o);
        std::fill(gsum.begin(), gsum.end(), scalar_t(0));
        bool any = false;
        for (int y = y0; y <= y1; ++y) {
          const scalar_t dy = my - (scalar_t(y) + scalar_t(0.5));
          const int row = (y - py0) * TILE - px0;
          for (int x = x0; x <= x1; ++x) {
            const int p = row + x;
            if (j > last[p]) continue;
            const scalar_t dx = mx - (scalar_t(x) + scalar_t(0.5));
            const scalar_t power = scalar_t(-0.5) * (a * dx * dx + c * dy * dy) - b * dx * dy;
            if (power > 0 || power < pmin) continue;
            const scalar_t G_ = std::exp(power);
            const scalar_t raw = o * G_;
            const scalar_t alpha = std::min(scalar_t(ALPHA_MAX), raw);
            if (alpha < scalar_t(ALPHA_MIN)) continue;
            any = true;
            T[p] = T[p] / (scalar_t(1) - alpha);  // transmittance in front of g
            const scalar_t w = alpha * T[p];
            scalar_t dL_dalpha = 0;
            scalar_t* __restrict__ accp = accum.data() + p * k;
            scalar_t* __restrict__ lfp = last_f.data() + p * k;
            const scalar_t* __restrict__ dlp = dL.data() + p * k;
            const scalar_t la = last_alpha[p];
            for (int ch = 0; ch < k; ++ch) {
              // accum: what the Gaussians behind g add, relative to T just behind g
              accp[ch] = la * lfp[ch] + (scalar_t(1) - la) * accp[ch];
              lfp[ch] = f[ch];
              dL_dalpha += (f[ch] - accp[ch]) * dlp[ch];
              gsum[6 + ch] += w * dlp[ch];
            }
            dL_dalpha *= T[p];
            last_alpha[p] = alpha;
            if (raw <= scalar_t(ALPHA_MAX)) {  // clamped alpha has no gradient
              const scalar_t dL_dpower = dL_dalpha * raw;
              gsum[0] += dL_dpower * (-a * dx - b * dy);
              gsum[1] += dL_dpower * (-c * dy - b * dx);
              gsum[2] += dL_dpower * scalar_t(-0.5) * dx * dx;
              gsum[3] += dL_dpower * (-dx * dy);
              gsum[4] += dL_dpower * scalar_t(-0.5) * dy * dy;
              gsum[5] += dL_dalpha * G_;
            }
          }
        }
        if (any) std::copy(gsum.begin(), gsum.end(), slots.begin() + (size_t)s * G);
      }
    }
  }

  auto opt = means2d_t.options();
  auto g_means = torch::zeros({n, 2}, opt), g_conics = torch::zeros({n, 3}, opt), g_opac = torch::zeros({n}, opt),
       g_feat = torch::zeros({n, k}, opt);
  scalar_t* gm = g_means.data_ptr<scalar_t>();
  scalar_t* gc = g_conics.data_ptr<scalar_t>();
  scalar_t* go = g_opac.data_ptr<scalar_t>();
  scalar_t* gf = g_feat.data_ptr<scalar_t>();
#pragma omp parallel for schedule(static) num_threads(num_threads)
  for (int64_t g = 0; g < n; ++g) {
    std::vector<scalar_t> sum(G, scalar_t(0));
    for (int64_t i = gauss_start[g]; i < gauss_start[g + 1]; ++i) {
      const scalar_t* sl = slots.data() + (size_t)gauss_pair[i] * G;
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

}  // namespace

std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                             torch::Tensor features, torch::Tensor order, torch::Tensor labels,
                                             int64_t width, int64_t height, int64_t num_threads) {
  check_inputs(means2d, conics, opacities, features);
  TORCH_CHECK(order.scalar_type() == torch::kInt64 && order.numel() == means2d.size(0), "order must be [N] int64");
  TORCH_CHECK(labels.numel() == 0 || (labels.scalar_type() == torch::kInt64 && labels.numel() == means2d.size(0)),
              "labels must be empty or [N] int64");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "rasterize_forward", [&] {
    out = forward_impl<scalar_t>(means2d, conics, opacities, features, order.contiguous(), labels.contiguous(),
                                 (int)width, (int)height, (int)num_threads);
  });
  return out;
}

std::vector<torch::Tensor> rasterize_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities,
                                              torch::Tensor features, torch::Tensor boxes, torch::Tensor tile_start,
                                              torch::Tensor tile_gauss, torch::Tensor gauss_start,
                                              torch::Tensor gauss_pair, torch::Tensor final_T, torch::Tensor last,
                                              torch::Tensor grad_features, int64_t width, int64_t height,
                                              int64_t num_threads) {
  check_inputs(means2d, conics, opacities, features);
  TORCH_CHECK(grad_features.sizes() == torch::IntArrayRef({height, width, features.size(1)}),
              "grad_features must be [H, W, K]");
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "rasterize_backward", [&] {
    out = backward_impl<scalar_t>(means2d, conics, opacities, features, boxes, tile_start, tile_gauss, gauss_start,
                                  gauss_pair, final_T.contiguous(), last, grad_features.contiguous(), (int)width,
                                  (int)height, (int)num_threads);
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // The kernels touch no Python object: let other Python threads run meanwhile.
  m.def("forward", &rasterize_forward, "Rasterize 2D Gaussians (forward)",
        py::call_guard<py::gil_scoped_release>());
  m.def("backward", &rasterize_backward, "Rasterize 2D Gaussians (backward)",
        py::call_guard<py::gil_scoped_release>());
}
