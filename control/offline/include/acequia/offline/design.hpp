#pragma once
// Offline design (runs in acequia-design, never in the loop; allocates freely):
//  - the Ts-rate state-space model of the chain and its step responses,
//  - the MIMO GPC first-move gains K0 and free-response matrix Phi (unconstrained receding horizon),
//  - the GPI observers, discretised at the sensor period (pole mapping, current estimator),
//  - per-pool PI gains minimising ITSE on the limited plant.
#include <Eigen/Dense>
#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "acequia/control/capacity.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

enum class ObserverKind : std::uint8_t { kPoles = 0, kNoise = 1 };
const char* observer_kind_name(ObserverKind k) noexcept;  // "poles", "noise"

struct DesignSettings {
  std::string name = "paper";
  double ts_s = 10.0;
  double sensor_period_s = 1.0;
  std::array<int, kMaxPools> horizon{};          // prediction horizon N per pool
  std::array<int, kMaxGates> control_horizon{};  // Nu per gate
  std::array<double, kMaxPools> delta{};
  std::array<double, kMaxGates> lambda{};
  std::array<double, kMaxPools> reference_tau_s{};           // GPC reference trajectory (Gains), 0: none
  std::array<double, kMaxPools> disturbance_tau_s{};         // plain GPC's disturbance model (Gains), 0:
  std::array<double, kMaxPools> disturbance_filter_tau_s{};  // held constant; its T filter
  std::array<std::array<double, 3>, kMaxPools> obs_poles{};  // continuous, rad/s, negative real
  std::array<double, kMaxPools> residual_pole{};
  // How the observer gain is chosen: kPoles places obs_poles; kNoise designs the steady-state Kalman
  // filter for the declared measurement noise and an offtake model (below), and uses obs_poles only
  // as the fastest it may be (so a noise-free declaration gives the pole placement).
  ObserverKind obs_kind = ObserverKind::kPoles;
  // kNoise: the measurement noise each pool's observer is designed for (white-equivalent standard
  // deviation, quantisation folded in as q^2/12) ...
  std::array<double, kMaxPools> obs_noise_std_m{};
  // ... and the disturbance: the residual's rate psi steps by obs_rate_step_m_s about once every
  // obs_rate_step_interval_s (a random walk of psi with intensity step^2 / interval).
  std::array<double, kMaxPools> obs_rate_step_m_s{};
  double obs_rate_step_interval_s = 3600.0;
  double estimate_lpf_tau_s = 60.0;
  std::array<int, kMaxPools> pi_gate{};       // the gate each pool's PI drives
  std::array<double, kMaxPools> pi_step_m{};  // step used for the ITSE tuning
  double pi_sim_step_s = 1.0;
  // Robust ITSE: only PIs that also settle on a plant with these gain and delay scales qualify
  // (1, 1: plain ITSE).
  double pi_robust_gain_scale = 1.0;
  double pi_robust_delay_scale = 1.0;
  // false: each pool's PI is tuned on its own loop (decentralised, the paper's baseline); true:
  // sequential loop closing, pool p's PI tuned and checked on the whole canal with the PIs of pools
  // 1..p-1 closed, so the couplings between the loops are in its ITSE and in its robustness checks.
  bool pi_sequential = false;
};

// Ts-rate model z(k+1) = A z + B u, y = C z; z = [pole-group states, per-gate u(k-1..k-L_g)].
// A pole group is the elements of one pool with the same pole; its state is sum_e c_e x_e.
struct TsModel {
  Eigen::MatrixXd A, B, C;
  int n_elements = 0;
  int n_groups = 0;
  std::vector<int> element_group;    // per element (ChainSim order)
  std::vector<double> element_coef;  // c_e
  std::vector<int> hist_len;         // L_g
  std::vector<int> offset;           // index of u_g(k-1) in z
};
TsModel build_ts_model(const PlantModel& m, double ts_s);

// Step responses S[p][g](j), j = 0..n: level p at k+j for a unit step on gate g from k.
std::vector<std::vector<std::vector<double>>> step_responses(const TsModel& tm, int n);

// The stacked GPC problem (for tests and the naive online baseline): y = G du + f.
struct GpcProblem {
  Eigen::MatrixXd G;    // rows x moves
  Eigen::MatrixXd Phi;  // rows x states (free response with du = 0)
  Eigen::VectorXd q;    // row weights (delta)
  Eigen::VectorXd r;    // move weights (lambda)
  std::vector<int> row_pool, row_j, move_gate, move_l;
  std::vector<int> n1;
};
GpcProblem build_gpc_problem(const TsModel& tm, const PlantModel& m, const DesignSettings& s,
                             std::string* err);

struct PiResult {
  double kp = 0.0, ti_s = 0.0, itse = 0.0, horizon_s = 0.0;
  int evaluations = 0;
  bool converged = false;
};
// PI loops already closed when another pool's PI is tuned (sequential loop closing).
struct PiLoops {
  int n = 0;
  std::array<int, kMaxPools> pool{}, gate{};
  std::array<double, kMaxPools> kp{}, ti_s{};
};
// ITSE of pool p under PI on gate g for a setpoint step, with the gate's rate and travel limits,
// over a horizon doubled until the integral converges (relative change < 1e-4). closed = nullptr or
// empty: on the pool's own loop (its elements from gate g); else on every element of the canal with
// the closed loops holding their levels (converged: every loop settled).
double pi_itse(const PlantModel& m, int pool, int gate, double kp, double ti_s, double step_m, double ts_s,
               double sim_step_s, double* horizon_used_s = nullptr, bool* converged = nullptr,
               const PiLoops* closed = nullptr);
// Spectral radius of the small-signal PI loop (limits inactive) of pool p on gate g at Ts, with the
// closed loops (as pi_itse) closed too.
double pi_linear_radius(const PlantModel& m, int pool, int gate, double kp, double ti_s, double ts_s,
                        const PiLoops* closed = nullptr);
// Whether a PI qualifies under the robust ITSE tuning on the mismatched plant `worst`: it settles
// there (large signal, with the limits) and its small-signal loop, with the gate motor's ramp as
// Ts/2 of extra dead time, has all poles within |z| <= 0.99.
bool pi_admissible(const PlantModel& worst, int pool, int gate, double kp, double ti_s, double step_m,
                   double ts_s, double sim_step_s, double nominal_itse, const PiLoops* closed = nullptr);
PiResult tune_pi_itse(const PlantModel& m, int pool, int gate, double step_m, double ts_s, double sim_step_s,
                      double robust_gain_scale = 1.0, double robust_delay_scale = 1.0,
                      const PiLoops* closed = nullptr);

// Observer: discrete disturbance model and current-estimator gain for poles mapped z = e^{s h}.
void design_observer(double residual_pole, const std::array<double, 3>& poles_rad_s, double h,
                     Eigen::Matrix3d* phi, Eigen::Vector3d* l);
// Observer for a declared noise: the steady-state Kalman current estimator of the residual and its
// rate, [r, psi], measured with variance r_var, psi a random walk of intensity q_psi [m^2/s^3]
// (psi1 is not estimated: its gain is 0). Falls back to design_observer() when that would be
// faster than the poles (noise-free declarations). Returns true when the Kalman gain was used.
bool design_observer_for_noise(double residual_pole, const std::array<double, 3>& poles_rad_s, double h,
                               double r_var, double q_psi, Eigen::Matrix3d* phi, Eigen::Vector3d* l);
// The continuous-time equivalents -ln|z| / h of the observer's error poles (slowest first).
std::array<double, 3> observer_rates(const Eigen::Matrix3d& phi, const Eigen::Vector3d& l, double h);

// Constraint patterns: the gains of the GPC with the gates of `held_mask` held (their moves removed
// from the problem: they keep their opening over the horizon), for every mask. first: the first
// move; total: the sum of all planned moves (where the plan takes the gate by the end of its control
// horizon). Row g of pattern m is zero for every gate g held in m. [mask][gate][row], 2^gates patterns.
struct PatternGains {
  std::vector<double> first, total;
};
PatternGains pattern_gains(const GpcProblem& pr, int n_gates);
// The unit response of every prediction row to a first move of each gate, held (rows x gates).
Eigen::MatrixXd first_move_columns(const GpcProblem& pr, int n_gates);

struct DesignReport {
  double spectral_radius = 0.0;  // nominal closed loop (unconstrained)
  // Per constraint pattern (held-gate mask): the nominal closed loop with those gates held. A pool
  // left with no free gate that acts on it keeps its open-loop pole (1 for an integrator).
  std::vector<double> pattern_radius;
  std::array<bool, kMaxPools> obs_kalman{};                  // kNoise: the Kalman gain was used
  std::array<std::array<double, 3>, kMaxPools> obs_rates{};  // observer error rates [1/s]
  Eigen::MatrixXd unit_step_moves;  // gates x pools: first move for a unit setpoint step
  std::array<std::array<double, 3>, kMaxPools> obs_lambda{};  // lambda2, lambda1, lambda0
  std::array<PiResult, kMaxPools> pi{};
  std::vector<std::string> warnings;
};

// The whole design. Returns nullptr and sets *err on an inconsistent model or settings.
std::unique_ptr<Gains> design(const PlantModel& m, const DesignSettings& s, DesignReport* report,
                              std::string* err);

}  // namespace acequia::control
