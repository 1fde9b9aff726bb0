#pragma once
// Site, controller-design and scenario files (TOML), read and validated whole at start-up.
#include <string>
#include <vector>

#include "acequia/control/design.hpp"
#include "acequia/control/model.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::config {

// Throws ConfigError naming file and key.
control::PlantModel load_site(const std::string& path);
control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site);

// sha256 over a canonical text of everything the design depends on: dynamics and gate limits.
std::string model_hash(const control::PlantModel& m);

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
Scenario load_scenario(const std::string& path);
// Checks the scenario's pool/gate indices against a site; throws ConfigError.
void check_scenario(const Scenario& s, const control::PlantModel& site);

}  // namespace acequia::config
