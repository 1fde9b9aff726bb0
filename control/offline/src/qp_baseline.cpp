#include "acequia/offline/qp_baseline.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "acequia/offline/design.hpp"

namespace acequia::control {
namespace {
using acequia::us;
Eigen::Index ix(int i) {
  return static_cast<Eigen::Index>(i);
}
constexpr double kInf = 1e20;
constexpr double kSigma = 1e-9;  // ADMM's proximal term
constexpr double kAlpha = 1.6;   // over-relaxation
constexpr int kMaxIter = 400000;
}  // namespace

bool QpBaseline::init(const PlantModel& m, const Gains& g, std::string* err) {
  DesignSettings s;
  s.ts_s = g.ts_s;
  s.sensor_period_s = g.sensor_period_s;
  for (int p = 0; p < m.n_pools; ++p) {
    s.horizon[us(p)] = g.horizon[us(p)];
    s.delta[us(p)] = g.delta[us(p)];
  }
  for (int k = 0; k < m.n_gates; ++k) {
    s.control_horizon[us(k)] = g.control_horizon[us(k)];
    s.lambda[us(k)] = g.lambda[us(k)];
  }
  const TsModel tm = build_ts_model(m, g.ts_s);
  err->clear();
  const GpcProblem pr = build_gpc_problem(tm, m, s, err);
  if (!err->empty()) return false;
  n_gates_ = m.n_gates;
  n_rows_ = static_cast<int>(pr.G.rows());
  n_ = static_cast<int>(pr.G.cols());
  if (n_rows_ != g.n_rows) {
    *err = fmt::format("the rebuilt problem has {} rows, the gains {}", n_rows_, g.n_rows);
    return false;
  }
  for (int r = 0; r < n_rows_; ++r)
    if (pr.row_pool[us(r)] != g.row_pool[us(r)] || pr.row_j[us(r)] != g.row_j[us(r)]) {
      *err = fmt::format("row {} differs from the gains' (pool, j)", r);
      return false;
    }
  for (int c = 0; c < n_; ++c)
    if (pr.move_l[us(c)] == 0)
      for (int r = 0; r < n_rows_; ++r)
        if (std::abs(pr.G(r, c) - g.g_first(r, pr.move_gate[us(c)])) > 1e-12 * (1.0 + std::abs(pr.G(r, c)))) {
          *err = fmt::format("the first-move response of gate {} differs from the gains'",
                             pr.move_gate[us(c)] + 1);
          return false;
        }
  G_ = pr.G;
  gate_of_ = pr.move_gate;
  lag_of_ = pr.move_l;
  GtQ_ = G_.transpose() * pr.q.asDiagonal();
  P_ = GtQ_ * G_;
  P_.diagonal() += pr.r;
  A_ = Eigen::MatrixXd::Zero(2 * n_, n_);
  A_.topRows(n_) = Eigen::MatrixXd::Identity(n_, n_);
  for (int c = 0; c < n_; ++c)
    for (int c2 = 0; c2 < n_; ++c2)
      if (gate_of_[us(c2)] == gate_of_[us(c)] && lag_of_[us(c2)] <= lag_of_[us(c)]) A_(n_ + c, c2) = 1.0;
  rho_ = 0.1 * P_.diagonal().mean();
  x_ = Eigen::VectorXd::Zero(n_);
  z_ = Eigen::VectorXd::Zero(2 * n_);
  y_ = Eigen::VectorXd::Zero(2 * n_);
  factored_mask_ = ~0U;
  return true;
}

void QpBaseline::solve(const MoveProblem& p, double* du) {
  const Eigen::Index n = ix(n_), mrows = 2 * n;
  unsigned mask = 0;
  for (int g = 0; g < n_gates_; ++g)
    if (p.fixed[g]) mask |= 1U << g;
  Eigen::VectorXd lo(mrows), hi(mrows);
  for (int c = 0; c < n_; ++c) {
    const int g = gate_of_[us(c)];
    const GateLimitsDev& L = p.lim[g];
    if ((mask >> g) & 1U) {
      const double v = lag_of_[us(c)] == 0 ? p.fixed_du[g] : 0.0;
      lo(c) = hi(c) = v;
      lo(n + c) = -kInf;
      hi(n + c) = kInf;
    } else {
      lo(c) = -L.max_move_m;
      hi(c) = L.max_move_m;
      lo(n + c) = std::min(0.0, L.min_m - p.u_prev[g]);
      hi(n + c) = std::max(0.0, L.max_m - p.u_prev[g]);
    }
  }
  if (mask != factored_mask_) {
    // Rows held equal get a stiffer penalty, unbounded ones almost none (OSQP's choice).
    rho_v_.resize(mrows);
    for (Eigen::Index i = 0; i < mrows; ++i)
      rho_v_(i) = lo(i) == hi(i) ? 1e3 * rho_ : (lo(i) <= -kInf ? 1e-6 * rho_ : rho_);
    Eigen::MatrixXd K = P_ + A_.transpose() * rho_v_.asDiagonal() * A_;
    K.diagonal().array() += kSigma;
    kkt_.compute(K);
    factored_mask_ = mask;
    y_.setZero();
  }
  Eigen::Map<const Eigen::VectorXd> e(p.err, ix(n_rows_));
  const Eigen::VectorXd q = -GtQ_ * e;
  // Warm start: the previous plan shifted by one period (receding horizon).
  Eigen::VectorXd x = Eigen::VectorXd::Zero(n);
  for (int c = 0; c < n_; ++c)
    if (c + 1 < n_ && gate_of_[us(c + 1)] == gate_of_[us(c)]) x(c) = x_(c + 1);
  Eigen::VectorXd z = (A_ * x).cwiseMax(lo).cwiseMin(hi), y = y_;
  int it = 0;
  const double scale = std::max(1.0, q.cwiseAbs().maxCoeff());
  for (; it < kMaxIter; ++it) {
    const Eigen::VectorXd rhs = kSigma * x - q + A_.transpose() * (rho_v_.cwiseProduct(z) - y);
    const Eigen::VectorXd xt = kkt_.solve(rhs);
    const Eigen::VectorXd zt = A_ * xt;
    const Eigen::VectorXd xn = kAlpha * xt + (1.0 - kAlpha) * x;
    const Eigen::VectorXd zr = kAlpha * zt + (1.0 - kAlpha) * z;
    const Eigen::VectorXd zn = (zr + y.cwiseQuotient(rho_v_)).cwiseMax(lo).cwiseMin(hi);
    y += rho_v_.cwiseProduct(zr - zn);
    x = xn;
    z = zn;
    if (it % 10 == 9) {
      const double r_prim = (A_ * x - z).cwiseAbs().maxCoeff();
      const double r_dual = (P_ * x + q + A_.transpose() * y).cwiseAbs().maxCoeff();
      if (r_prim <= 1e-10 && r_dual <= 1e-10 * scale) break;
    }
  }
  // Polish: the constraints ADMM holds active (a multiplier's sign says which bound) as equalities,
  // the KKT system [P A'; A 0] solved exactly; kept when it is feasible and no worse.
  std::vector<Eigen::Index> act;
  for (Eigen::Index i = 0; i < mrows; ++i)
    if (lo(i) == hi(i) || (std::abs(y(i)) > 1e-9 * scale && lo(i) > -kInf)) act.push_back(i);
  if (!act.empty()) {
    const auto na = static_cast<Eigen::Index>(act.size());
    Eigen::MatrixXd Kkt = Eigen::MatrixXd::Zero(n + na, n + na);
    Eigen::VectorXd b(n + na);
    Kkt.topLeftCorner(n, n) = P_;
    b.head(n) = -q;
    for (Eigen::Index k = 0; k < na; ++k) {
      const Eigen::Index i = act[static_cast<std::size_t>(k)];
      Kkt.block(n + k, 0, 1, n) = A_.row(i);
      Kkt.block(0, n + k, n, 1) = A_.row(i).transpose();
      b(n + k) = lo(i) == hi(i) ? lo(i) : (y(i) < 0.0 ? lo(i) : hi(i));
    }
    const Eigen::VectorXd sol = Kkt.fullPivLu().solve(b);
    const Eigen::VectorXd xp = sol.head(n);
    const Eigen::VectorXd ap = A_ * xp;
    const double viol = std::max((lo - ap).maxCoeff(), (ap - hi).maxCoeff());
    auto cost = [&](const Eigen::VectorXd& v) { return 0.5 * v.dot(P_ * v) + q.dot(v); };
    if (sol.allFinite() && viol <= 1e-9 && cost(xp) <= cost(x) + 1e-12 * scale) {
      x = xp;
      ++stats_.polished;
    }
  }
  const Eigen::VectorXd ax = A_ * x;
  stats_.max_violation = std::max(stats_.max_violation, std::max((lo - ax).maxCoeff(), (ax - hi).maxCoeff()));
  x_ = x;
  y_ = y;
  ++stats_.solves;
  stats_.iterations += it + 1;
  stats_.max_iterations = std::max(stats_.max_iterations, it + 1);
  for (int g = 0; g < n_gates_; ++g) du[g] = 0.0;
  for (int c = 0; c < n_; ++c)
    if (lag_of_[us(c)] == 0) du[gate_of_[us(c)]] = x(c);
}

}  // namespace acequia::control
