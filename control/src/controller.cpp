#include "acequia/control/controller.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

namespace acequia::control {

const char* law_name(Law l) noexcept {
  switch (l) {
    case Law::kGpcGpi:
      return "gpc-gpi";
    case Law::kGpc:
      return "gpc";
    case Law::kPi:
      return "pi";
    case Law::kHold:
      return "hold";
  }
  return "?";
}

const char* disturbance_model_error(double tau_s, double filter_tau_s, bool* filter_key) noexcept {
  *filter_key = false;
  if (!(tau_s >= 0.0) || !std::isfinite(tau_s)) return "must be >= 0 (0: the residual held constant)";
  *filter_key = true;
  if (!(filter_tau_s >= 0.0) || !std::isfinite(filter_tau_s)) return "must be >= 0";
  if (tau_s == 0.0 && filter_tau_s != 0.0)
    return "needs disturbance_tau_s > 0 (a residual held constant has no change to filter)";
  if (tau_s > 0.0 && !(filter_tau_s < tau_s))
    return "must be below disturbance_tau_s (the T filter faster than the disturbance it filters)";
  return nullptr;
}

bool Controller::init(const PlantModel& model, const Gains& gains, std::string* err) {
  if (gains.n_pools != model.n_pools || gains.n_gates != model.n_gates) {
    *err = fmt::format("gains are for {} pools / {} gates, the site has {} / {}", gains.n_pools,
                       gains.n_gates, model.n_pools, model.n_gates);
    return false;
  }
  const double ratio = gains.ts_s / gains.sensor_period_s;
  const long m = std::lround(ratio);
  if (m < 1 || std::abs(ratio - static_cast<double>(m)) > 1e-9) {
    *err = fmt::format("ts_s = {} must be a whole multiple of sensor_period_s = {}", gains.ts_s,
                       gains.sensor_period_s);
    return false;
  }
  // Strip the offtakes: they are unmeasured, the controller's model does not know them.
  PlantModel internal = model;
  for (int p = 0; p < internal.n_pools; ++p) internal.pools[idx(p)].has_offtake = false;
  if (!model_.configure(internal, gains.sensor_period_s, err)) return false;
  if (model_.n_elements() != gains.n_elements) {
    *err = fmt::format("gains map {} model elements, the site has {}", gains.n_elements, model_.n_elements());
    return false;
  }
  const std::size_t want = (std::size_t{1} << us(model.n_gates)) * us(model.n_gates) * us(gains.n_rows);
  if (gains.n_patterns != (1 << model.n_gates) || gains.k_pattern.size() != want ||
      gains.k_total.size() != want || gains.g_first.rows() != gains.n_rows ||
      gains.g_first.cols() != model.n_gates) {
    *err = fmt::format("gains carry {} constraint patterns of {} values, {} gates need {} of {}",
                       gains.n_patterns, gains.k_pattern.size(), model.n_gates, 1 << model.n_gates, want);
    return false;
  }
  g_ = &gains;
  for (int r = 0; r < gains.n_rows; ++r)  // offset of each row in its pool's window
    row_off_[idx(r)] =
        r > 0 && gains.row_pool[idx(r)] == gains.row_pool[idx(r - 1)] ? row_off_[idx(r - 1)] + 1 : 0;
  n_pools_ = model.n_pools;
  n_gates_ = model.n_gates;
  m_ = static_cast<int>(m);
  for (int g = 0; g < n_gates_; ++g) {
    const Gate& gate = model.gates[idx(g)];
    lim_[idx(g)] = GateLimitsDev{gate.min_opening_m - gate.opening_op_m,
                                 gate.max_opening_m - gate.opening_op_m, gate.max_rate_m_s * gains.ts_s};
    rate_m_s_[idx(g)] = gate.max_rate_m_s;
    if (gains.history_len[idx(g)] > kMaxHistoryTs) {
      *err = fmt::format("gate {} history {} exceeds capacity {}", g + 1, gains.history_len[idx(g)],
                         kMaxHistoryTs);
      return false;
    }
  }
  lpf_alpha_ = gains.estimate_lpf_tau_s > 0.0 ? std::exp(-gains.ts_s / gains.estimate_lpf_tau_s) : 0.0;
  for (int p = 0; p < n_pools_; ++p) {
    const double tau = gains.reference_tau_s[idx(p)];
    if (!(tau >= 0.0) || !std::isfinite(tau)) {
      *err = fmt::format("pool {}: reference_tau_s {} must be >= 0", p + 1, tau);
      return false;
    }
    ref_a_[idx(p)] = tau > 0.0 ? std::exp(-gains.ts_s / tau) : 0.0;
  }
  for (int p = 0; p < n_pools_; ++p) {
    const double tau = gains.disturbance_tau_s[idx(p)], tf = gains.disturbance_filter_tau_s[idx(p)];
    bool fk = false;
    if (const char* why = disturbance_model_error(tau, tf, &fk)) {
      *err = fmt::format("pool {}: {} {} (disturbance_tau_s {} s, disturbance_filter_tau_s {} s)", p + 1,
                         fk ? "disturbance_filter_tau_s" : "disturbance_tau_s", why, tau, tf);
      return false;
    }
    dist_p_[idx(p)] = tau > 0.0 ? std::exp(-gains.ts_s / tau) : 0.0;
    dist_t_[idx(p)] = tf > 0.0 ? std::exp(-gains.ts_s / tf) : 0.0;
  }
  for (int r = 0; r < gains.n_rows; ++r) {
    const int p = gains.row_pool[idx(r)];
    row_ref_[idx(r)] = ref_a_[idx(p)] > 0.0 ? std::pow(ref_a_[idx(p)], gains.row_j[idx(r)]) : 0.0;
    const double pd = dist_p_[idx(p)];
    row_dist_[idx(r)] = pd > 0.0 ? (1.0 - std::pow(pd, gains.row_j[idx(r)])) / (1.0 - pd) : 0.0;
  }
  started_ = false;
  return true;
}

void Controller::reset(const double* y, const double* u_applied) noexcept {
  // Internal model: element states zero, input history showing the measured openings as held
  // since ever. The measured levels then enter as the initial residual (bumpless start).
  for (int g = 0; g < n_gates_; ++g) {
    u_applied_[idx(g)] = u_applied[g];
    u_motor_[idx(g)] = u_applied[g];
    u_hist_[idx(g)].fill(u_applied[g]);
  }
  model_.reset_at_rest(u_applied);
  for (int p = 0; p < n_pools_; ++p) {
    y_last_[idx(p)] = y[p];
    w_ref_[idx(p)] = std::isfinite(y[p]) ? y[p] : 0.0;
    r_[idx(p)] = y[p] - model_.level(p);
    xo_[idx(p)] = Eigen::Vector3d(r_[idx(p)], 0.0, 0.0);
    psi_acc_[idx(p)] = 0.0;
    psi_n_[idx(p)] = 0;
    psi_f_[idx(p)] = 0.0;
    pi_e_prev_[idx(p)] = 0.0;
    pi_active_[idx(p)] = false;
    reset_disturbance(p);
  }
  started_ = true;
  fresh_ = true;
  advanced_ = false;
}

void Controller::reset_pool(int p, double y) noexcept {
  const std::size_t i = idx(p);
  y_last_[i] = y;
  r_[i] = y - model_.level(p);
  xo_[i] = Eigen::Vector3d(r_[i], 0.0, 0.0);
  psi_acc_[i] = 0.0;
  psi_n_[i] = 0;
  psi_f_[i] = 0.0;
  pi_e_prev_[i] = 0.0;
  pi_active_[i] = false;
  reset_disturbance(p);
}

void Controller::reset_disturbance(int p) noexcept {
  // The residual as it is now, not changing: the first period's change is measured from it.
  const std::size_t i = idx(p);
  r_mean_[i] = r_[i];
  r_acc_[i] = 0.0;
  r_n_[i] = 0;
  dist_v_[i] = 0.0;
}

void Controller::advance_model() noexcept {
  if (advanced_) return;
  if (started_ && !fresh_) {
    // The gate motors travel to their targets at their rated speed: the model is fed each gate's
    // mean opening over the period, p0 -> target at the rate, reached after t = |target - p0| / rate:
    // mean = (t (p0 + target) / 2 + (h - t) target) / h (t >= h: p0 + rate h / 2 towards the target).
    // Fed the target as a step instead, the residual would show every move's ramp as a transient.
    std::array<double, kMaxGates> mean{};
    const double h = g_->sensor_period_s;
    for (int g = 0; g < n_gates_; ++g) {
      const std::size_t i = idx(g);
      const double p0 = u_motor_[i], d = u_applied_[i] - p0, rate = rate_m_s_[i];
      const double t = rate > 0.0 ? std::abs(d) / rate : 0.0;
      if (t >= h) {
        const double step = std::copysign(rate * h, d);
        mean[i] = p0 + 0.5 * step;
        u_motor_[i] = p0 + step;
      } else {
        mean[i] = (t * (p0 + u_applied_[i]) / 2.0 + (h - t) * u_applied_[i]) / h;
        u_motor_[i] = u_applied_[i];
      }
    }
    model_.step(mean.data(), nullptr);
  }
  fresh_ = false;
  advanced_ = true;
}

void Controller::on_sensor(const double* y, const bool* valid) noexcept {
  advance_model();
  advanced_ = false;
  for (int p = 0; p < n_pools_; ++p) {
    const std::size_t i = idx(p);
    if (valid != nullptr && !valid[p]) continue;  // hold: nothing bad enters the observer
    y_last_[i] = y[p];
    r_[i] = y[p] - model_.level(p);
    // Current estimator: predict with the disturbance model, correct with the new residual.
    const Eigen::Vector3d xp = g_->obs_phi[i] * xo_[i];
    xo_[i] = xp + g_->obs_l[i] * (r_[i] - xp(0));
    psi_acc_[i] += xo_[i](1);
    psi_n_[i] += 1;
    r_acc_[i] += r_[i];
    r_n_[i] += 1;
  }
}

double Controller::limited(int g, double d) const noexcept {
  const GateLimitsDev& L = lim_[idx(g)];
  const double u = u_applied_[idx(g)];
  if (!std::isfinite(d)) d = 0.0;  // cannot happen with finite gains; never move on garbage
  d = std::clamp(d, -L.max_move_m, L.max_move_m);
  return std::clamp(u + d, L.min_m, L.max_m) - u;
}

void Controller::gpc_moves(const double* w, bool use_gpi, const bool* mine, const bool* fixed,
                           double* du) noexcept {
  const Gains& G = *g_;
  // Controller state z(k): element states (equal at control instants to the sensor-rate model's),
  // then per gate u(k-1) .. u(k-L).
  std::array<double, kMaxStates> z{};
  for (int e = 0; e < G.n_elements; ++e)
    z[idx(G.element_group[idx(e)])] += G.element_coef[idx(e)] * model_.element_state(e);
  int n = G.n_groups;
  for (int g = 0; g < n_gates_; ++g)
    for (int l = 0; l < G.history_len[idx(g)]; ++l) z[idx(n++)] = u_hist_[idx(g)][idx(l)];
  // err = w - f - dist. The disturbance is, for plain GPC, the residual held over the horizon or, with
  // its disturbance model, the residual plus its predicted change v (1 - p^j) / (1 - p); with the
  // observers, their estimate of it continued along the disturbance model: r_hat e^(-a t) plus
  // psi_hat (1 - e^(-a t)) / a. The estimate r_hat, not the raw residual: the observer designed for
  // the declared noise is what keeps sensor noise off the gates.
  std::array<double, kMaxRows> err{};
  for (int row = 0; row < G.n_rows; ++row) {
    double f = 0.0;
    for (int s = 0; s < G.n_states; ++s) f += G.phi(row, s) * z[idx(s)];
    const int p = G.row_pool[idx(row)];
    double dist = r_[idx(p)] + dist_v_[idx(p)] * row_dist_[idx(row)];
    if (use_gpi) dist = xo_[idx(p)](0) * G.row_decay[idx(row)] + psi_f_[idx(p)] * G.row_ramp[idx(row)];
    double target = w[p];  // the setpoint, or the reference trajectory's point j samples ahead
    if (row_ref_[idx(row)] != 0.0) target -= row_ref_[idx(row)] * (w[p] - w_ref_[idx(p)]);
    err[idx(row)] = target - f - dist;
  }
  const int rows = G.n_rows;
  if (limit_mode_ == LimitMode::kClip) {
    for (int g = 0; g < n_gates_; ++g) {
      if (!mine[g]) continue;
      double s = 0.0;
      for (int row = 0; row < rows; ++row) s += G.k0(g, row) * err[idx(row)];
      du[g] = limited(g, s);
    }
    return;
  }
  if (limit_mode_ == LimitMode::kSolver && solver_ != nullptr) {
    std::array<double, kMaxGates> out{};
    const MoveProblem pb{err.data(), u_applied_.data(), lim_.data(), fixed, du, n_gates_, rows};
    solver_->solve(pb, out.data());
    for (int g = 0; g < n_gates_; ++g)
      if (mine[g]) du[g] = limited(g, out[idx(g)]);
    return;
  }
  // Constraint patterns. The gates this law does not drive move by their known first move and then
  // hold: their effect on the prediction, g_first d, leaves the error, and their moves leave the
  // problem (held-gate mask). The free gates get the gains of that pattern. A free gate whose move
  // would leave its travel goes to its limit and is held there. One pushed hard at a limit — its
  // first move at the rate limit, towards that limit, and its plan taking it past the limit within
  // its control horizon — is planned as what it will do: travel at its rate to that limit and stay
  // (the QP's answer), so the others plan around where it really gets to, not around a plan it
  // cannot carry out. A plan that ends past the limit with a first move below the rate is left free:
  // the receding horizon revises it before it gets there, and planning it as a full-rate ramp made
  // the law switch between the two plans — a 200 s limit cycle with gate 2 working 1-2 cm below its
  // limit at 130 % flow on the hydraulic plant (test Limits.NoLimitCycleCloseToATravelLimit). A plan that
  // first moves away from the limit it ends beyond is left free: the QP moves such a gate away now and comes
  // back later, and planning it as a ramp to the limit instead pinned it there (a limit cycle, or a standing
  // offset, at 130 % flow on the hydraulic plant; docs/HYDRAULICS.md). A ramp that cannot move (the gate is
  // at that limit already) moves nothing: its first move is zero, not the free plan's. Either way it joins
  // the mask with those known moves and the others are recomputed. The mask only grows: at most n_gates + 1
  // passes, each at most n_gates x n_rows, plus n_rows x control horizon per ramp.
  unsigned mask = 0;
  auto hold = [&](int g, double d) {
    mask |= 1U << g;
    if (d != 0.0)
      for (int row = 0; row < rows; ++row) err[idx(row)] -= G.g_first(row, g) * d;
  };
  // The response of row r to gate g's move l periods ahead is the first move's, l samples earlier in
  // the same pool's window (zero before the window: no gate reaches the pool sooner).
  auto ramp = [&](int g, double target) {
    mask |= 1U << g;
    const GateLimitsDev& L = lim_[idx(g)];
    double u = u_applied_[idx(g)];
    du[g] = 0.0;
    for (int l = 0; l < G.control_horizon[idx(g)]; ++l) {
      const double d = std::clamp(target - u, -L.max_move_m, L.max_move_m);
      if (d == 0.0) break;
      if (l == 0) du[g] = d;
      u += d;
      for (int row = 0; row < rows; ++row)
        if (row_off_[idx(row)] >= l) err[idx(row)] -= G.g_first(row - l, g) * d;
    }
  };
  for (int g = 0; g < n_gates_; ++g)
    if (fixed[g]) hold(g, du[g]);
  int passes = 0;
  for (int pass = 0; pass <= n_gates_; ++pass) {
    ++passes;
    const std::ptrdiff_t base = static_cast<std::ptrdiff_t>(mask) * n_gates_ * rows;
    bool grew = false;
    for (int g = 0; g < n_gates_; ++g) {
      if (!mine[g] || ((mask >> g) & 1U) != 0) continue;
      const double* kf = G.k_pattern.data() + base + static_cast<std::ptrdiff_t>(g) * rows;
      const double* kt = G.k_total.data() + base + static_cast<std::ptrdiff_t>(g) * rows;
      double s = 0.0, total = 0.0;
      for (int row = 0; row < rows; ++row) {
        s += kf[row] * err[idx(row)];
        total += kt[row] * err[idx(row)];
      }
      const double d = limited(g, s);
      du[g] = d;
      const GateLimitsDev& L = lim_[idx(g)];
      const double u0 = u_applied_[idx(g)];
      const double want = u0 + std::clamp(std::isfinite(s) ? s : 0.0, -L.max_move_m, L.max_move_m);
      const double end = u0 + (std::isfinite(total) ? total : 0.0);
      if (want > L.max_m || want < L.min_m) {
        hold(g, d);
        grew = true;
      } else if (std::fabs(s) >= L.max_move_m && ((end > L.max_m && s > 0.0) || (end < L.min_m && s < 0.0))) {
        ramp(g, end > L.max_m ? L.max_m : L.min_m);
        grew = true;
      }
    }
    if (!grew) break;
  }
  max_passes_ = std::max(max_passes_, passes);
  if (mask != 0) ++constrained_ticks_;
}

void Controller::pi_moves(const double* w, double* du) noexcept {  // RT-safe
  const Gains& G = *g_;
  for (int g = 0; g < n_gates_; ++g) du[g] = 0.0;
  for (int p = 0; p < n_pools_; ++p) {
    const std::size_t i = idx(p);
    const double e = w[p] - y_last_[i];
    const double kp = G.pi_kp[i];
    // Velocity form on the applied opening: limiting the output can never wind it up.
    du[G.pi_gate[i]] += kp * (e - pi_e_prev_[i]) + kp * G.ts_s / G.pi_ti_s[i] * e;
    pi_e_prev_[i] = e;
  }
}

void Controller::on_control(const double* w, Law law, double* u) noexcept {
  std::array<GateDirective, kMaxGates> d{};
  for (int g = 0; g < n_gates_; ++g) d[idx(g)].law = law;
  on_control(w, d.data(), u);
}

void Controller::on_control(const double* w, const GateDirective* dir, double* u) noexcept {
  // Close the averaging window and low-pass the observers' rate estimate.
  for (int p = 0; p < n_pools_; ++p) {
    const std::size_t i = idx(p);
    if (psi_n_[i] > 0) {
      const double avg = psi_acc_[i] / psi_n_[i];
      psi_f_[i] = lpf_alpha_ * psi_f_[i] + (1.0 - lpf_alpha_) * avg;
    }
    psi_acc_[i] = 0.0;
    psi_n_[i] = 0;
    // Plain GPC's disturbance model: the period-mean residual's change dr and the predicted change
    // v(k+1|k) = t v(k|k-1) + (p - t) dr (the CARIMA predictor with T = 1 - t z^-1). A period without
    // a valid sample has no innovation: v(k+1|k) = p v(k|k-1). Without the model p = t = 0, v stays 0.
    if (r_n_[i] > 0) {
      const double mean = r_acc_[i] / r_n_[i];
      const double dr = mean - r_mean_[i];
      r_mean_[i] = mean;
      dist_v_[i] = dist_t_[i] * dist_v_[i] + (dist_p_[i] - dist_t_[i]) * dr;
    } else {
      dist_v_[i] = dist_p_[i] * dist_v_[i];
    }
    r_acc_[i] = 0.0;
    r_n_[i] = 0;
    // The reference trajectory's step towards the setpoint (w_f(k) from w_f(k-1)); without one it
    // is the setpoint. A setpoint that is not a number leaves it where it is.
    if (std::isfinite(w[p]))
      w_ref_[i] = ref_a_[i] > 0.0 ? ref_a_[i] * w_ref_[i] + (1.0 - ref_a_[i]) * w[p] : w[p];
  }
  bool want_pi = false;
  std::array<bool, kMaxGates> gpi{}, gpc{}, fixed{};
  for (int g = 0; g < n_gates_; ++g) {
    const GateDirective& d = dir[g];
    const bool law = d.kind == GateDirective::Kind::kLaw;
    gpi[idx(g)] = law && d.law == Law::kGpcGpi;
    gpc[idx(g)] = law && d.law == Law::kGpc;
    want_pi = want_pi || (law && d.law == Law::kPi);
  }
  std::array<double, kMaxGates> du_pi{}, du{};
  if (want_pi) {
    // Bumpless entry into PI: no proportional kick from a stale previous error.
    for (int p = 0; p < n_pools_; ++p) {
      const int g = g_->pi_gate[idx(p)];
      const bool pi_now = dir[g].kind == GateDirective::Kind::kLaw && dir[g].law == Law::kPi;
      if (pi_now && !pi_active_[idx(p)]) pi_e_prev_[idx(p)] = w[p] - y_last_[idx(p)];
    }
    pi_moves(w, du_pi.data());
  }
  for (int p = 0; p < n_pools_; ++p) {
    const int g = g_->pi_gate[idx(p)];
    pi_active_[idx(p)] = dir[g].kind == GateDirective::Kind::kLaw && dir[g].law == Law::kPi;
  }
  // The gates no GPC drives first: their moves are known before the GPC plans around them.
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    const GateDirective& gd = dir[g];
    if (gpi[i] || gpc[i]) continue;
    double d = 0.0;
    if (gd.kind == GateDirective::Kind::kFollow) {
      // The gate is not ours to move (stopped, local): the model takes what it measures.
      d = std::isfinite(gd.value_m) ? gd.value_m - u_applied_[i] : 0.0;
    } else if (gd.kind == GateDirective::Kind::kTowards) {
      d = limited(g, std::isfinite(gd.value_m) ? gd.value_m - u_applied_[i] : 0.0);
    } else if (gd.law == Law::kPi) {
      d = limited(g, du_pi[i]);
    }
    du[i] = d;
    fixed[i] = true;
  }
  // Each GPC variant plans around the fixed gates; the other variant's gates count as free in it.
  bool any_gpi = false, any_gpc = false;
  for (int g = 0; g < n_gates_; ++g) {
    any_gpi = any_gpi || gpi[idx(g)];
    any_gpc = any_gpc || gpc[idx(g)];
  }
  if (any_gpi) gpc_moves(w, true, gpi.data(), fixed.data(), du.data());
  if (any_gpc) gpc_moves(w, false, gpc.data(), fixed.data(), du.data());
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    const double target = u_applied_[i] + du[i];
    u_applied_[i] = target;
    u[g] = target;
    // Shift the Ts-rate history: [0] becomes u(k) which is u(k-1) at the next control tick.
    auto& h = u_hist_[i];
    for (int l = kMaxHistoryTs - 1; l > 0; --l) h[idx(l)] = h[idx(l - 1)];
    h[0] = target;
  }
}

const char* limit_mode_name(LimitMode m) noexcept {
  switch (m) {
    case LimitMode::kClip:
      return "clip";
    case LimitMode::kPatterns:
      return "patterns";
    case LimitMode::kSolver:
      return "qp";
  }
  return "?";
}

bool parse_limit_mode(const std::string& s, LimitMode* m) noexcept {
  for (auto x : {LimitMode::kClip, LimitMode::kPatterns, LimitMode::kSolver})
    if (s == limit_mode_name(x)) {
      *m = x;
      return true;
    }
  return false;
}

bool parse_law(const std::string& s, Law* law) noexcept {
  for (auto l : {Law::kGpcGpi, Law::kGpc, Law::kPi, Law::kHold})
    if (s == law_name(l)) {
      *law = l;
      return true;
    }
  return false;
}

}  // namespace acequia::control
