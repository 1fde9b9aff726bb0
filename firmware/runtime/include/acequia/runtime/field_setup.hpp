#pragma once
// The field HAL as the box configuration describes it: level sensors on a Modbus link (TCP or
// RTU), gate actuators on CAN or on Modbus; links to the same endpoint are shared (one RS-485
// line, one TCP connection). Parsing happens with the rest of the configuration (start-up,
// throws ConfigError); hal::FieldHal opens the buses and runs their I/O threads.
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "acequia/formats/params.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/model.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/device_profile.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_link.hpp"

namespace acequia::runtime {

// One side's Modbus devices: how the link is polled (hal::ModbusPolling, defaults there), the units
// and the device profile.
struct ModbusSide : hal::ModbusPolling {
  std::vector<int> unit_ids;
  std::string profile;  // device profile file (empty: acequia's built-in map)
};

// The bus the gate actuators are on.
enum class GateBus : std::uint8_t { kCan = 0, kModbus = 1 };
const char* gate_bus_name(GateBus b) noexcept;

struct FieldConfig {
  ModbusSide sensors{};
  hal::SensorProfile sensor_profile{};  // loaded from sensors.profile
  hal::GateProfile gate_profile{};      // loaded from gates_modbus.profile
  GateBus gate_bus = GateBus::kCan;
  ModbusSide gates_modbus{};
  hal::CanGatesConfig gates_can{};  // interface from [can]
  std::vector<int> node_ids;
};

// [hal.sensors] and [hal.gates] of the box configuration.
FieldConfig parse_field(const formats::TomlReader& r, const toml::table& hal,
                        const std::string& can_interface);
// After the site is known: one device per pool and per gate.
// and the poll periods fit the loop's sensor period at the time scale.
void check_field(const formats::TomlReader& r, const FieldConfig& f, const control::PlantModel& site,
                 double sensor_period_s, double time_scale);
std::string describe_field(const FieldConfig& f);
// The [hal.sensors] and [hal.gates] tables of the configuration reference (docs/CONFIG.md).
std::vector<formats::SectionDoc> field_reference_sections();
// What is valid but unwise (printed by `acequia check`, logged at start-up): a link whose
// worst-case cycle (every device timing out with its retries) exceeds the age at which its
// samples turn bad, so one dead device makes the healthy ones on the link go bad too; CAN gates
// with can.restart_ms = 0 (the kernel never restarts the controller after a bus-off); a sensor
// link whose one silent device holds up the others for more than half the stale window
// (level_stale_s, plant time; the hold is wall time x time_scale).
std::vector<std::string> field_warnings(const FieldConfig& f, const control::PlantModel& site,
                                        long can_restart_ms, double time_scale, double level_stale_s);

// The field HAL's configuration for this site: links, unit and node ids, gate limits (the travel
// a command must lie in), the loop-liveness timeout, listen-only for commissioning.
hal::FieldHalConfig field_hal_config(const FieldConfig& f, const control::PlantModel& site,
                                     double loop_timeout_s, bool listen_only);

}  // namespace acequia::runtime
