#include "acequia/offline/design.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <nlopt.hpp>

#include "acequia/control/chain_sim.hpp"
#include "acequia/control/discretize.hpp"
#include "acequia/control/state_layout.hpp"

namespace acequia::control {
namespace {
using acequia::us;
Eigen::Index ix(int i) {
  return static_cast<Eigen::Index>(i);
}
// Small-signal robustness demanded of the PI on the mismatched plant, with the gate motor's ramp
// counted as Ts/2 of extra dead time (a move of a full rate step takes the whole period): poles
// inside |z| <= 0.99. Without the motor lag the check passes PIs that limit-cycle in simulation.
constexpr double kPiMaxRadius = 0.99;
}  // namespace

TsModel build_ts_model(const PlantModel& m, double ts_s) {
  TsModel tm;
  StateLayout L;
  std::string over;
  (void)state_layout(m, ts_s, &L, &over);  // capacity is the caller's concern (design() checks it)
  tm.n_elements = L.n_elements;
  tm.n_groups = L.n_groups;
  for (int e = 0; e < L.n_elements; ++e) {
    tm.element_group.push_back(L.element_group[us(e)]);
    tm.element_coef.push_back(L.element_coef[us(e)]);
  }
  for (int g = 0; g < m.n_gates; ++g) {
    tm.hist_len.push_back(L.hist_len[us(g)]);
    tm.offset.push_back(L.offset[us(g)]);
  }
  const int n = L.n_states;
  tm.A = Eigen::MatrixXd::Zero(n, n);
  tm.B = Eigen::MatrixXd::Zero(n, m.n_gates);
  tm.C = Eigen::MatrixXd::Zero(m.n_pools, n);
  auto hist = [&](int g, int lag) { return ix(tm.offset[us(g)] + lag - 1); };  // u_g(k - lag)
  for (int k = 0; k < tm.n_groups; ++k) {
    tm.A(k, k) = std::exp(-L.group_pole[us(k)] * ts_s);
    tm.C(L.group_pool[us(k)], k) = 1.0;
  }
  for (int k = 0; k < L.n_elements; ++k) {
    const ZohElement& z = L.zoh[us(k)];
    const int gate = L.element_gate[us(k)];
    const Eigen::Index s = L.element_group[us(k)];
    tm.A(s, hist(gate, z.d + 1)) += z.c * z.gamma1;
    if (z.d == 0)
      tm.B(s, gate) += z.c * z.gamma2;
    else
      tm.A(s, hist(gate, z.d)) += z.c * z.gamma2;
    if (z.b0 != 0.0) tm.C(L.element_pool[us(k)], hist(gate, z.ft_lag())) += z.b0;
  }
  for (int g = 0; g < m.n_gates; ++g) {
    tm.B(hist(g, 1), g) = 1.0;
    for (int l = 2; l <= tm.hist_len[us(g)]; ++l) tm.A(hist(g, l), hist(g, l - 1)) = 1.0;
  }
  return tm;
}

std::vector<std::vector<std::vector<double>>> step_responses(const TsModel& tm, int n) {
  const auto np = static_cast<int>(tm.C.rows());
  const auto ng = static_cast<int>(tm.B.cols());
  std::vector<std::vector<std::vector<double>>> S(
      us(np), std::vector<std::vector<double>>(us(ng), std::vector<double>(us(n + 1), 0.0)));
  for (int g = 0; g < ng; ++g) {
    Eigen::VectorXd z = Eigen::VectorXd::Zero(tm.A.rows());
    for (int j = 0; j <= n; ++j) {
      Eigen::VectorXd y = tm.C * z;
      for (int p = 0; p < np; ++p) S[us(p)][us(g)][us(j)] = y(p);
      z = tm.A * z + tm.B.col(g);
    }
  }
  return S;
}

GpcProblem build_gpc_problem(const TsModel& tm, const PlantModel& m, const DesignSettings& s,
                             std::string* err) {
  GpcProblem pr;
  int max_h = 0;
  for (int p = 0; p < m.n_pools; ++p) max_h = std::max(max_h, s.horizon[us(p)]);
  const int nmax = max_h + 64;
  auto S = step_responses(tm, nmax);
  // First sample each level responds in: the prediction window starts there (N1 = d + 1).
  pr.n1.assign(us(m.n_pools), 0);
  for (int p = 0; p < m.n_pools; ++p) {
    for (int j = 1; j <= nmax && pr.n1[us(p)] == 0; ++j)
      for (int g = 0; g < m.n_gates; ++g)
        if (std::abs(S[us(p)][us(g)][us(j)]) > 1e-12) pr.n1[us(p)] = j;
    if (pr.n1[us(p)] == 0) {
      *err = fmt::format("pool {} does not respond to any gate within {} samples", p + 1, nmax);
      return pr;
    }
  }
  for (int p = 0; p < m.n_pools; ++p)
    for (int j = pr.n1[us(p)]; j < pr.n1[us(p)] + s.horizon[us(p)]; ++j) {
      pr.row_pool.push_back(p);
      pr.row_j.push_back(j);
    }
  for (int g = 0; g < m.n_gates; ++g)
    for (int l = 0; l < s.control_horizon[us(g)]; ++l) {
      pr.move_gate.push_back(g);
      pr.move_l.push_back(l);
    }
  const auto rows = static_cast<int>(pr.row_pool.size());
  const auto moves = static_cast<int>(pr.move_gate.size());
  pr.G = Eigen::MatrixXd::Zero(rows, moves);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < moves; ++c) {
      const int lag = pr.row_j[us(r)] - pr.move_l[us(c)];
      if (lag >= 1) pr.G(r, c) = S[us(pr.row_pool[us(r)])][us(pr.move_gate[us(c)])][us(lag)];
    }
  // Free response: inputs held at u(k-1), i.e. z(k+1) = (A + B E) z with E picking u(k-1).
  const Eigen::Index n = tm.A.rows();
  Eigen::MatrixXd E = Eigen::MatrixXd::Zero(m.n_gates, n);
  for (int g = 0; g < m.n_gates; ++g) E(g, tm.offset[us(g)]) = 1.0;
  const Eigen::MatrixXd Af = tm.A + tm.B * E;
  pr.Phi = Eigen::MatrixXd::Zero(rows, n);
  Eigen::MatrixXd P = Eigen::MatrixXd::Identity(n, n);
  int j = 0;
  std::vector<Eigen::MatrixXd> CAj;
  for (j = 0; j <= nmax; ++j) {
    CAj.push_back(tm.C * P);
    P = Af * P;
  }
  for (int r = 0; r < rows; ++r) pr.Phi.row(r) = CAj[us(pr.row_j[us(r)])].row(pr.row_pool[us(r)]);
  pr.q.resize(rows);
  for (int r = 0; r < rows; ++r) pr.q(r) = s.delta[us(pr.row_pool[us(r)])];
  pr.r.resize(moves);
  for (int c = 0; c < moves; ++c) pr.r(c) = s.lambda[us(pr.move_gate[us(c)])];
  return pr;
}

// ---------------------------------------------------------------------------------------------
// PI with ITSE

// The pool's own loop: its elements from `gate` only, no offtakes (PI tuning and its checks).
PlantModel siso_plant(const PlantModel& m, int pool, int gate) {
  PlantModel siso = m;
  for (int p = 0; p < siso.n_pools; ++p) {
    Pool& pl = siso.pools[us(p)];
    pl.has_offtake = false;
    int k = 0;
    for (int i = 0; i < pl.n_elements; ++i)
      if (p == pool && pl.elements[us(i)].gate == gate) pl.elements[us(k++)] = pl.elements[us(i)];
    pl.n_elements = k;
  }
  return siso;
}

namespace {
// The loops of one PI evaluation: the ones already closed (sequential tuning) and the one tuned, last.
struct Loop {
  int pool = 0, gate = 0;
  double kp = 0.0, ti_s = 1.0;
};
std::vector<Loop> loops_of(const PiLoops* closed, int pool, int gate, double kp, double ti_s) {
  std::vector<Loop> v;
  if (closed != nullptr)
    for (int i = 0; i < closed->n; ++i)
      v.push_back(Loop{closed->pool[us(i)], closed->gate[us(i)], closed->kp[us(i)], closed->ti_s[us(i)]});
  v.push_back(Loop{pool, gate, kp, ti_s});
  return v;
}
// The plant a PI is tuned on: the pool's own loop alone (decentralised), or, with loops already
// closed, every element of the canal (their couplings are what sequential tuning is for); no offtakes.
PlantModel pi_plant(const PlantModel& m, int pool, int gate, const PiLoops* closed) {
  if (closed == nullptr || closed->n == 0) return siso_plant(m, pool, gate);
  PlantModel full = m;
  for (int p = 0; p < full.n_pools; ++p) full.pools[us(p)].has_offtake = false;
  return full;
}
}  // namespace

double pi_itse(const PlantModel& m, int pool, int gate, double kp, double ti_s, double step_m, double ts_s,
               double sim_step_s, double* horizon_used_s, bool* converged, const PiLoops* closed) {
  if (converged != nullptr) *converged = false;
  double tail_max = 0.0;  // largest |e| of any loop over the second half of the horizon
  const PlantModel plant = pi_plant(m, pool, gate, closed);
  const std::vector<Loop> loops = loops_of(closed, pool, gate, kp, ti_s);
  ChainSim sim;
  std::string err;
  if (!sim.configure(plant, sim_step_s, &err)) return 1e30;
  struct LoopState {
    double umin, umax, max_move, step_rate, target = 0.0, e_prev = 0.0, w = 0.0;
  };
  std::vector<LoopState> ls;
  for (const Loop& l : loops) {
    const Gate& gt = m.gates[us(l.gate)];
    ls.push_back(LoopState{gt.min_opening_m - gt.opening_op_m, gt.max_opening_m - gt.opening_op_m,
                           gt.max_rate_m_s * ts_s, gt.max_rate_m_s * sim_step_s});
  }
  ls.back().w = step_m;  // the tuned loop is stepped; the closed ones hold their levels
  const long per = std::lround(ts_s / sim_step_s);
  std::array<double, kMaxGates> pos{};
  double J = 0.0, J_half = 0.0;
  double horizon = 4.0 * 3600.0;
  long k = 0;
  for (;;) {
    const long n_end = std::lround(horizon / sim_step_s);
    for (; k < n_end; ++k) {
      const double t = static_cast<double>(k) * sim_step_s;
      for (std::size_t i = 0; i < loops.size(); ++i) {
        const Loop& l = loops[i];
        LoopState& st = ls[i];
        const double y = sim.level(l.pool);
        const double e = st.w - y;
        if (!std::isfinite(y) || std::abs(e) > 100.0 * std::abs(step_m) + 10.0) return 1e30;
        if (i + 1 == loops.size()) J += t * e * e * sim_step_s;
        if (2 * k >= n_end) tail_max = std::max(tail_max, std::abs(e));
        if (k % per == 0) {
          double du = l.kp * (e - st.e_prev) + l.kp * ts_s / l.ti_s * e;
          st.e_prev = e;
          du = std::clamp(du, -st.max_move, st.max_move);
          st.target = std::clamp(st.target + du, st.umin, st.umax);
        }
      }
      // As the simulated canal: the plant sees the openings at the start of the step, then the
      // motors travel towards their targets at their rate limits.
      sim.step(pos.data(), nullptr);
      for (std::size_t i = 0; i < loops.size(); ++i) {
        double& u = pos[us(loops[i].gate)];
        u += std::clamp(ls[i].target - u, -ls[i].step_rate, ls[i].step_rate);
      }
      if (k + 1 == n_end / 2 && horizon <= 4.0 * 3600.0) J_half = J;
    }
    // Converged: the integral has stopped growing and the loops have settled (a limit cycle of the
    // rate-limited loop can keep a small oscillation that ITSE alone would let pass).
    if (J > 0.0 && std::abs(J - J_half) <= 1e-4 * J) {
      if (converged != nullptr) *converged = tail_max <= 0.01 * std::abs(step_m);
      break;
    }
    tail_max = 0.0;
    if (horizon >= 64.0 * 3600.0) break;
    // Not converged: run on for as long again (the integral so far stays valid).
    J_half = J;
    horizon *= 2.0;
  }
  if (horizon_used_s != nullptr) *horizon_used_s = horizon;
  return J;
}

double pi_linear_radius(const PlantModel& m, int pool, int gate, double kp, double ti_s, double ts_s,
                        const PiLoops* closed) {
  // The small-signal loops (limits inactive): Ts model of the plant, closed by the velocity-form PIs
  // u(k) = u(k-1) + kp (e(k) - e(k-1)) + kp Ts/Ti e(k), e = -y of each loop's pool.
  const TsModel tm = build_ts_model(pi_plant(m, pool, gate, closed), ts_s);
  const std::vector<Loop> loops = loops_of(closed, pool, gate, kp, ti_s);
  const auto n = tm.A.rows();
  const auto nl = static_cast<Eigen::Index>(loops.size());
  // Closed-loop state [z; e_l(k-1) per loop]; y(k) = C z(k) (no feed-through at Ts).
  Eigen::MatrixXd Acl = Eigen::MatrixXd::Zero(n + nl, n + nl);
  Acl.topLeftCorner(n, n) = tm.A;
  for (Eigen::Index i = 0; i < nl; ++i) {
    const Loop& l = loops[us(static_cast<int>(i))];
    const Eigen::RowVectorXd cy = tm.C.row(l.pool);
    Eigen::RowVectorXd u = Eigen::RowVectorXd::Zero(n + nl);  // u(k) as a function of the state
    u.head(n) = -(l.kp + l.kp * ts_s / l.ti_s) * cy;
    u(n + i) = -l.kp;                 // - kp e(k-1)
    u(tm.offset[us(l.gate)]) += 1.0;  // u(k) = u(k-1) + du
    Acl.topRows(n) += tm.B.col(l.gate) * u;
    // e(k) = -C z(k) becomes the next e(k-1).
    Acl.block(n + i, 0, 1, n) = -cy;
  }
  Eigen::EigenSolver<Eigen::MatrixXd> es(Acl, false);
  return es.eigenvalues().cwiseAbs().maxCoeff();
}

bool pi_admissible(const PlantModel& worst, int pool, int gate, double kp, double ti_s, double step_m,
                   double ts_s, double sim_step_s, double nominal_itse, const PiLoops* closed) {
  // Large signal: the same PI settles on the mismatched plant within the base horizon, with an
  // ITSE of the same order as on the nominal plant (the admissible set's edge is a limit cycle of
  // the rate-limited loop; the optimiser would otherwise sit on it).
  bool ok = false;
  double hz = 0.0;
  const double Jw = pi_itse(worst, pool, gate, kp, ti_s, step_m, ts_s, sim_step_s, &hz, &ok, closed);
  if (!ok || hz > 4.0 * 3600.0 || Jw > 4.0 * nominal_itse) return false;
  // Small signal, with the motor's ramp as Ts/2 of extra dead time.
  PlantModel lag = worst;
  for (int p = 0; p < lag.n_pools; ++p)
    for (int i = 0; i < lag.pools[us(p)].n_elements; ++i)
      lag.pools[us(p)].elements[us(i)].tau_s += 0.5 * ts_s;
  return pi_linear_radius(lag, pool, gate, kp, ti_s, ts_s, closed) <= kPiMaxRadius;
}

PiResult tune_pi_itse(const PlantModel& m, int pool, int gate, double step_m, double ts_s, double sim_step_s,
                      double robust_gain_scale, double robust_delay_scale, const PiLoops* closed) {
  PiResult res;
  const PlantModel worst = perturbed(m, robust_gain_scale, robust_delay_scale);
  const bool robust = robust_gain_scale != 1.0 || robust_delay_scale != 1.0;
  struct Ctx {
    const PlantModel* m;
    const PlantModel* worst;
    bool robust;
    int pool, gate;
    double step, ts, h;
    int evals;
    double best_J;
    std::vector<double> best_x;
    const PiLoops* closed;
  } ctx{&m, &worst, robust, pool, gate, step_m, ts_s, sim_step_s, 0, 1e300, {0.0, 0.0}, closed};
  auto f = [](const std::vector<double>& x, std::vector<double>&, void* d) -> double {
    auto* c = static_cast<Ctx*>(d);
    ++c->evals;
    const double kp = std::exp(x[0]), ti = std::exp(x[1]);
    const double J =
        pi_itse(*c->m, c->pool, c->gate, kp, ti, c->step, c->ts, c->h, nullptr, nullptr, c->closed);
    if (c->robust && !pi_admissible(*c->worst, c->pool, c->gate, kp, ti, c->step, c->ts, c->h, J, c->closed))
      return 1e30;
    if (J < c->best_J) {  // the optimiser's own answer is not trusted: keep the best point seen
      c->best_J = J;
      c->best_x = x;
    }
    return J;
  };
  // Coarse log grid for a start away from local minima, then Nelder-Mead.
  std::vector<double> best{0.0, 0.0}, g(0);
  double best_J = 1e300;
  for (int i = 0; i < 14; ++i)
    for (int j = 0; j < 14; ++j) {
      std::vector<double> x{std::log(0.01) + i * (std::log(20.0 / 0.01) / 13.0),
                            std::log(10.0) + j * (std::log(2.0e4 / 10.0) / 13.0)};
      const double J = f(x, g, &ctx);
      if (J < best_J) {
        best_J = J;
        best = x;
      }
    }
  nlopt::opt opt(nlopt::LN_NELDERMEAD, 2);
  opt.set_lower_bounds({std::log(1e-4), std::log(1.0)});
  opt.set_upper_bounds({std::log(100.0), std::log(1e6)});
  opt.set_min_objective(f, &ctx);
  opt.set_xtol_rel(1e-6);
  opt.set_maxeval(600);
  opt.set_initial_step({0.3, 0.3});
  double J = best_J;
  try {
    opt.optimize(best, J);
  } catch (const std::exception&) {
    // NLopt reports roundoff-limited stops as exceptions; the best point seen stands.
  }
  best = ctx.best_x;
  res.kp = std::exp(best[0]);
  res.ti_s = std::exp(best[1]);
  res.itse = pi_itse(m, pool, gate, res.kp, res.ti_s, step_m, ts_s, sim_step_s, &res.horizon_s,
                     &res.converged, closed);
  res.evaluations = ctx.evals;
  return res;
}

// ---------------------------------------------------------------------------------------------
// Observer

void design_observer(double a, const std::array<double, 3>& poles, double h, Eigen::Matrix3d* phi,
                     Eigen::Vector3d* l) {
  // Disturbance model dr/dt = -a r + psi, dpsi/dt = psi1, dpsi1/dt = 0 (psi locally linear: the
  // cubic observer of Eq. 32), sampled exactly at h.
  Eigen::Matrix3d P = Eigen::Matrix3d::Zero();
  double e = 1.0, g1 = h, g2 = 0.5 * h * h;
  if (a != 0.0) {
    e = std::exp(-a * h);
    g1 = -std::expm1(-a * h) / a;
    g2 = (h - g1) / a;
  }
  P << e, g1, g2, 0.0, 1.0, h, 0.0, 0.0, 1.0;
  // Current estimator x = xp + L (r - C xp), xp = P x: error e+ = (I - L C) P e. Place the
  // eigenvalues of P - L (C P) at z_i = exp(s_i h) by Ackermann's formula on the pair (P, C P).
  Eigen::RowVector3d C(1.0, 0.0, 0.0);
  Eigen::RowVector3d Cp = C * P;
  Eigen::Matrix3d O;
  O.row(0) = Cp;
  O.row(1) = Cp * P;
  O.row(2) = Cp * P * P;
  Eigen::Matrix3d alpha = Eigen::Matrix3d::Identity();
  for (double s : poles) alpha = alpha * (P - std::exp(s * h) * Eigen::Matrix3d::Identity());
  *l = alpha * O.inverse() * Eigen::Vector3d(0.0, 0.0, 1.0);
  *phi = P;
}

const char* observer_kind_name(ObserverKind k) noexcept {
  return k == ObserverKind::kNoise ? "noise" : "poles";
}

bool design_observer_for_noise(double a, const std::array<double, 3>& poles, double h, double r_var,
                               double q_psi, Eigen::Matrix3d* phi, Eigen::Vector3d* l) {
  design_observer(a, poles, h, phi, l);  // the transition, and the fastest gain allowed
  if (!(r_var > 0.0) || !(q_psi > 0.0)) return false;
  // [r, psi] with dr/dt = -a r + psi and psi a random walk, d psi/dt = w, E[w w] = q_psi delta(t).
  // Its discrete noise: Q = q_psi int_0^h f(t) f(t)' dt, f(t) = [g1(t), 1]' the response of [r, psi]
  // at h to a unit impulse on psi at h - t, g1(t) = (1 - e^-at) / a (t when a = 0). Simpson's rule.
  const Eigen::Matrix2d F = phi->topLeftCorner<2, 2>();
  auto g1 = [a](double t) { return a == 0.0 ? t : -std::expm1(-a * t) / a; };
  Eigen::Matrix2d Q = Eigen::Matrix2d::Zero();
  const int n = 400;
  for (int k = 0; k <= n; ++k) {
    const double t = h * k / n;
    const double wgt = (k == 0 || k == n) ? 1.0 : (k % 2 == 1 ? 4.0 : 2.0);
    const Eigen::Vector2d f(g1(t), 1.0);
    Q += wgt * (f * f.transpose());
  }
  Q *= q_psi * h / (3.0 * n);
  // Steady-state Riccati of the current estimator x = xp + K (y - xp_0), xp = F x: iterate
  // Pp = F Pf F' + Q, K = Pp c / (c' Pp c + R), Pf = Pp - K c' Pp until it stops changing.
  Eigen::Matrix2d Pf = Eigen::Matrix2d::Identity() * (r_var + 1.0);
  Eigen::Vector2d K = Eigen::Vector2d::Zero();
  for (int it = 0; it < 2000000; ++it) {
    const Eigen::Matrix2d Pp = F * Pf * F.transpose() + Q;
    const Eigen::Vector2d Kn = Pp.col(0) / (Pp(0, 0) + r_var);
    const Eigen::Matrix2d Pn = Pp - Kn * Pp.row(0);
    const bool done = (Kn - K).cwiseAbs().maxCoeff() <= 1e-15 * (1.0 + K.cwiseAbs().maxCoeff()) && it > 10;
    K = Kn;
    Pf = 0.5 * (Pn + Pn.transpose());
    if (done) break;
  }
  // Error dynamics (I - K c') F: the Kalman gain is used only when it is slower than the poles.
  Eigen::Matrix2d Ek = F - K * F.row(0);
  const double zk = Eigen::EigenSolver<Eigen::Matrix2d>(Ek, false).eigenvalues().cwiseAbs().maxCoeff();
  Eigen::Matrix3d Ep = *phi - (*l) * phi->row(0);
  const double zp = Eigen::EigenSolver<Eigen::Matrix3d>(Ep, false).eigenvalues().cwiseAbs().maxCoeff();
  if (zk <= zp) return false;
  *l = Eigen::Vector3d(K(0), K(1), 0.0);  // psi1 stays 0: the observer is second order
  return true;
}

std::array<double, 3> observer_rates(const Eigen::Matrix3d& phi, const Eigen::Vector3d& l, double h) {
  const Eigen::Matrix3d E = phi - l * phi.row(0);
  const Eigen::Vector3d z = Eigen::EigenSolver<Eigen::Matrix3d>(E, false).eigenvalues().cwiseAbs();
  std::array<double, 3> r{};
  for (int i = 0; i < 3; ++i) r[us(i)] = z(i) > 0.0 ? -std::log(z(i)) / h : 1e9;
  std::sort(r.begin(), r.end());
  return r;
}

// ---------------------------------------------------------------------------------------------
// Constraint patterns

PatternGains pattern_gains(const GpcProblem& pr, int ng) {
  const auto rows = static_cast<int>(pr.G.rows());
  const auto moves = static_cast<int>(pr.G.cols());
  const int n_pat = 1 << ng;
  PatternGains out;
  out.first.assign(us(n_pat * ng * rows), 0.0);
  out.total.assign(us(n_pat * ng * rows), 0.0);
  for (int mask = 0; mask < n_pat; ++mask) {
    std::vector<int> cols;
    for (int c = 0; c < moves; ++c)
      if (((mask >> pr.move_gate[us(c)]) & 1) == 0) cols.push_back(c);
    if (cols.empty()) continue;
    // The same cost over the free gates' moves only: du_F = (G_F' Q G_F + R_F)^-1 G_F' Q (w - f).
    Eigen::MatrixXd Gf(rows, static_cast<Eigen::Index>(cols.size()));
    Eigen::VectorXd rf(static_cast<Eigen::Index>(cols.size()));
    for (std::size_t k = 0; k < cols.size(); ++k) {
      Gf.col(static_cast<Eigen::Index>(k)) = pr.G.col(cols[k]);
      rf(static_cast<Eigen::Index>(k)) = pr.r(cols[k]);
    }
    const Eigen::MatrixXd GtQ = Gf.transpose() * pr.q.asDiagonal();
    Eigen::MatrixXd H = GtQ * Gf;
    H.diagonal() += rf;
    const Eigen::MatrixXd K = H.llt().solve(GtQ);
    for (std::size_t k = 0; k < cols.size(); ++k) {
      const int g = pr.move_gate[us(cols[k])];
      for (int row = 0; row < rows; ++row) {
        const double v = K(static_cast<Eigen::Index>(k), row);
        out.total[us((mask * ng + g) * rows + row)] += v;
        if (pr.move_l[us(cols[k])] == 0) out.first[us((mask * ng + g) * rows + row)] = v;
      }
    }
  }
  return out;
}

Eigen::MatrixXd first_move_columns(const GpcProblem& pr, int ng) {
  Eigen::MatrixXd out = Eigen::MatrixXd::Zero(pr.G.rows(), ng);
  for (Eigen::Index c = 0; c < pr.G.cols(); ++c)
    if (pr.move_l[us(static_cast<int>(c))] == 0) out.col(pr.move_gate[us(static_cast<int>(c))]) = pr.G.col(c);
  return out;
}

// ---------------------------------------------------------------------------------------------

namespace {
// The dimensions and the unconstrained GPC law: k0 (each gate's first-move row of K), the free
// response Phi and each row's disturbance prediction.
void fill_gpc(const PlantModel& m, const DesignSettings& s, const TsModel& tm, const GpcProblem& pr,
              const Eigen::MatrixXd& K, int n, int rows, Gains* out) {
  Gains& G = *out;
  G.design_name = s.name;
  G.site_name = m.site_name;
  G.n_pools = m.n_pools;
  G.n_gates = m.n_gates;
  G.n_states = n;
  G.n_rows = rows;
  G.n_groups = tm.n_groups;
  G.n_elements = tm.n_elements;
  for (int e = 0; e < tm.n_elements; ++e) {
    G.element_group[us(e)] = tm.element_group[us(e)];
    G.element_coef[us(e)] = tm.element_coef[us(e)];
  }
  G.ts_s = s.ts_s;
  G.sensor_period_s = s.sensor_period_s;
  for (int g = 0; g < m.n_gates; ++g) {
    G.history_len[us(g)] = tm.hist_len[us(g)];
    G.control_horizon[us(g)] = s.control_horizon[us(g)];
    G.lambda[us(g)] = s.lambda[us(g)];
  }
  for (int p = 0; p < m.n_pools; ++p) {
    G.n1[us(p)] = pr.n1[us(p)];
    G.horizon[us(p)] = s.horizon[us(p)];
    G.delta[us(p)] = s.delta[us(p)];
  }
  G.k0.resize(m.n_gates, rows);
  int c = 0;
  for (int g = 0; g < m.n_gates; ++g) {
    G.k0.row(g) = K.row(c);  // l = 0 is the first move of gate g
    c += s.control_horizon[us(g)];
  }
  G.phi = pr.Phi;
  for (int r = 0; r < rows; ++r) {
    const int p = pr.row_pool[us(r)];
    G.row_pool[us(r)] = p;
    G.row_j[us(r)] = pr.row_j[us(r)];
    const double a = s.residual_pole[us(p)];
    const double t = pr.row_j[us(r)] * s.ts_s;
    G.row_decay[us(r)] = std::exp(-a * t);
    G.row_ramp[us(r)] = a == 0.0 ? t : -std::expm1(-a * t) / a;
  }
}

// The GPI observers, each pool's from its poles (or its noise model), into G and the report.
void design_observers(const PlantModel& m, const DesignSettings& s, Gains* out, DesignReport* rep) {
  Gains& G = *out;
  G.obs_kind = static_cast<int>(s.obs_kind);
  G.obs_rate_step_interval_s = s.obs_rate_step_interval_s;
  for (int p = 0; p < m.n_pools; ++p) {
    const std::size_t i = us(p);
    G.obs_poles[i] = s.obs_poles[i];
    G.residual_pole[i] = s.residual_pole[i];
    G.obs_noise_std_m[i] = s.obs_noise_std_m[i];
    G.obs_rate_step_m_s[i] = s.obs_rate_step_m_s[i];
    if (s.obs_kind == ObserverKind::kNoise) {
      const double q_psi = s.obs_rate_step_m_s[i] * s.obs_rate_step_m_s[i] / s.obs_rate_step_interval_s;
      rep->obs_kalman[i] = design_observer_for_noise(s.residual_pole[i], s.obs_poles[i], s.sensor_period_s,
                                                     s.obs_noise_std_m[i] * s.obs_noise_std_m[i], q_psi,
                                                     &G.obs_phi[i], &G.obs_l[i]);
    } else {
      design_observer(s.residual_pole[i], s.obs_poles[i], s.sensor_period_s, &G.obs_phi[i], &G.obs_l[i]);
      rep->obs_kalman[i] = false;
    }
    rep->obs_rates[i] = observer_rates(G.obs_phi[i], G.obs_l[i], s.sensor_period_s);
  }
  G.estimate_lpf_tau_s = s.estimate_lpf_tau_s;
  G.reference_tau_s = s.reference_tau_s;
  G.disturbance_tau_s = s.disturbance_tau_s;
  G.disturbance_filter_tau_s = s.disturbance_filter_tau_s;
}

// The held-gate patterns' laws, pattern 0 being k0 itself.
void fill_patterns(const PlantModel& m, const GpcProblem& pr, int rows, Gains* out) {
  Gains& G = *out;
  // Constraint patterns: one law per set of held gates (docs/ARCHITECTURE.md, "Limits").
  G.n_patterns = 1 << m.n_gates;
  PatternGains pg = pattern_gains(pr, m.n_gates);
  G.k_pattern = std::move(pg.first);
  G.k_total = std::move(pg.total);
  for (int g = 0; g < m.n_gates; ++g)  // nothing held: exactly the unconstrained law
    for (int r = 0; r < rows; ++r) G.k_pattern[us(g * rows + r)] = G.k0(g, r);
  G.g_first = first_move_columns(pr, m.n_gates);
}

// The report's closed-loop radii, warnings and unit-step moves.
void report_closed_loop(const PlantModel& m, const TsModel& tm, const GpcProblem& pr, const Gains& G, int n,
                        int rows, DesignReport* rep) {
  // Report: nominal closed loop of the unconstrained law, u(k) = u(k-1) + K0 (w - Phi z).
  rep->warnings.clear();
  Eigen::MatrixXd E = Eigen::MatrixXd::Zero(m.n_gates, n);
  for (int g = 0; g < m.n_gates; ++g) E(g, tm.offset[us(g)]) = 1.0;
  const Eigen::MatrixXd K0 = G.k0.topLeftCorner(m.n_gates, rows);
  const Eigen::MatrixXd Acl = tm.A + tm.B * (E - K0 * pr.Phi);
  Eigen::EigenSolver<Eigen::MatrixXd> es(Acl, false);
  rep->spectral_radius = es.eigenvalues().cwiseAbs().maxCoeff();
  if (rep->spectral_radius >= 1.0)
    rep->warnings.push_back(
        fmt::format("UNSTABLE: nominal closed-loop spectral radius {:.6f} >= 1", rep->spectral_radius));
  else if (rep->spectral_radius > 0.995)
    rep->warnings.push_back(
        fmt::format("marginal: nominal closed-loop spectral radius {:.6f} > 0.995", rep->spectral_radius));
  rep->pattern_radius.assign(us(G.n_patterns), 0.0);
  for (int mask = 0; mask < G.n_patterns; ++mask) {
    Eigen::MatrixXd Km(m.n_gates, rows);
    for (int g = 0; g < m.n_gates; ++g)
      for (int r = 0; r < rows; ++r) Km(g, r) = G.k_pattern[us((mask * m.n_gates + g) * rows + r)];
    const Eigen::MatrixXd Am = tm.A + tm.B * (E - Km * pr.Phi);
    rep->pattern_radius[us(mask)] =
        Eigen::EigenSolver<Eigen::MatrixXd>(Am, false).eigenvalues().cwiseAbs().maxCoeff();
    if (rep->pattern_radius[us(mask)] > 1.0 + 1e-9)
      rep->warnings.push_back(fmt::format("UNSTABLE with held-gate pattern {:#x}: spectral radius {:.6f}",
                                          mask, rep->pattern_radius[us(mask)]));
  }
  rep->unit_step_moves = Eigen::MatrixXd::Zero(m.n_gates, m.n_pools);
  for (int p = 0; p < m.n_pools; ++p)
    for (int r = 0; r < rows; ++r)
      if (pr.row_pool[us(r)] == p) rep->unit_step_moves.col(p) += K0.col(r);
}

// Each pool's PI, tuned by ITSE. False and *err on a PI gate that does not exist.
bool tune_pis(const PlantModel& m, const DesignSettings& s, Gains* out, DesignReport* rep, std::string* err) {
  Gains& G = *out;
  PiLoops closed_pis;
  for (int p = 0; p < m.n_pools; ++p) {
    const auto& po = s.obs_poles[us(p)];
    // (s - p1)(s - p2)(s - p3) = s^3 + l2 s^2 + l1 s + l0 (with the residual pole folded in).
    rep->obs_lambda[us(p)] = {-(po[0] + po[1] + po[2]) - s.residual_pole[us(p)],
                              po[0] * po[1] + po[0] * po[2] + po[1] * po[2], -po[0] * po[1] * po[2]};
    if (s.pi_gate[us(p)] < 0 || s.pi_gate[us(p)] >= m.n_gates) {
      *err = fmt::format("pool {}: PI gate {} does not exist", p + 1, s.pi_gate[us(p)] + 1);
      return false;
    }
    // Sequential loop closing: pool p's PI is tuned with the PIs of pools 0..p-1 already closed, on
    // every element of the canal; decentralised: on its own loop alone (the paper's baseline).
    PiResult pi = tune_pi_itse(m, p, s.pi_gate[us(p)], s.pi_step_m[us(p)], s.ts_s, s.pi_sim_step_s,
                               s.pi_robust_gain_scale, s.pi_robust_delay_scale,
                               s.pi_sequential ? &closed_pis : nullptr);
    if (s.pi_sequential && pi.itse < 1e29) {
      const auto i = us(closed_pis.n++);
      closed_pis.pool[i] = p;
      closed_pis.gate[i] = s.pi_gate[us(p)];
      closed_pis.kp[i] = pi.kp;
      closed_pis.ti_s[i] = pi.ti_s;
    }
    rep->pi[us(p)] = pi;
    G.pi_gate[us(p)] = s.pi_gate[us(p)];
    G.pi_kp[us(p)] = pi.kp;
    G.pi_ti_s[us(p)] = pi.ti_s;
    G.pi_itse[us(p)] = pi.itse;
    if (pi.itse >= 1e29) rep->warnings.push_back(fmt::format("pool {}: no stabilising PI found", p + 1));
  }
  return true;
}
}  // namespace

std::unique_ptr<Gains> design(const PlantModel& m, const DesignSettings& s, DesignReport* rep,
                              std::string* err) {
  if (!(s.ts_s > 0.0) || !(s.sensor_period_s > 0.0)) {
    *err = "ts_s and sensor_period_s must be > 0";
    return nullptr;
  }
  const double ratio = s.ts_s / s.sensor_period_s;
  if (std::abs(ratio - std::round(ratio)) > 1e-9 || ratio < 1.0) {
    *err =
        fmt::format("ts_s = {} must be a whole multiple of sensor_period_s = {}", s.ts_s, s.sensor_period_s);
    return nullptr;
  }
  TsModel tm = build_ts_model(m, s.ts_s);
  for (int g = 0; g < m.n_gates; ++g)
    if (tm.hist_len[us(g)] > kMaxHistoryTs) {
      *err = fmt::format("gate {}: dead time needs {} samples of history, capacity is {}", g + 1,
                         tm.hist_len[us(g)], kMaxHistoryTs);
      return nullptr;
    }
  for (int p = 0; p < m.n_pools; ++p)
    if (s.horizon[us(p)] < 1 || s.horizon[us(p)] > kMaxHorizon) {
      *err =
          fmt::format("pool {}: prediction horizon {} outside 1..{}", p + 1, s.horizon[us(p)], kMaxHorizon);
      return nullptr;
    }
  GpcProblem pr = build_gpc_problem(tm, m, s, err);
  if (!err->empty()) return nullptr;
  const auto rows = static_cast<int>(pr.G.rows());
  const auto n = static_cast<int>(tm.A.rows());
  if (rows > kMaxRows || n > kMaxStates) {
    *err =
        fmt::format("design too large: {} rows (max {}), {} states (max {})", rows, kMaxRows, n, kMaxStates);
    return nullptr;
  }
  // Unconstrained minimiser of J = |G du + f - w|^2_Q + |du|^2_R: du = (G'QG + R)^-1 G'Q (w - f).
  const Eigen::MatrixXd GtQ = pr.G.transpose() * pr.q.asDiagonal();
  Eigen::MatrixXd H = GtQ * pr.G;
  H.diagonal() += pr.r;
  Eigen::LLT<Eigen::MatrixXd> llt(H);
  if (llt.info() != Eigen::Success) {
    *err = "GPC Hessian is not positive definite (check the weights: lambda must be > 0)";
    return nullptr;
  }
  const Eigen::MatrixXd K = llt.solve(GtQ);
  auto gains = std::make_unique<Gains>();
  Gains& G = *gains;
  fill_gpc(m, s, tm, pr, K, n, rows, &G);
  design_observers(m, s, &G, rep);
  fill_patterns(m, pr, rows, &G);
  report_closed_loop(m, tm, pr, G, n, rows, rep);
  if (!tune_pis(m, s, &G, rep, err)) return nullptr;
  return gains;
}

}  // namespace acequia::control
