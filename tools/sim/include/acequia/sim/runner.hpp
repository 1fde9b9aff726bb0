#pragma once
// Runs a scenario against the simulated canal in virtual time, as fast as possible, through the
// same ControlLoop the firmware uses. Metrics are computed on the fine-step (noise-free) levels.
// The plant is the scenario's (Scenario::plant_spec: linear by default, or saint-venant); operator
// gate commands of the scenario (gate_opening, gate_auto) are submitted to the loop like the control
// socket's, applied at its next tick.
#include <array>
#include <string>
#include <vector>

#include "acequia/formats/toml_util.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/metrics.hpp"
#include "acequia/control/model.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/formats/scenario.hpp"

namespace acequia::sim {

using formats::Scenario;

struct TraceRow {
  double t_s = 0.0;
  std::array<double, control::kMaxPools> level_m{}, setpoint_m{}, dist_rate_m_s{}, true_level_m{};
  std::array<double, control::kMaxGates> command_m{}, position_m{};
  std::array<const char*, control::kMaxGates> mode{};  // what drives each gate (law, manual, fault-hold, ...)
};

// The plant refused to go on (a pool ran dry, near-critical flow, Newton failed): the run stopped.
// what() names the scenario, the plant and the plant's own message (pool, node, time).
class PlantFailure : public formats::ConfigError {
 public:
  using formats::ConfigError::ConfigError;
};

struct RunResult {
  std::string scenario;
  control::Law law = control::Law::kGpcGpi;
  std::string plant;  // its describe() line
  sim_hal::PlantKind plant_kind = sim_hal::PlantKind::kLinear;
  double flow_scale = 1.0;
  long plant_notices = 0;   // non-fatal plant events (a gate's heads reversed)
  std::string last_notice;  // the latest of them
  std::array<double, control::kMaxGates> initial_opening_m{};  // the plant's operating openings
  int n_pools = 0, n_gates = 0;
  std::array<control::PoolMetrics, control::kMaxPools> metrics{};
  std::array<double, control::kMaxPools> max_abs_du_m{};  // of the pool's own gate, per control move
  // Of the pool's own gate, from its operating opening (the plant's initial opening: the site's
  // opening_op_m on the linear plant).
  std::array<double, control::kMaxPools> max_abs_u_m{};
  std::array<double, control::kMaxPools> final_abs_dev_m{};     // mean |level - setpoint| over the last 5 min
  std::array<double, control::kMaxGates> max_gate_speed_m_s{};  // measured travel rate
  std::array<double, control::kMaxGates> max_gate_excursion_m{};            // measured |opening - initial|
  std::array<double, control::kMaxGates> min_opening_m{}, max_opening_m{};  // measured, absolute
  // Actuator wear, from the measured openings at the fine step: travel per hour of run, reversals.
  std::array<double, control::kMaxGates> gate_travel_m_per_h{};
  std::array<long, control::kMaxGates> gate_reversals{};
  control::LimitMode limits = control::LimitMode::kPatterns;
  long qp_iterations_max = 0;  // limits = qp: the most ADMM iterations one solve took
  // The scenario's sensors are noisier than the site declares: the supervision followed the scenario,
  // the observers were designed for less.
  std::vector<std::string> warnings;
  std::vector<TraceRow> trace;  // at the sensor rate
};

struct RunOptions {
  bool keep_trace = false;
  // How the GPC meets the gate limits: the constraint-aware law (default), the old clip, or the
  // online QP baseline (control::QpBaseline, rebuilt from the site and the gains).
  control::LimitMode limits = control::LimitMode::kPatterns;
};

// Throws formats::ConfigError if the scenario does not fit the site (or its plant cannot be made),
// PlantFailure if the plant stops the run.
RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, bool keep_trace);
RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, const RunOptions& opt);

}  // namespace acequia::sim
