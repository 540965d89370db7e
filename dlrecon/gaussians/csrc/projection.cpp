// EWA projection of 3D Gaussians to screen-space 2D Gaussians on the CPU, forward
// and hand-written backward; the readable twin is projection.py (torch, autograd)
// and tests hold the two equal. OpenMP over Gaussians; every Gaussian is
// independent except for the viewmat gradient, which each thread sums in double
// and the threads add up at the end (deterministic for a given thread count).
//
// Per Gaussian (W, t: viewmat rotation and translation; q normalised):
//   p = W m + t, z_s = p_z if p_z > near else 1, (x, y) = (p_x, p_y) / z_s
//   J = [[fx/z_s, 0, -fx u_x/z_s], [0, fy/z_s, -fy u_y/z_s]], u = (x, y) clamped to 1.3x the FOV
//   M = J W R(q) diag(exp(log_scales)), cov2d = M M^T + 0.3 I, conic = cov2d^-1
//   means2d = (fx x + cx, fy y + cy), depth = p_z, opacity = sigmoid(logit) (0 behind the near plane)
//   radius = ceil(3 sqrt(largest eigenvalue of cov2d)) (0 behind the near plane)
#include <torch/extension.h>
#include <omp.h>

#include <array>
#include <cmath>
#include <vector>

namespace {

constexpr double LOW_PASS = 0.3;  // keep equal to projection.LOW_PASS

struct Intr {
  double fx, fy, cx, cy, near, lx, hx, ly, hy;  // clamp range of the Jacobian's ray direction
};

Intr make_intr(double fx, double fy, double cx, double cy, int64_t width, int64_t height, double near) {
  const double tan_x = 0.5 * width / fx, tan_y = 0.5 * height / fy;
  return {fx, fy, cx, cy, near, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x,
          -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y};
}

// Rotation matrix (row major) of the unit quaternion (w, x, y, z).
template <typename T>
inline void quat_rot(T w, T x, T y, T z, T R[9]) {
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// Everything the forward computes for one Gaussian, kept for the backward.
template <typename T>
struct Local {
  T p[3], zs, x, y, ux, uy, J[4];  // J00, J02, J11, J12
  T qn[4], qnorm, R[9], s[3], A[6], M[6], a, b, c, det;
  bool valid;
};

template <typename T>
inline void project_one(const T* m, const T* ls, const T* q, const T* W, const Intr& in, Local<T>& L) {
  for (int i = 0; i < 3; ++i) L.p[i] = W[4 * i] * m[0] + W[4 * i + 1] * m[1] + W[4 * i + 2] * m[2] + W[4 * i + 3];
  L.valid = L.p[2] > T(in.near);
  L.zs = L.valid ? L.p[2] : T(1);
  L.x = L.p[0] / L.zs, L.y = L.p[1] / L.zs;
  L.ux = std::min(std::max(L.x, T(in.lx)), T(in.hx));
  L.uy = std::min(std::max(L.y, T(in.ly)), T(in.hy));
  const T fx = T(in.fx), fy = T(in.fy);
  L.J[0] = fx / L.zs, L.J[1] = -fx * L.ux / L.zs, L.J[2] = fy / L.zs, L.J[3] = -fy * L.uy / L.zs;
  // A = J W (2x3)
  for (int j = 0; j < 3; ++j) {
    L.A[j] = L.J[0] * W[j] + L.J[1] * W[8 + j];
    L.A[3 + j] = L.J[2] * W[4 + j] + L.J[3] * W[8 + j];
  }
  const T qq = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  L.qnorm = std::max(qq, T(1e-12));  // torch.nn.functional.normalize's eps
  for (int i = 0; i < 4; ++i) L.qn[i] = q[i] / L.qnorm;
  quat_rot(L.qn[0], L.qn[1], L.qn[2], L.qn[3], L.R);
  for (int j = 0; j < 3; ++j) L.s[j] = std::exp(ls[j]);
  // M = A R diag(s)
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j)
      L.M[3 * r + j] = (L.A[3 * r] * L.R[j] + L.A[3 * r + 1] * L.R[3 + j] + L.A[3 * r + 2] * L.R[6 + j]) * L.s[j];
  L.a = L.M[0] * L.M[0] + L.M[1] * L.M[1] + L.M[2] * L.M[2] + T(LOW_PASS);
  L.b = L.M[0] * L.M[3] + L.M[1] * L.M[4] + L.M[2] * L.M[5];
  L.c = L.M[3] * L.M[3] + L.M[4] * L.M[4] + L.M[5] * L.M[5] + T(LOW_PASS);
  L.det = L.a * L.c - L.b * L.b;
}

template <typename T>
std::vector<torch::Tensor> forward_impl(torch::Tensor means_t, torch::Tensor ls_t, torch::Tensor quats_t,
                                        torch::Tensor logits_t, torch::Tensor viewmat_t, const Intr& in,
                                        int num_threads) {
  const int64_t n = means_t.size(0);
  const T* means = means_t.data_ptr<T>();
  const T* ls = ls_t.data_ptr<T>();
  const T* quats = quats_t.data_ptr<T>();
  const T* logits = logits_t.data_ptr<T>();
  const T* W = viewmat_t.data_ptr<T>();
  auto opt = means_t.options();
  auto means2d_t = torch::empty({n, 2}, opt), conics_t = torch::empty({n, 3}, opt), depths_t = torch::empty({n}, opt),
       opac_t = torch::empty({n}, opt);
  auto radii_t = torch::empty({n}, torch::dtype(torch::kInt64));
  T* means2d = means2d_t.data_ptr<T>();
  T* conics = conics_t.data_ptr<T>();
  T* depths = depths_t.data_ptr<T>();
  T* opac = opac_t.data_ptr<T>();
  int64_t* radii = radii_t.data_ptr<int64_t>();
#pragma omp parallel for schedule(static) num_threads(num_threads)
  for (int64_t g = 0; g < n; ++g) {
    Local<T> L;
    project_one(means + 3 * g, ls + 3 * g, quats + 4 * g, W, in, L);
    conics[3 * g] = L.c / L.det, conics[3 * g + 1] = -L.b / L.det, conics[3 * g + 2] = L.a / L.det;
    means2d[2 * g] = T(in.fx) * L.x + T(in.cx), means2d[2 * g + 1] = T(in.fy) * L.y + T(in.cy);
    depths[g] = L.p[2];
    opac[g] = L.valid ? T(1) / (T(1) + std::exp(-logits[g])) : T(0);
    const T mid = T(0.5) * (L.a + L.c);
    const T lam = mid + std::sqrt(std::max(mid * mid - L.det, T(0.1)));
    radii[g] = L.valid ? (int64_t)std::ceil(T(3) * std::sqrt(lam)) : 0;
  }
  return {means2d_t, conics_t, depths_t, opac_t, radii_t};
}

template <typename T>
std::vector<torch::Tensor> backward_impl(torch::Tensor means_t, torch::Tensor ls_t, torch::Tensor quats_t,
                                         torch::Tensor logits_t, torch::Tensor viewmat_t, const Intr& in,
                                         torch::Tensor g_means2d_t, torch::Tensor g_conics_t,
                                         torch::Tensor g_depths_t, torch::Tensor g_opac_t, int num_threads) {
  const int64_t n = means_t.size(0);
  const T* means = means_t.data_ptr<T>();
  const T* ls = ls_t.data_ptr<T>();
  const T* quats = quats_t.data_ptr<T>();
  const T* logits = logits_t.data_ptr<T>();
  const T* W = viewmat_t.data_ptr<T>();
  const T* gm2 = g_means2d_t.data_ptr<T>();
  const T* gcon = g_conics_t.data_ptr<T>();
  const T* gdep = g_depths_t.data_ptr<T>();
  const T* gop = g_opac_t.data_ptr<T>();
  auto opt = means_t.options();
  auto g_means_t = torch::empty({n, 3}, opt), g_ls_t = torch::empty({n, 3}, opt), g_quats_t = torch::empty({n, 4}, opt),
       g_logits_t = torch::empty({n}, opt);
  T* g_means = g_means_t.data_ptr<T>();
  T* g_ls = g_ls_t.data_ptr<T>();
  T* g_quats = g_quats_t.data_ptr<T>();
  T* g_logits = g_logits_t.data_ptr<T>();
  const int nt = std::max(1, num_threads);
  std::vector<std::array<double, 16>> g_view(nt);  // per thread, padded apart by their size (128 bytes)
  const T fx = T(in.fx), fy = T(in.fy);
#pragma omp parallel num_threads(nt)
  {
    std::array<double, 12> gv{};  // dL/dviewmat[:3, :4], row major
#pragma omp for schedule(static)
    for (int64_t g = 0; g < n; ++g) {
      // no incoming gradient (a Gaussian the view does not show): every outgoing one is zero, skip the chain
      if (gm2[2 * g] == T(0) && gm2[2 * g + 1] == T(0) && gcon[3 * g] == T(0) && gcon[3 * g + 1] == T(0) &&
          gcon[3 * g + 2] == T(0) && gdep[g] == T(0) && gop[g] == T(0)) {
        for (int j = 0; j < 3; ++j) g_means[3 * g + j] = T(0), g_ls[3 * g + j] = T(0);
        for (int j = 0; j < 4; ++j) g_quats[4 * g + j] = T(0);
        g_logits[g] = T(0);
        continue;
      }
      Local<T> L;
      const T* m = means + 3 * g;
      project_one(m, ls + 3 * g, quats + 4 * g, W, in, L);
      // conic = (c, -b, a) / det
      const T gA = gcon[3 * g], gB = gcon[3 * g + 1], gC = gcon[3 * g + 2];
      const T id = T(1) / L.det, id2 = id * id;
      const T a = L.a, b = L.b, c = L.c;
      const T da = -gA * c * c * id2 + gB * b * c * id2 + gC * (id - a * c * id2);
      const T db = T(2) * b * id2 * (gA * c + gC * a) - gB * (id + T(2) * b * b * id2);
      const T dc = gA * (id - c * a * id2) + gB * b * a * id2 - gC * a * a * id2;
      T dM[6];
      for (int j = 0; j < 3; ++j) {
        dM[j] = T(2) * da * L.M[j] + db * L.M[3 + j];
        dM[3 + j] = T(2) * dc * L.M[3 + j] + db * L.M[j];
      }
      // M = A B with B = R diag(s): dA = dM B^T, dB = A^T dM
      T dA[6], dR[9], dls[3] = {0, 0, 0};
      for (int r = 0; r < 2; ++r)
        for (int i = 0; i < 3; ++i)
          dA[3 * r + i] = dM[3 * r] * L.R[3 * i] * L.s[0] + dM[3 * r + 1] * L.R[3 * i + 1] * L.s[1] +
                          dM[3 * r + 2] * L.R[3 * i + 2] * L.s[2];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          const T dB = L.A[i] * dM[j] + L.A[3 + i] * dM[3 + j];
          dR[3 * i + j] = dB * L.s[j];
          dls[j] += dB * L.R[3 * i + j];
        }
      for (int j = 0; j < 3; ++j) g_ls[3 * g + j] = dls[j] * L.s[j];
      // quaternion: through R(q_n) and the normalisation
      {
        const T w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
        T dq[4];
        dq[0] = T(2) * (-z * dR[1] + y * dR[2] + z * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
        dq[1] = T(2) * (y * dR[1] + z * dR[2] + y * dR[3] - T(2) * x * dR[4] - w * dR[5] + z * dR[6] + w * dR[7] -
                        T(2) * x * dR[8]);
        dq[2] = T(2) * (-T(2) * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + z * dR[5] - w * dR[6] + z * dR[7] -
                        T(2) * y * dR[8]);
        dq[3] = T(2) * (-T(2) * z * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - T(2) * z * dR[4] + y * dR[5] +
                        x * dR[6] + y * dR[7]);
        const T dot = L.qn[0] * dq[0] + L.qn[1] * dq[1] + L.qn[2] * dq[2] + L.qn[3] * dq[3];
        const bool clamped = !(L.qnorm > T(1e-12)) || L.qnorm != L.qnorm;
        for (int i = 0; i < 4; ++i)
          g_quats[4 * g + i] = clamped ? dq[i] / L.qnorm : (dq[i] - L.qn[i] * dot) / L.qnorm;
      }
      // A = J W: dJ = dA W^T (only the 4 non-zero entries), dW += J^T dA
      const T dJ00 = dA[0] * W[0] + dA[1] * W[1] + dA[2] * W[2];
      const T dJ02 = dA[0] * W[8] + dA[1] * W[9] + dA[2] * W[10];
      const T dJ11 = dA[3] * W[4] + dA[4] * W[5] + dA[5] * W[6];
      const T dJ12 = dA[3] * W[8] + dA[4] * W[9] + dA[5] * W[10];
      for (int j = 0; j < 3; ++j) {
        gv[j] += (double)(L.J[0] * dA[j]);
        gv[4 + j] += (double)(L.J[2] * dA[3 + j]);
        gv[8 + j] += (double)(L.J[1] * dA[j] + L.J[3] * dA[3 + j]);
      }
      const T zs = L.zs, izs = T(1) / zs, izs2 = izs * izs;
      T dzs = -dJ00 * fx * izs2 + dJ02 * fx * L.ux * izs2 - dJ11 * fy * izs2 + dJ12 * fy * L.uy * izs2;
      T dx = (L.x >= T(in.lx) && L.x <= T(in.hx)) ? -dJ02 * fx * izs : T(0);
      T dy = (L.y >= T(in.ly) && L.y <= T(in.hy)) ? -dJ12 * fy * izs : T(0);
      dx += gm2[2 * g] * fx;
      dy += gm2[2 * g + 1] * fy;
      dzs += -(dx * L.p[0] + dy * L.p[1]) * izs2;
      T dp[3] = {dx * izs, dy * izs, (L.valid ? dzs : T(0)) + gdep[g]};
      for (int j = 0; j < 3; ++j) g_means[3 * g + j] = W[j] * dp[0] + W[4 + j] * dp[1] + W[8 + j] * dp[2];
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) gv[4 * i + j] += (double)(dp[i] * m[j]);
        gv[4 * i + 3] += (double)dp[i];
      }
      const T sg = T(1) / (T(1) + std::exp(-logits[g]));
      g_logits[g] = L.valid ? gop[g] * sg * (T(1) - sg) : T(0);
    }
    const int tid = omp_get_thread_num();
    for (int i = 0; i < 12; ++i) g_view[tid][i] = gv[i];
  }
  auto g_view_t = torch::zeros({4, 4}, opt);
  T* gvo = g_view_t.data_ptr<T>();
  for (int i = 0; i < 12; ++i) {
    double s = 0;
    for (int t = 0; t < nt; ++t) s += g_view[t][i];
    gvo[i] = T(s);
  }
  return {g_means_t, g_ls_t, g_quats_t, g_logits_t, g_view_t};
}

void check(const torch::Tensor& means, const torch::Tensor& ls, const torch::Tensor& quats,
           const torch::Tensor& logits, const torch::Tensor& viewmat) {
  const int64_t n = means.size(0);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must be [N, 3]");
  TORCH_CHECK(ls.sizes() == torch::IntArrayRef({n, 3}), "log_scales must be [N, 3]");
  TORCH_CHECK(quats.sizes() == torch::IntArrayRef({n, 4}), "quats must be [N, 4]");
  TORCH_CHECK(logits.dim() == 1 && logits.size(0) == n, "opacity_logits must be [N]");
  TORCH_CHECK(viewmat.sizes() == torch::IntArrayRef({4, 4}), "viewmat must be [4, 4]");
  for (const auto* t : {&means, &ls, &quats, &logits, &viewmat}) {
    TORCH_CHECK(t->is_contiguous() && t->device().is_cpu(), "inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "inputs must share one dtype");
  }
}

}  // namespace

std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor log_scales, torch::Tensor quats,
                                           torch::Tensor logits, torch::Tensor viewmat, double fx, double fy,
                                           double cx, double cy, int64_t width, int64_t height, double near,
                                           int64_t num_threads) {
  check(means, log_scales, quats, logits, viewmat);
  const Intr in = make_intr(fx, fy, cx, cy, width, height, near);
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    out = forward_impl<scalar_t>(means, log_scales, quats, logits, viewmat, in, (int)num_threads);
  });
  return out;
}

std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor log_scales, torch::Tensor quats,
                                            torch::Tensor logits, torch::Tensor viewmat, double fx, double fy,
                                            double cx, double cy, int64_t width, int64_t height, double near,
                                            torch::Tensor g_means2d, torch::Tensor g_conics, torch::Tensor g_depths,
                                            torch::Tensor g_opacities, int64_t num_threads) {
  check(means, log_scales, quats, logits, viewmat);
  const int64_t n = means.size(0);
  TORCH_CHECK(g_means2d.sizes() == torch::IntArrayRef({n, 2}) && g_conics.sizes() == torch::IntArrayRef({n, 3}) &&
                  g_depths.numel() == n && g_opacities.numel() == n,
              "projection gradients have the wrong shapes");
  const Intr in = make_intr(fx, fy, cx, cy, width, height, near);
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    out = backward_impl<scalar_t>(means, log_scales, quats, logits, viewmat, in, g_means2d.contiguous(),
                                  g_conics.contiguous(), g_depths.contiguous(), g_opacities.contiguous(),
                                  (int)num_threads);
  });
  return out;
}
