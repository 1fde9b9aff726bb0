#include "acequia/control/controller.hpp"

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
  g_ = &gains;
  n_pools_ = model.n_pools;
  n_gates_ = model.n_gates;
  m_ = static_cast<int>(m);
  for (int g = 0; g < n_gates_; ++g) {
    const Gate& gate = model.gates[idx(g)];
    lim_[idx(g)] = GateLimitsDev{gate.min_opening_m - gate.opening_op_m,
                                 gate.max_opening_m - gate.opening_op_m, gate.max_rate_m_s * gains.ts_s};
    if (gains.history_len[idx(g)] > kMaxHistoryTs) {
      *err = fmt::format("gate {} history {} exceeds capacity {}", g + 1, gains.history_len[idx(g)],
                         kMaxHistoryTs);
      return false;
    }
  }
  lpf_alpha_ = gains.estimate_lpf_tau_s > 0.0 ? std::exp(-gains.ts_s / gains.estimate_lpf_tau_s) : 0.0;
  started_ = false;
  return true;
}

void Controller::reset(const double* y, const double* u_applied) noexcept {
  // Internal model: element states zero, input history showing the measured openings as held
  // since ever. The measured levels then enter as the initial residual (bumpless start).
  for (int g = 0; g < n_gates_; ++g) {
    u_applied_[idx(g)] = u_applied[g];
    u_hist_[idx(g)].fill(u_applied[g]);
  }
  model_.reset_at_rest(u_applied);
  for (int p = 0; p < n_pools_; ++p) {
    y_last_[idx(p)] = y[p];
    r_[idx(p)] = y[p] - model_.level(p);
    xo_[idx(p)] = Eigen::Vector3d(r_[idx(p)], 0.0, 0.0);
    psi_acc_[idx(p)] = 0.0;
    psi_n_[idx(p)] = 0;
    psi_f_[idx(p)] = 0.0;
    pi_e_prev_[idx(p)] = 0.0;
    pi_active_[idx(p)] = false;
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
}

void Controller::advance_model() noexcept {
  if (advanced_) return;
  if (started_ && !fresh_) model_.step(u_applied_.data(), nullptr);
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
  }
}

void Controller::gpc_moves(const double* w, bool use_gpi, double* du) const noexcept {
  const Gains& G = *g_;
  // Controller state z(k): element states (equal at control instants to the sensor-rate model's),
  // then per gate u(k-1) .. u(k-L).
  std::array<double, kMaxStates> z{};
  for (int e = 0; e < G.n_elements; ++e)
    z[idx(G.element_group[idx(e)])] += G.element_coef[idx(e)] * model_.element_state(e);
  int n = G.n_groups;
  for (int g = 0; g < n_gates_; ++g)
    for (int l = 0; l < G.history_len[idx(g)]; ++l) z[idx(n++)] = u_hist_[idx(g)][idx(l)];
  // e = w - f - dist, then du = k0 e.
  std::array<double, kMaxRows> err{};
  for (int row = 0; row < G.n_rows; ++row) {
    double f = 0.0;
    for (int s = 0; s < G.n_states; ++s) f += G.phi(row, s) * z[idx(s)];
    const int p = G.row_pool[idx(row)];
    double dist = r_[idx(p)];
    if (use_gpi) dist = r_[idx(p)] * G.row_decay[idx(row)] + psi_f_[idx(p)] * G.row_ramp[idx(row)];
    err[idx(row)] = w[p] - f - dist;
  }
  for (int g = 0; g < n_gates_; ++g) {
    double s = 0.0;
    for (int row = 0; row < G.n_rows; ++row) s += G.k0(g, row) * err[idx(row)];
    du[g] = s;
  }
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
  }
  bool want_gpi = false, want_gpc = false, want_pi = false;
  for (int g = 0; g < n_gates_; ++g) {
    const GateDirective& d = dir[g];
    if (d.kind != GateDirective::Kind::kLaw) continue;
    want_gpi = want_gpi || d.law == Law::kGpcGpi;
    want_gpc = want_gpc || d.law == Law::kGpc;
    want_pi = want_pi || d.law == Law::kPi;
  }
  std::array<double, kMaxGates> du_gpi{}, du_gpc{}, du_pi{};
  if (want_gpi) gpc_moves(w, true, du_gpi.data());
  if (want_gpc) gpc_moves(w, false, du_gpc.data());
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
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    const GateLimitsDev& L = lim_[i];
    const GateDirective& gd = dir[g];
    double target = u_applied_[i];
    if (gd.kind == GateDirective::Kind::kFollow) {
      // The gate is not ours to move (stopped, local): the model takes what it measures.
      if (std::isfinite(gd.value_m)) target = gd.value_m;
    } else {
      double d = 0.0;
      if (gd.kind == GateDirective::Kind::kTowards) {
        d = std::isfinite(gd.value_m) ? gd.value_m - u_applied_[i] : 0.0;
      } else {
        switch (gd.law) {
          case Law::kGpcGpi:
            d = du_gpi[i];
            break;
          case Law::kGpc:
            d = du_gpc[i];
            break;
          case Law::kPi:
            d = du_pi[i];
            break;
          case Law::kHold:
            d = 0.0;
            break;
        }
      }
      if (!std::isfinite(d)) d = 0.0;  // cannot happen with finite gains; never move on garbage
      d = std::clamp(d, -L.max_move_m, L.max_move_m);
      target = std::clamp(u_applied_[i] + d, L.min_m, L.max_m);
    }
    u_applied_[i] = target;
    u[g] = target;
    // Shift the Ts-rate history: [0] becomes u(k) which is u(k-1) at the next control tick.
    auto& h = u_hist_[i];
    for (int l = kMaxHistoryTs - 1; l > 0; --l) h[idx(l)] = h[idx(l - 1)];
    h[0] = target;
  }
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
