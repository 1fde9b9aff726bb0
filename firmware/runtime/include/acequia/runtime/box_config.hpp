#pragma once
// The gate controller's one configuration file: which site and gains, which HAL, loop timing,
// real-time set-up, supervision thresholds and per-gate fail-safe policy, logging, state, the
// operator socket. Validated whole before anything runs (ConfigError names file, key, value).
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "acequia/runtime/field_setup.hpp"
#include "acequia/runtime/scada.hpp"
#include "acequia/runtime/schedule.hpp"

#include "acequia/formats/site.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

// Which HAL the firmware runs on (chosen once, by the HAL factory).
enum class HalKind : std::uint8_t { kSim = 0, kField = 1 };
const char* hal_kind_name(HalKind k) noexcept;

// Every default below is the documented default (docs/CONFIG.md is generated from the descriptor
// tables in box_config.cpp and field_setup.cpp, which read these values off a default BoxConfig).
struct BoxConfig {
  std::string path;
  std::string site_path, gains_path;
  // hal
  HalKind hal_kind =
      HalKind::kSim;  // sim: the simulated canal; field: Modbus/CAN ([hal.sensors], [hal.gates])
  FieldConfig field{};
  std::string sim_scenario;    // optional: plant events, noise and perturbation for the simulated canal
  double time_scale = 1.0;     // k x real time (the simulated canal; with field devices: a bench rig only)
  std::string sim_plant;       // sim: linear | saint-venant (empty: the scenario's plant, else linear)
  std::string sim_hydraulics;  // sim, saint-venant: the hydraulics file (empty: beside the site file)
  // loop
  double sensor_period_s = 1.0;
  double control_period_s = 10.0;
  loop::LoopConfig loop{};
  std::string schedule;  // optional setpoint schedule (CSV)
  // real time
  bool lock_memory = true;
  int rt_priority = 80;  // SCHED_FIFO priority; 0: normal scheduling
  int cpu = -1;          // -1: no affinity
  // logging and telemetry
  std::string log_level = "info";
  std::string action_log = "actions.log";   // relative to log_dir
  long action_log_max_bytes = 4L << 20;     // rotated at this size ...
  int action_log_files = 4;                 // ... keeping this many
  std::string telemetry = "telemetry.csv";  // relative to log_dir; empty: off
  std::string log_dir = ".";
  long telemetry_max_bytes = 16L << 20;
  int telemetry_files = 4;
  // state
  std::string state_dir = ".";
  double state_max_age_s = 3600.0;
  double state_save_period_s = 60.0;
  // CAN interface (set up by systemd-networkd from `acequia can-network`)
  std::string can_interface = "can0";
  long can_bitrate = 250000;
  long can_restart_ms = 100;
  // operator socket
  std::string socket_path = "acequia.sock";  // relative to state_dir unless absolute
  int socket_mode = 0660;
  int control_max_clients = 8;
  double control_client_timeout_s = 5.0;
  // SCADA Modbus TCP server ([scada], off by default; docs/SCADA.md)
  ScadaConfig scada{};
  // Whether [supervision] set these itself (then they must suit the sensors: check_sensor_allowances).
  bool level_noise_given = false, level_stuck_change_given = false;
};

// Loaded and cross-checked: the config, the site it names, the gains (validated against the site,
// Ts and sensor period), the schedule; a HAL backend adds what it needs (HalBackend::prepare).
struct Loaded {
  BoxConfig cfg;
  control::PlantModel site;
  std::unique_ptr<control::Gains> gains;
  // What the HAL backend loaded for itself (HalBackend::prepare: the simulated canal's scenario).
  std::shared_ptr<const void> hal_data;
  std::vector<ScheduleEntry> schedule;
  std::string config_hash;  // sha256 over the site and gains texts (persisted state must match)
};

Loaded load_box(const std::string& path);  // throws formats::ConfigError

// Refuses supervision allowances the configuration set below what a pool's sensor needs: the site's
// declared sensor, or the larger of it and `actual` (a simulated canal's). Throws ConfigError naming
// the file and key; `whose` says which sensor ("declared in the site").
void check_sensor_allowances(const BoxConfig& c, const control::PlantModel& site, const loop::SensorSpec* actual,
                             const char* whose);
// The same with the configuration's text already read (`path` names it in messages and is the base
// of its relative paths); the files it names are read from disk. Tests and the fuzzer.
Loaded parse_box(const std::string& path, std::string_view text);

// The configuration reference (docs/CONFIG.md), generated from the same descriptors the parser uses.
std::string config_reference_markdown();

}  // namespace acequia::runtime
