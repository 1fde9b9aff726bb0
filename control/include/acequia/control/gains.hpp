#pragma once
// The offline design's result: static matrices the runtime executes, with their provenance.
// Fixed maximum sizes (Eigen matrices with compile-time maxima): the runtime never allocates.
// A Gains object is large (the free-response matrix alone is kMaxRows x kMaxStates): create it once
// at start-up on the heap, never on the stack of the loop.
#include <Eigen/Core>
#include <array>
#include <string>
#include <vector>

#include "acequia/control/capacity.hpp"

namespace acequia::control {

// 2: constraint patterns ([constraints]) and the observer's design basis ([observer] kind, noise).
inline constexpr int kGainsSchemaVersion = 2;

template <int MaxR, int MaxC>
using MatMax = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor, MaxR, MaxC>;

struct Gains {
  // --- provenance ---
  int schema_version = kGainsSchemaVersion;
  std::string tool_version;
  std::string site_name;
  std::string model_hash;  // sha256 of the canonical plant model (model_hash.hpp)
  std::string design_name;

  // --- dimensions and timing ---
  int n_pools = 0;
  int n_gates = 0;
  int n_states = 0;  // controller state: pole-group states then per-gate input history
  int n_groups = 0;
  int n_elements = 0;
  std::array<int, kMaxElements> element_group{};  // z[group] = sum of coef * element state
  std::array<double, kMaxElements> element_coef{};
  int n_rows = 0;  // stacked prediction rows
  double ts_s = 0.0;
  double sensor_period_s = 0.0;
  std::array<int, kMaxGates> history_len{};  // Ts samples of input history per gate in the state

  // --- GPC ---
  std::array<int, kMaxPools> n1{};       // first predicted sample per pool
  std::array<int, kMaxPools> horizon{};  // prediction horizon per pool (samples)
  std::array<int, kMaxGates> control_horizon{};
  std::array<double, kMaxPools> delta{};   // output weights
  std::array<double, kMaxGates> lambda{};  // move weights
  std::array<int, kMaxRows> row_pool{};
  std::array<int, kMaxRows> row_j{};
  MatMax<kMaxGates, kMaxRows> k0;            // first-move gains: du(k) = k0 (w - f - dist)
  MatMax<kMaxRows, kMaxStates> phi;          // free response: f = phi z(k)
  std::array<double, kMaxRows> row_decay{};  // residual r(k) * row_decay[row] ...
  std::array<double, kMaxRows> row_ramp{};   // ... + psi_hat * row_ramp[row]
  // Reference trajectory per pool [s]: the GPC approaches a new setpoint w along the first-order
  // path w_f(k+1) = a w_f(k) + (1 - a) w, a = exp(-ts_s / tau), and plans for it: row j's target is
  // w - a^j (w - w_f(k)). A setpoint prefilter (w_f never sees the levels), so the closed loop and
  // everything the designer checks about it are unchanged. 0: none (the paper's GPC, a step target).
  std::array<double, kMaxPools> reference_tau_s{};
  // Plain GPC's disturbance model per pool [s] (GPC+GPI uses its observer instead). 0, the default:
  // the residual y - model is held constant over the horizon (CARIMA noise 1/Delta, T = A). > 0: the
  // residual keeps changing as it did over the last control period, the change decaying with this
  // time constant: CARIMA noise T / ((1 - p z^-1) Delta), p = exp(-ts_s / tau), whose optimal
  // prediction is r(k) + v(k) (1 - p^j) / (1 - p) j samples ahead, v(k+1) = t v(k) + (p - t) dr(k),
  // dr(k) the change of the period-mean residual. The T filter T = 1 - t z^-1, t = exp(-ts_s /
  // disturbance_filter_tau_s) (0: T = 1), must be faster than the disturbance (filter < tau): it is
  // what keeps that rate, taken from differences, from amplifying noise into an unstable loop.
  std::array<double, kMaxPools> disturbance_tau_s{};
  std::array<double, kMaxPools> disturbance_filter_tau_s{};

  // --- GPI observers (per pool, discretised at the sensor period) ---
  std::array<std::array<double, 3>, kMaxPools> obs_poles{};  // continuous poles [rad/s] (provenance)
  std::array<double, kMaxPools> residual_pole{};             // a in dr/dt = -a r + psi
  std::array<Eigen::Matrix3d, kMaxPools> obs_phi{};          // disturbance model transition
  std::array<Eigen::Vector3d, kMaxPools> obs_l{};            // current-estimator gain
  double estimate_lpf_tau_s = 60.0;                          // low-pass on the period-averaged rate
  // The observer's design basis (provenance): 0 pole placement, 1 Kalman for a declared noise.
  int obs_kind = 0;
  std::array<double, kMaxPools> obs_noise_std_m{};    // kind 1: the measurement noise designed for
  std::array<double, kMaxPools> obs_rate_step_m_s{};  // kind 1: the rate step of the offtake model ...
  double obs_rate_step_interval_s = 3600.0;           // ... about once per this interval

  // --- constraint patterns (the constraint-aware law, docs/ARCHITECTURE.md "Limits") ---
  // For every set of held gates (bit g of the mask: gate g held, its moves taken out of the GPC
  // problem), the first-move gains of the remaining gates: du = K_mask (w - f - dist - g_first d_held).
  // [mask][gate][row], 2^n_gates x n_gates x n_rows; pattern 0 is k0. Sized at load (start-up),
  // read-only in the loop.
  int n_patterns = 0;
  std::vector<double> k_pattern;
  // The same layout: the sum of all the pattern's planned moves, i.e. where the plan takes the gate by
  // the end of its control horizon (a plan past the travel means the gate will saturate).
  std::vector<double> k_total;
  MatMax<kMaxRows, kMaxGates> g_first;  // each row's response to a unit first move of each gate, held

  // --- PI baseline (per pool, on its control gate) ---
  std::array<int, kMaxPools> pi_gate{};
  std::array<double, kMaxPools> pi_kp{};
  std::array<double, kMaxPools> pi_ti_s{};
  std::array<double, kMaxPools> pi_itse{};  // the ITSE value reached (provenance)
};

}  // namespace acequia::control
