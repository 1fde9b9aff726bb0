#pragma once
// Scenario files (TOML): what happens to the simulated canal -- duration, plant perturbation,
// sensor noise and quantisation, setpoint steps, offtakes, sensor and gate faults. Read by the
// scenario runner (acequia-sim), the firmware's simulated HAL and the bench rig.
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::sim {

struct SetpointEvent {
  double t_s = 0.0;
  int pool = 0;         // 0-based
  double step_m = 0.0;  // relative to the operating level
};

struct Scenario {
  std::string path;
  std::string name;
  std::string description;
  std::string site_path;  // resolved; empty: the runner's --site
  double duration_s = 0.0;
  double gain_scale = 1.0;
  double delay_scale = 1.0;
  sim_hal::SimSettings sim;
  std::vector<SetpointEvent> setpoints;
  std::vector<sim_hal::PlantEvent> plant_events;
};

// Throws config::ConfigError naming file and key.
Scenario load_scenario(const std::string& path);
// Checks the scenario's pool/gate indices against a site; throws config::ConfigError.
void check_scenario(const Scenario& s, const control::PlantModel& site);
// Its fine step against the loop's sensor period and the (perturbed) plant's dead times: empty if
// fine, else why not (the one check every user of a scenario makes before simulating).
std::string check_scenario_timing(const Scenario& s, const control::PlantModel& site, double sensor_period_s);

}  // namespace acequia::sim
