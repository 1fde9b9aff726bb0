#pragma once
// Offline design (runs in acequia-design, never in the loop; allocates freely):
//  - the Ts-rate state-space model of the chain and its step responses,
//  - the MIMO GPC first-move gains K0 and free-response matrix Phi (unconstrained receding horizon),
//  - the GPI observers, discretised at the sensor period (pole mapping, current estimator),
//  - per-pool PI gains minimising ITSE on the limited plant.
#include <Eigen/Dense>
#include <array>
#include <memory>
#include <string>
#include <vector>

#include "acequia/control/capacity.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

struct DesignSettings {
  std::string name = "paper";
  double ts_s = 10.0;
  double sensor_period_s = 1.0;
  std::array<int, kMaxPools> horizon{};          // prediction horizon N per pool
  std::array<int, kMaxGates> control_horizon{};  // Nu per gate
  std::array<double, kMaxPools> delta{};
  std::array<double, kMaxGates> lambda{};
  std::array<std::array<double, 3>, kMaxPools> obs_poles{};  // continuous, rad/s, negative real
  std::array<double, kMaxPools> residual_pole{};
  double estimate_lpf_tau_s = 60.0;
  std::array<int, kMaxPools> pi_gate{};       // the gate each pool's PI drives
  std::array<double, kMaxPools> pi_step_m{};  // step used for the ITSE tuning
  double pi_sim_step_s = 1.0;
  // Robust ITSE: only PIs that also settle on a plant with these gain and delay scales qualify
  // (1, 1: plain ITSE).
  double pi_robust_gain_scale = 1.0;
  double pi_robust_delay_scale = 1.0;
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
// ITSE of pool p under PI on gate g for a setpoint step, with the gate's rate and travel limits,
// over a horizon doubled until the integral converges (relative change < 1e-4).
double pi_itse(const PlantModel& m, int pool, int gate, double kp, double ti_s, double step_m, double ts_s,
               double sim_step_s, double* horizon_used_s = nullptr, bool* converged = nullptr);
// Spectral radius of the small-signal PI loop (limits inactive) of pool p on gate g at Ts.
double pi_linear_radius(const PlantModel& m, int pool, int gate, double kp, double ti_s, double ts_s);
// Whether a PI qualifies under the robust ITSE tuning on the mismatched plant `worst`: it settles
// there (large signal, with the limits) and its small-signal loop, with the gate motor's ramp as
// Ts/2 of extra dead time, has all poles within |z| <= 0.99.
bool pi_admissible(const PlantModel& worst, int pool, int gate, double kp, double ti_s, double step_m,
                   double ts_s, double sim_step_s, double nominal_itse);
PiResult tune_pi_itse(const PlantModel& m, int pool, int gate, double step_m, double ts_s, double sim_step_s,
                      double robust_gain_scale = 1.0, double robust_delay_scale = 1.0);

// Observer: discrete disturbance model and current-estimator gain for poles mapped z = e^{s h}.
void design_observer(double residual_pole, const std::array<double, 3>& poles_rad_s, double h,
                     Eigen::Matrix3d* phi, Eigen::Vector3d* l);

struct DesignReport {
  double spectral_radius = 0.0;     // nominal closed loop (unconstrained)
  Eigen::MatrixXd unit_step_moves;  // gates x pools: first move for a unit setpoint step
  std::array<std::array<double, 3>, kMaxPools> obs_lambda{};  // lambda2, lambda1, lambda0
  std::array<PiResult, kMaxPools> pi{};
  std::vector<std::string> warnings;
};

// The whole design. Returns nullptr and sets *err on an inconsistent model or settings.
std::unique_ptr<Gains> design(const PlantModel& m, const DesignSettings& s, DesignReport* report,
                              std::string* err);

}  // namespace acequia::control
