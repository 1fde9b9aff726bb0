#pragma once
// Runs a scenario against the simulated canal in virtual time, as fast as possible, through the
// same ControlLoop the firmware uses. Metrics are computed on the fine-step (noise-free) levels.
#include <array>
#include <string>
#include <vector>

#include "acequia/control/controller.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/metrics.hpp"
#include "acequia/control/model.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/sim/scenario.hpp"

namespace acequia::sim {

struct TraceRow {
  double t_s = 0.0;
  std::array<double, control::kMaxPools> level_m{}, setpoint_m{}, dist_rate_m_s{}, true_level_m{};
  std::array<double, control::kMaxGates> command_m{}, position_m{};
  std::array<const char*, control::kMaxGates> mode{};  // what drives each gate (law, manual, fault-hold, ...)
};

struct RunResult {
  std::string scenario;
  control::Law law = control::Law::kGpcGpi;
  int n_pools = 0, n_gates = 0;
  std::array<control::PoolMetrics, control::kMaxPools> metrics{};
  std::array<double, control::kMaxPools> max_abs_du_m{};  // of the pool's own gate, per control move
  std::array<double, control::kMaxPools> max_abs_u_m{};  // of the pool's own gate, from its operating opening
  std::array<double, control::kMaxPools> final_abs_dev_m{};     // mean |level - setpoint| over the last 5 min
  std::array<double, control::kMaxGates> max_gate_speed_m_s{};  // measured travel rate
  std::array<double, control::kMaxGates> max_gate_excursion_m{};  // measured |opening - operating|
  std::vector<TraceRow> trace;                                    // at the sensor rate
};

// Throws config::ConfigError if the scenario does not fit the site.
RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, bool keep_trace);

}  // namespace acequia::sim
