// The per-pixel work of the dense bundle adjustment (tracking/ba.py) in one pass per edge: the
// projection of a source keyframe's grid pixels into the target keyframe, the robust cost, and the
// linearisation (J_j^T W J_j, J_j^T W r, the depth block and the pose-depth coupling). The readable
// twin is ba.py's torch code (reproject / add_jacobians / _linearize_torch); tests hold the two equal.
//
// Per edge e = (i, j) with T_ji = [R | t] and pixel p (ray r = (x, y, 1), inverse depth d = d_i(p)):
//   q = R r + t d, valid = q_z > 1e-6 max(|d|, 1e-9) and q_z > 0 and d > 0, iz = 1 / q_z (1 if not valid)
//   X = q_x iz, Y = q_y iz, uv = (fx X + cx, fy Y + cy), valid &= uv finite
//   res = target - uv (0 if not valid), s2 = |res|^2, w = weight valid
//   cost += w c^2 / 2 log1p(s2 / c^2);  IRLS weight a = w / (1 + s2 / c^2)
//   J_j rows (d uv / d xi_j, left update): u: [fx d iz, 0, -fx d iz X, -fx X Y, fx (1 + X^2), -fx Y]
//                                          v: [0, fy d iz, -fy d iz Y, -fy (1 + Y^2), fy X Y, fy X]
//   J_d = (fx iz (t_x - X t_z), fy iz (t_y - Y t_z))
//   H_e += a J_j^T J_j, v_e += a J_j^T res, C_i(p) += a J_d^T J_d, g_i(p) += a J_d^T res,
//   Q_e(p) = a J_j^T J_d (the coupling with pose j) and J_i^T a J_d = -Ad(T_ji)^T Q_e(p) (with pose i)
// Pixel values are computed in the tensors' scalar type; sums over pixels are double. One OpenMP
// thread per source keyframe, its edges in index order: the result does not depend on the thread count.
#include <torch/extension.h>
#include <omp.h>

#include <cmath>
#include <vector>

namespace {

struct Cam {
  double fx, fy, cx, cy;
};

template <typename T>
struct Proj {
  T X, Y, iz, ru, rv;
  bool valid;
};

template <typename T>
inline Proj<T> project(const T R[9], const T t[3], const T* ray, T d, const T* target, const Cam& c) {
  const T qx = R[0] * ray[0] + R[1] * ray[1] + R[2] * ray[2] + t[0] * d;
  const T qy = R[3] * ray[0] + R[4] * ray[1] + R[5] * ray[2] + t[1] * d;
  const T qz = R[6] * ray[0] + R[7] * ray[1] + R[8] * ray[2] + t[2] * d;
  Proj<T> p;
  const T ad = std::max(std::abs(d), T(1e-9));
  p.valid = (qz > T(1e-6) * ad) && (qz > T(0)) && (d > T(0));
  p.iz = p.valid ? T(1) / qz : T(1);
  p.X = qx * p.iz, p.Y = qy * p.iz;
  const T u = T(c.fx) * p.X + T(c.cx), v = T(c.fy) * p.Y + T(c.cy);
  p.valid = p.valid && std::isfinite(u) && std::isfinite(v);
  p.ru = p.valid ? target[0] - u : T(0);
  p.rv = p.valid ? target[1] - v : T(0);
  return p;
}

// The upper triangle h [21] (row by row) and b [6] of a 6x6 normal system -> the full H [36] and v [6].
inline void store_normal(const double h[21], const double b[6], double* H, double* v) {
  int n = 0;
  for (int r = 0; r < 6; ++r) {
    v[r] = b[r];
    for (int c = r; c < 6; ++c, ++n) H[6 * r + c] = H[6 * c + r] = h[n];
  }
}

template <typename T>
inline void edge_pose(const double* Rt, T R[9], T t[3]) {
  for (int k = 0; k < 9; ++k) R[k] = T(Rt[k]);
  for (int k = 0; k < 3; ++k) t[k] = T(Rt[9 + k]);
}

void check(const torch::Tensor& Rt, const torch::Tensor& disps, const torch::Tensor& ii, const torch::Tensor& rays,
           const torch::Tensor& targets, const torch::Tensor& weights) {
  const int64_t E = Rt.size(0), P = disps.size(1);
  TORCH_CHECK(Rt.dtype() == torch::kFloat64 && Rt.dim() == 2 && Rt.size(1) == 12, "Rt: [E, 12] float64");
  TORCH_CHECK(ii.dtype() == torch::kInt64 && ii.numel() == E, "ii: [E] int64");
  TORCH_CHECK(rays.size(0) == P && rays.size(1) == 3, "rays: [P, 3]");
  TORCH_CHECK(targets.size(0) == E && targets.size(1) == P && targets.size(2) == 2, "targets: [E, P, 2]");
  TORCH_CHECK(weights.size(0) == E && weights.size(1) == P, "weights: [E, P]");
  for (const auto* x : {&disps, &rays, &targets, &weights})
    TORCH_CHECK(x->dtype() == disps.dtype() && x->is_contiguous() && x->device().is_cpu(),
                "disps, rays, targets, weights: one dtype, contiguous, on the CPU");
  TORCH_CHECK(Rt.is_contiguous() && ii.is_contiguous(), "Rt and ii contiguous");
  auto idx = ii.data_ptr<int64_t>();
  for (int64_t e = 0; e < E; ++e) TORCH_CHECK(idx[e] >= 0 && idx[e] < disps.size(0), "ii out of range");
}

template <typename T>
void cost_impl(const double* rt, const T* D, const int64_t* idx, const T* ray, const T* tg, const T* wt, int64_t E,
               int64_t P, const Cam& cam, double width, int64_t threads, double* out) {
  const T c2 = T(width * width);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (int64_t e = 0; e < E; ++e) {
    T R[9], t[3];
    edge_pose(rt + 12 * e, R, t);
    const T* d = D + idx[e] * P;
    double cost = 0, wr = 0, ws = 0;
    for (int64_t p = 0; p < P; ++p) {
      const Proj<T> q = project(R, t, ray + 3 * p, d[p], tg + (e * P + p) * 2, cam);
      const T w = q.valid ? wt[e * P + p] : T(0);
      const T s2 = q.ru * q.ru + q.rv * q.rv;
      cost += double(w * (T(0.5) * c2) * std::log1p(s2 / c2));
      wr += double(w * s2);
      ws += double(w);
    }
    out[3 * e] = cost, out[3 * e + 1] = wr, out[3 * e + 2] = ws;
  }
}

// Edge e's terms, written into its source keyframe k = ii[e]'s rows: C[k], g[k] [P] and the coupling
// rows Yp[k] [P, 6S] (slot 0: J_i^T W J_d = -Ad(T_ji)^T Q, slot s_e: Q); H[e] [36] and v[e] [6].
template <typename T>
void linearize_edge(const double* rt, const T* d, const T* ray, const T* tg, const T* wt, int64_t P, int64_t S,
                    int64_t slot, const Cam& cam, T c2, double* Hp, double* vp, T* Ck, T* gk, T* Yk) {
  T R[9], t[3];
  edge_pose(rt, R, t);
  const T fxT = T(cam.fx), fyT = T(cam.fy);
  double h[21] = {0}, b[6] = {0};
  for (int64_t p = 0; p < P; ++p) {
    const Proj<T> q = project(R, t, ray + 3 * p, d[p], tg + p * 2, cam);
    if (!q.valid) continue;
    const T a = wt[p] / (T(1) + (q.ru * q.ru + q.rv * q.rv) / c2);
    const T diz = d[p] * q.iz, XY = q.X * q.Y;
    const T ju[6] = {fxT * diz, T(0), -fxT * diz * q.X, -fxT * XY, fxT * (T(1) + q.X * q.X), -fxT * q.Y};
    const T jv[6] = {T(0), fyT * diz, -fyT * diz * q.Y, -fyT * (T(1) + q.Y * q.Y), fyT * XY, fyT * q.X};
    const T du = fxT * q.iz * (t[0] - q.X * t[2]), dv = fyT * q.iz * (t[1] - q.Y * t[2]);
    Ck[p] += a * (du * du + dv * dv);
    gk[p] += a * (du * q.ru + dv * q.rv);
    T Q[6];
    int n = 0;
    for (int r = 0; r < 6; ++r) {
      const T au = a * ju[r], av = a * jv[r];
      Q[r] = au * du + av * dv;
      b[r] += double(au * q.ru + av * q.rv);
      for (int c = r; c < 6; ++c) h[n++] += double(au * ju[c] + av * jv[c]);
    }
    T* y = Yk + p * 6 * S;
    for (int r = 0; r < 6; ++r) y[6 * slot + r] = Q[r];
    // Ad = [[R, [t]x R], [0, R]]: -(Q^T Ad) = -(Q_a^T R, (Q_a^T [t]x + Q_b^T) R), Q = (Q_a, Q_b)
    const T m[3] = {Q[3] + Q[1] * t[2] - Q[2] * t[1], Q[4] + Q[2] * t[0] - Q[0] * t[2],
                    Q[5] + Q[0] * t[1] - Q[1] * t[0]};  // (Q_a^T [t]x + Q_b^T)^T = Q_b - [t]x Q_a
    for (int c = 0; c < 3; ++c) {
      y[c] -= Q[0] * R[c] + Q[1] * R[3 + c] + Q[2] * R[6 + c];
      y[3 + c] -= m[0] * R[c] + m[1] * R[3 + c] + m[2] * R[6 + c];
    }
  }
  store_normal(h, b, Hp, vp);
}

template <typename T>
void linearize_impl(const double* rt, const T* D, const int64_t* idx, const int64_t* slots, const T* ray,
                    const T* tg, const T* wt, int64_t K, int64_t E, int64_t P, int64_t S, const Cam& cam,
                    double width, int64_t threads, double* Hp, double* vp, T* Cp, T* gp, T* Yp) {
  std::vector<std::vector<int64_t>> edges(K);  // each keyframe's edges in index order: one thread per keyframe
  for (int64_t e = 0; e < E; ++e) edges[idx[e]].push_back(e);
  const T c2 = T(width * width);
#pragma omp parallel for schedule(dynamic) num_threads(threads)
  for (int64_t k = 0; k < K; ++k)
    for (int64_t e : edges[k])
      linearize_edge(rt + 12 * e, D + k * P, ray, tg + e * P * 2, wt + e * P, P, S, slots[e], cam, c2,
                     Hp + 36 * e, vp + 6 * e, Cp + k * P, gp + k * P, Yp + k * P * 6 * S);
}

// (cost, sum w s2, sum w) [3] float64 of the edges' residuals.
torch::Tensor ba_cost(torch::Tensor Rt, torch::Tensor disps, torch::Tensor ii, torch::Tensor rays,
                      torch::Tensor targets, torch::Tensor weights, double fx, double fy, double cx, double cy,
                      double width, int64_t threads) {
  check(Rt, disps, ii, rays, targets, weights);
  const int64_t E = Rt.size(0), P = disps.size(1);
  const Cam cam{fx, fy, cx, cy};
  auto partial = torch::zeros({E, 3}, torch::kFloat64);
  if (disps.scalar_type() == torch::kFloat32)
    cost_impl<float>(Rt.data_ptr<double>(), disps.data_ptr<float>(), ii.data_ptr<int64_t>(), rays.data_ptr<float>(),
                     targets.data_ptr<float>(), weights.data_ptr<float>(), E, P, cam, width, threads,
                     partial.data_ptr<double>());
  else if (disps.scalar_type() == torch::kFloat64)
    cost_impl<double>(Rt.data_ptr<double>(), disps.data_ptr<double>(), ii.data_ptr<int64_t>(),
                      rays.data_ptr<double>(), targets.data_ptr<double>(), weights.data_ptr<double>(), E, P, cam,
                      width, threads, partial.data_ptr<double>());
  else
    TORCH_CHECK(false, "disps: float32 or float64");
  return partial.sum(0);
}

// (H [E, 6, 6] float64, v [E, 6] float64, C [K, P], g [K, P], Yp [K, P, 6S]) in the module comment's
// notation, summed per source keyframe; slots [E] is each edge's coupling slot in its source keyframe.
std::vector<torch::Tensor> ba_linearize(torch::Tensor Rt, torch::Tensor disps, torch::Tensor ii, torch::Tensor slots,
                                        int64_t S, torch::Tensor rays, torch::Tensor targets, torch::Tensor weights,
                                        double fx, double fy, double cx, double cy, double width, int64_t threads) {
  check(Rt, disps, ii, rays, targets, weights);
  TORCH_CHECK(slots.dtype() == torch::kInt64 && slots.is_contiguous() && slots.numel() == Rt.size(0), "slots: [E] int64");
  const int64_t K = disps.size(0), E = Rt.size(0), P = disps.size(1);
  auto sl = slots.data_ptr<int64_t>();
  for (int64_t e = 0; e < E; ++e) TORCH_CHECK(sl[e] > 0 && sl[e] < S, "slots out of range");
  const Cam cam{fx, fy, cx, cy};
  auto H = torch::empty({E, 6, 6}, torch::kFloat64);
  auto v = torch::empty({E, 6}, torch::kFloat64);
  auto opts = disps.options();
  auto C = torch::zeros({K, P}, opts), g = torch::zeros({K, P}, opts), Y = torch::zeros({K, P, 6 * S}, opts);
  if (disps.scalar_type() == torch::kFloat32)
    linearize_impl<float>(Rt.data_ptr<double>(), disps.data_ptr<float>(), ii.data_ptr<int64_t>(), sl,
                          rays.data_ptr<float>(), targets.data_ptr<float>(), weights.data_ptr<float>(), K, E, P, S,
                          cam, width, threads, H.data_ptr<double>(), v.data_ptr<double>(), C.data_ptr<float>(),
                          g.data_ptr<float>(), Y.data_ptr<float>());
  else if (disps.scalar_type() == torch::kFloat64)
    linearize_impl<double>(Rt.data_ptr<double>(), disps.data_ptr<double>(), ii.data_ptr<int64_t>(), sl,
                           rays.data_ptr<double>(), targets.data_ptr<double>(), weights.data_ptr<double>(), K, E, P,
                           S, cam, width, threads, H.data_ptr<double>(), v.data_ptr<double>(), C.data_ptr<double>(),
                           g.data_ptr<double>(), Y.data_ptr<double>());
  else
    TORCH_CHECK(false, "disps: float32 or float64");
  return {H, v, C, g, Y};
}

// ---- motion-only fits (ba.py's MotionProblem): one pose T = [R | t] (world-to-camera) against world
// points in homogeneous form (X, d) with flow targets; the same projection and Jacobian rows as above.
// pts [N, 6] float64 rows (X_x, X_y, X_z, d, target_u, target_v), w [N] float64 (every d > 0).

struct MotionPixel {
  double X, Y, iz, ru, rv;
  bool valid;
};

inline MotionPixel motion_project(const double* T, const double* q, const Cam& c) {
  const double px = T[0] * q[0] + T[1] * q[1] + T[2] * q[2] + T[3] * q[3];
  const double py = T[4] * q[0] + T[5] * q[1] + T[6] * q[2] + T[7] * q[3];
  const double pz = T[8] * q[0] + T[9] * q[1] + T[10] * q[2] + T[11] * q[3];
  MotionPixel m;
  m.valid = pz > 1e-6 * q[3] && pz > 0;
  m.iz = m.valid ? 1.0 / pz : 1.0;
  m.X = px * m.iz, m.Y = py * m.iz;
  m.ru = q[4] - (c.fx * m.X + c.cx), m.rv = q[5] - (c.fy * m.Y + c.cy);
  m.valid = m.valid && std::isfinite(m.ru) && std::isfinite(m.rv);
  if (!m.valid) m.ru = m.rv = 0;
  return m;
}

// A motion-only fit's inputs, checked: N points (pts rows), their weights, the pose T row-major.
struct MotionInput {
  const double* q;
  const double* w;
  const double* T;
  int64_t N;

  MotionInput(const torch::Tensor& pts, const torch::Tensor& wt, const torch::Tensor& pose) {
    TORCH_CHECK(pts.dtype() == torch::kFloat64 && pts.dim() == 2 && pts.size(1) == 6 && pts.is_contiguous(),
                "pts: [N, 6] float64, contiguous");
    TORCH_CHECK(wt.dtype() == torch::kFloat64 && wt.numel() == pts.size(0) && wt.is_contiguous(), "w: [N] float64");
    TORCH_CHECK(pose.dtype() == torch::kFloat64 && pose.numel() == 16 && pose.is_contiguous(), "T: [4, 4] float64");
    q = pts.data_ptr<double>(), w = wt.data_ptr<double>(), T = pose.data_ptr<double>(), N = pts.size(0);
  }
};

// (cost, sum w s2, sum w) [3] of pose T.
torch::Tensor motion_cost(torch::Tensor pts, torch::Tensor w, torch::Tensor T, double fx, double fy, double cx,
                          double cy, double width) {
  const MotionInput in(pts, w, T);
  const Cam cam{fx, fy, cx, cy};
  const double c2 = width * width;
  double cost = 0, wr = 0, ws = 0;
  for (int64_t n = 0; n < in.N; ++n) {
    const MotionPixel m = motion_project(in.T, in.q + 6 * n, cam);
    const double a = m.valid ? in.w[n] : 0.0, s2 = m.ru * m.ru + m.rv * m.rv;
    cost += a * std::log1p(s2 / c2);
    wr += a * s2;
    ws += a;
  }
  auto out = torch::empty({3}, torch::kFloat64);
  double* o = out.data_ptr<double>();
  o[0] = 0.5 * c2 * cost, o[1] = wr, o[2] = ws;
  return out;
}

// Gauss-Newton H [6, 6] and b [6] of pose T for a left update, with IRLS (Cauchy) weights.
std::vector<torch::Tensor> motion_normal(torch::Tensor pts, torch::Tensor w, torch::Tensor T, double fx, double fy,
                                         double cx, double cy, double width) {
  const MotionInput in(pts, w, T);
  const double c2 = width * width;
  double h[21] = {0}, b[6] = {0};
  for (int64_t n = 0; n < in.N; ++n) {
    const MotionPixel m = motion_project(in.T, in.q + 6 * n, Cam{fx, fy, cx, cy});
    if (!m.valid) continue;
    const double a = in.w[n] / (1.0 + (m.ru * m.ru + m.rv * m.rv) / c2);
    const double diz = in.q[6 * n + 3] * m.iz, XY = m.X * m.Y;
    const double ju[6] = {fx * diz, 0.0, -fx * diz * m.X, -fx * XY, fx * (1 + m.X * m.X), -fx * m.Y};
    const double jv[6] = {0.0, fy * diz, -fy * diz * m.Y, -fy * (1 + m.Y * m.Y), fy * XY, fy * m.X};
    int k = 0;
    for (int r = 0; r < 6; ++r) {
      const double au = a * ju[r], av = a * jv[r];
      b[r] += au * m.ru + av * m.rv;
      for (int c = r; c < 6; ++c) h[k++] += au * ju[c] + av * jv[c];
    }
  }
  auto H = torch::empty({6, 6}, torch::kFloat64);
  auto v = torch::empty({6}, torch::kFloat64);
  store_normal(h, b, H.data_ptr<double>(), v.data_ptr<double>());
  return {H, v};
}

// ---- ba.py's rigid_residual: per pixel of a source keyframe, its inverse depth re-fitted to its confident
// edges by Gauss-Newton (poses held), then each edge's distance between flow target and rigid prediction.
// Rt [E, 12], d0 [P], rays [P, 3], targets [E, P, 2], conf [E, P], all float64.
std::vector<torch::Tensor> rigid_residual(torch::Tensor Rt, torch::Tensor d0, torch::Tensor rays, torch::Tensor targets,
                                          torch::Tensor conf, double min_conf, int64_t iters, double min_disp,
                                          double fx, double fy, double cx, double cy) {
  const int64_t E = Rt.size(0), P = d0.numel();
  for (const auto* x : {&Rt, &d0, &rays, &targets, &conf})
    TORCH_CHECK(x->dtype() == torch::kFloat64 && x->is_contiguous() && x->device().is_cpu(),
                "rigid_residual: contiguous float64 CPU tensors");
  TORCH_CHECK(Rt.dim() == 2 && Rt.size(1) == 12 && rays.size(0) == P && targets.size(0) == E &&
              targets.size(1) == P && conf.size(0) == E && conf.size(1) == P, "rigid_residual: shapes");
  const Cam cam{fx, fy, cx, cy};
  auto err = torch::zeros({E, P}, torch::kFloat64);
  auto use = torch::zeros({E, P}, torch::kBool);
  const double* rt = Rt.data_ptr<double>();
  const double* dp = d0.data_ptr<double>();
  const double* ray = rays.data_ptr<double>();
  const double* tg = targets.data_ptr<double>();
  const double* cf = conf.data_ptr<double>();
  double* ep = err.data_ptr<double>();
  bool* up = use.data_ptr<bool>();
  std::vector<double> R(9 * E), t(3 * E);
  for (int64_t e = 0; e < E; ++e) edge_pose(rt + 12 * e, R.data() + 9 * e, t.data() + 3 * e);
  for (int64_t p = 0; p < P; ++p) {
    double d = dp[p];
    for (int64_t it = 0; it < iters; ++it) {
      double h = 0, g = 0;
      for (int64_t e = 0; e < E; ++e) {
        const Proj<double> q = project(R.data() + 9 * e, t.data() + 3 * e, ray + 3 * p, d, tg + (e * P + p) * 2, cam);
        if (!q.valid || !(cf[e * P + p] > min_conf)) continue;
        const double* te = t.data() + 3 * e;
        const double du = fx * q.iz * (te[0] - q.X * te[2]), dv = fy * q.iz * (te[1] - q.Y * te[2]);
        h += du * du + dv * dv;
        g += du * q.ru + dv * q.rv;
      }
      d = std::max(d + (h > 1e-12 ? g / h : 0.0), min_disp);
    }
    for (int64_t e = 0; e < E; ++e) {
      const double* target = tg + (e * P + p) * 2;
      const Proj<double> q = project(R.data() + 9 * e, t.data() + 3 * e, ray + 3 * p, d, target, cam);
      const double u = cam.fx * q.X + cam.cx, v = cam.fy * q.Y + cam.cy;
      const double r = std::hypot(target[0] - u, target[1] - v);
      const bool ok = q.valid && cf[e * P + p] > min_conf && std::isfinite(r);
      up[e * P + p] = ok;
      ep[e * P + p] = ok ? r : 0.0;
    }
  }
  return {err, use};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // The kernels touch no Python object: let other Python threads (the flow workers) run meanwhile.
  m.def("cost", &ba_cost, "Robust cost of the BA's edges", py::call_guard<py::gil_scoped_release>());
  m.def("linearize", &ba_linearize, "Normal-equation terms of the BA's edges",
        py::call_guard<py::gil_scoped_release>());
  m.def("rigid_residual", &rigid_residual, "Rigid-motion residuals of a keyframe's flows",
        py::call_guard<py::gil_scoped_release>());
  m.def("motion_cost", &motion_cost, "Robust cost of a motion-only fit's pose",
        py::call_guard<py::gil_scoped_release>());
  m.def("motion_normal", &motion_normal, "Normal equations of a motion-only fit's pose",
        py::call_guard<py::gil_scoped_release>());
}
