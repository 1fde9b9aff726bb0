#pragma once
// Scenario files (TOML): what happens to the simulated canal -- duration, which plant (linear or
// saint-venant, its hydraulics file, operating flow) and its perturbation, sensor noise and
// quantisation, setpoint steps, operator gate commands (open-loop step tests), offtakes, sensor and
// gate faults. Read by the scenario runner (acequia-sim), the firmware's simulated HAL and the bench
// rig; plant_spec() is what formats::make_sim_canal() takes.
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/formats/sim_setup.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::formats {

struct SetpointEvent {
  double t_s = 0.0;
  int pool = 0;         // 0-based
  double step_m = 0.0;  // relative to the operating level
};

// An operator command at a time, as the control socket would submit it: gate_opening puts the gate
// in MANUAL at `opening_m` (absolute); gate_auto gives it back to the run's controller.
struct GateCommandEvent {
  enum class Kind : std::uint8_t { kOpening, kAuto };
  double t_s = 0.0;
  Kind kind = Kind::kOpening;
  int gate = 0;  // 0-based
  double opening_m = 0.0;
};

struct Scenario {
  std::string path;
  std::string name;
  std::string description;
  std::string site_path;  // resolved; empty: the runner's --site
  double duration_s = 0.0;
  double gain_scale = 1.0;                                      // [plant] gain_scale (linear plant only)
  double delay_scale = 1.0;                                     // [plant] delay_scale (linear plant only)
  sim_hal::PlantKind plant_kind = sim_hal::PlantKind::kLinear;  // [plant] kind
  // [plant] hydraulics, resolved against the scenario's folder; empty: hydraulics.toml beside the site.
  std::string hydraulics_path;
  double flow_scale = 1.0;  // [plant] flow_scale (saint-venant plant only)
  sim_hal::SimSettings sim;
  std::vector<SetpointEvent> setpoints;
  std::vector<GateCommandEvent> gate_commands;
  std::vector<sim_hal::PlantEvent> plant_events;
  // Where each of the events above is in the file's [[events]] (messages name events[i]); empty for a
  // scenario built in code.
  std::vector<std::size_t> setpoint_at, gate_command_at, plant_event_at;

  // What make_sim_canal() takes; a missing hydraulics path becomes hydraulics.toml beside site_path
  // (the site actually run, which may differ from the scenario's own).
  [[nodiscard]] formats::PlantSpec plant_spec(const std::string& site_path) const;
};

// Throws formats::ConfigError naming file and key. Each section is read through its descriptor table
// (params.hpp); the rules between keys (each event kind's keys, t_s within the duration, pool and gate
// numbers 1..8) are checked after it.
Scenario load_scenario(const std::string& path);
// The reference page's sections for the file (docs/CONFIG.md, `acequia-sim --config-reference`),
// from the descriptor tables load_scenario uses.
std::vector<SectionDoc> scenario_reference();
// Checks the scenario against a site, naming file and key: pool and gate indices, setpoints within
// each pool's operating band, openings within the travel, offtakes, spikes and drifts within what the
// canal can do, the simulated sensor no worse than a site may declare. Throws formats::ConfigError.
void check_scenario(const Scenario& s, const control::PlantModel& site);
// Its fine step against the loop's sensor period and the (perturbed) plant's dead times: empty if
// fine, else why not (the one check every user of a scenario makes before simulating).
std::string check_scenario_timing(const Scenario& s, const control::PlantModel& site, double sensor_period_s);

}  // namespace acequia::formats
