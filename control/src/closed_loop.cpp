#include "acequia/control/closed_loop.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <Eigen/Dense>
#include <Eigen/Eigenvalues>
#include <cmath>

#include "acequia/control/discretize.hpp"
#include "acequia/control/state_layout.hpp"

namespace acequia::control {
namespace {
using acequia::us;
using Eigen::Index;
using Eigen::MatrixXd;

Index ix(int i) {
  return static_cast<Index>(i);
}

// The site's model at Ts on the controller's state layout: z(k+1) = A z + B u(k), y(k) = C z(k).
// z = [one state per pole group (sum of c_e x_e over its elements), per gate u(k-1) .. u(k-L_g)].
struct TsSystem {
  MatrixXd a, b, c;
};
TsSystem ts_system(const PlantModel& m, const StateLayout& L, double ts_s) {
  const Index n = ix(L.n_states);
  TsSystem s{MatrixXd::Zero(n, n), MatrixXd::Zero(n, ix(m.n_gates)), MatrixXd::Zero(ix(m.n_pools), n)};
  auto hist = [&](int g, int lag) { return ix(L.offset[us(g)] + lag - 1); };  // index of u_g(k - lag)
  for (int k = 0; k < L.n_groups; ++k) {
    s.a(k, k) = std::exp(-L.group_pole[us(k)] * ts_s);
    s.c(L.group_pool[us(k)], k) = 1.0;
  }
  for (int e = 0; e < L.n_elements; ++e) {
    const ZohElement& z = L.zoh[us(e)];
    const int g = L.element_gate[us(e)];
    const Index row = L.element_group[us(e)];
    // x(k+1) = phi x + gamma1 u(k-d-1) + gamma2 u(k-d); u(k) itself only when d = 0.
    s.a(row, hist(g, z.d + 1)) += z.c * z.gamma1;
    if (z.d == 0)
      s.b(row, g) += z.c * z.gamma2;
    else
      s.a(row, hist(g, z.d)) += z.c * z.gamma2;
    if (z.b0 != 0.0) s.c(L.element_pool[us(e)], hist(g, z.ft_lag())) += z.b0;
  }
  for (int g = 0; g < m.n_gates; ++g) {
    s.b(hist(g, 1), g) = 1.0;
    for (int l = 2; l <= L.hist_len[us(g)]; ++l) s.a(hist(g, l), hist(g, l - 1)) = 1.0;
  }
  return s;
}

bool radius(const MatrixXd& a, const char* what, double* out, std::string* err) {
  if (!a.allFinite()) {
    *err = fmt::format("the {} closed loop's matrix is not finite (gains far too large)", what);
    return false;
  }
  Eigen::EigenSolver<MatrixXd> es(a, false);
  if (es.info() != Eigen::Success) {
    *err = fmt::format("the {} closed loop's eigenvalues could not be computed", what);
    return false;
  }
  *out = a.rows() == 0 ? 0.0 : es.eigenvalues().cwiseAbs().maxCoeff();
  return true;
}
}  // namespace

bool closed_loop_radii(const PlantModel& m, const Gains& g, ClosedLoopRadii* out, std::string* err) {
  *out = ClosedLoopRadii{};
  StateLayout L;
  if (!state_layout(m, g.ts_s, &L, err)) return false;
  if (g.n_pools != m.n_pools || g.n_gates != m.n_gates || g.n_states != L.n_states ||
      g.k0.rows() != m.n_gates || g.k0.cols() != g.n_rows || g.phi.rows() != g.n_rows ||
      g.phi.cols() != L.n_states) {
    *err = fmt::format(
        "the gains ({} pools, {} gates, {} states, k0 {}x{}, phi {}x{}) do not fit the site's "
        "model ({} pools, {} gates, {} states at Ts = {} s)",
        g.n_pools, g.n_gates, g.n_states, g.k0.rows(), g.k0.cols(), g.phi.rows(), g.phi.cols(), m.n_pools,
        m.n_gates, L.n_states, g.ts_s);
    return false;
  }
  const TsSystem s = ts_system(m, L, g.ts_s);
  const Index n = ix(L.n_states), ng = ix(m.n_gates), np = ix(m.n_pools);

  // GPC: u(k) = u(k-1) + K0 (w - Phi z(k)), w = 0, no residual on the exact model.
  MatrixXd e = MatrixXd::Zero(ng, n);
  for (int gi = 0; gi < m.n_gates; ++gi) e(gi, L.offset[us(gi)]) = 1.0;
  const MatrixXd k0 = g.k0.topLeftCorner(ng, ix(g.n_rows));
  const MatrixXd phi = g.phi.topLeftCorner(ix(g.n_rows), n);
  if (!radius(s.a + s.b * (e - k0 * phi), "GPC", &out->gpc, err)) return false;

  // The GPI observers: current estimator x = P x + l (r - (P x)_0), error dynamics (I - l e1') P.
  const double per_control = g.ts_s / g.sensor_period_s;
  for (int p = 0; p < m.n_pools; ++p) {
    const Eigen::Matrix3d& po = g.obs_phi[us(p)];
    const MatrixXd eo = po - g.obs_l[us(p)] * po.row(0);
    // Only the estimator states the loop can reach count: it starts at [r, 0, 0] (reset) and is driven
    // by l r. A state it never estimates (the noise design's psi1, l = 0) stays at 0 for ever, its mode
    // at 1 with it; the reachable subspace of (E, [e1, l]) leaves it out.
    MatrixXd q(3, 6);
    q.col(0) = Eigen::Vector3d::UnitX();
    q.col(1) = g.obs_l[us(p)];
    for (int k = 1; k < 3; ++k) q.middleCols(2 * k, 2) = eo * q.middleCols(2 * (k - 1), 2);
    Eigen::ColPivHouseholderQR<MatrixXd> qr(q);
    qr.setThreshold(1e-10);
    const MatrixXd v = MatrixXd(qr.householderQ()).leftCols(qr.rank());
    double r = 0.0;
    if (!radius(v.transpose() * eo * v, "GPI observer", &r, err)) {
      *err = fmt::format("pool {}: {}", p + 1, *err);
      return false;
    }
    out->observer[us(p)] = r;
    out->observers = std::max(out->observers, std::pow(r, per_control));
  }
  out->gpc_gpi = std::max(out->gpc, out->observers);

  // PI: du_g = sum over the pools p it drives of kp (e_p - e_p(k-1)) + kp Ts / Ti e_p, e_p = -C_p z.
  MatrixXd acl = MatrixXd::Zero(n + np, n + np);
  acl.topLeftCorner(n, n) = s.a;
  MatrixXd u = MatrixXd::Zero(ng, n + np);  // u(k) of every gate as a function of [z; e(k-1)]
  std::array<bool, kMaxGates> driven{};
  for (int p = 0; p < m.n_pools; ++p) {
    const int gate = g.pi_gate[us(p)];
    if (gate < 0 || gate >= m.n_gates || !(g.pi_ti_s[us(p)] > 0.0)) {
      *err =
          fmt::format("pool {}: PI gate {} / Ti {} s do not fit the site", p + 1, gate + 1, g.pi_ti_s[us(p)]);
      return false;
    }
    const double kp = g.pi_kp[us(p)], ki = kp * g.ts_s / g.pi_ti_s[us(p)];
    if (!driven[us(gate)]) u(gate, L.offset[us(gate)]) = 1.0;  // u(k) = u(k-1) + du
    driven[us(gate)] = true;
    u.block(gate, 0, 1, n) -= (kp + ki) * s.c.row(p);
    u(gate, n + p) -= kp;                     // - kp e(k-1)
    acl.block(n + p, 0, 1, n) = -s.c.row(p);  // e(k) becomes the next e(k-1)
  }
  // A gate no PI drives keeps its opening: a constant input, zero in deviation from it.
  acl.topRows(n) += s.b * u;
  return radius(acl, "PI", &out->pi, err);
}

}  // namespace acequia::control
