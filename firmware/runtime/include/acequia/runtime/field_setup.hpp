#pragma once
// The field HAL as the box configuration describes it: level sensors on a Modbus link (TCP or
// RTU), gate actuators on CAN or on Modbus; links to the same endpoint are shared (one RS-485
// line, one TCP connection). Parsing happens with the rest of the configuration (start-up,
// throws ConfigError); FieldRuntime opens the buses and starts their I/O threads.
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "acequia/config/params.hpp"
#include "acequia/config/toml_util.hpp"
#include "acequia/control/model.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_link.hpp"

namespace acequia::runtime {

struct ModbusSide {
  hal::ModbusEndpoint endpoint{};
  std::vector<int> unit_ids;
  hal::codec::WordOrder word_order = hal::codec::WordOrder::kHighFirst;
  double poll_period_s = 0.2;
  int retries = 1;
  double reconnect_max_backoff_s = 5.0;
  double uncertain_after_s = 1.0, bad_after_s = 3.0;
};

// The bus the gate actuators are on.
enum class GateBus : std::uint8_t { kCan = 0, kModbus = 1 };
const char* gate_bus_name(GateBus b) noexcept;

struct FieldConfig {
  ModbusSide sensors{};
  GateBus gate_bus = GateBus::kCan;
  ModbusSide gates_modbus{};
  hal::CanGatesConfig gates_can{};  // interface from [can]
  std::vector<int> node_ids;
};

// [hal.sensors] and [hal.gates] of the box configuration.
FieldConfig parse_field(const config::TomlReader& r, const toml::table& hal,
                        const std::string& can_interface);
// After the site is known: one device per pool and per gate.
// and the poll periods fit the loop's sensor period at the time scale.
void check_field(const config::TomlReader& r, const FieldConfig& f, const control::PlantModel& site,
                 double sensor_period_s, double time_scale);
std::string describe_field(const FieldConfig& f);
// The [hal.sensors] and [hal.gates] tables of the configuration reference (docs/CONFIG.md).
std::vector<config::SectionDoc> field_reference_sections();
// What is valid but unwise (printed by `acequia check`, logged at start-up): a link whose
// worst-case cycle (every device timing out with its retries) exceeds the age at which its
// samples turn bad, so one dead device makes the healthy ones on the link go bad too; CAN gates
// with can.restart_ms = 0 (the kernel never restarts the controller after a bus-off).
std::vector<std::string> field_warnings(const FieldConfig& f, const control::PlantModel& site,
                                        long can_restart_ms);

class FieldRuntime {
 public:
  ~FieldRuntime() { stop(); }
  // Opens the CAN socket (if any) and starts every I/O thread. False with *err on failure.
  // `loop_timeout_s`: the I/O threads stop refreshing commands (and the CAN heartbeat) when the
  // loop has not commanded for this long; `listen_only`: commissioning, never command (CAN: no
  // NMT start, no heartbeat either).
  bool start(const FieldConfig& f, const control::PlantModel& site, std::string* err,
             double loop_timeout_s = 0.0, bool listen_only = false);
  // Non-RT: waits until the commands handed to the backends have gone out (shutdown, safe-stop).
  bool flush_commands(double timeout_s);
  void stop();
  hal::Hal& hal() { return *hal_; }
  // Sample stamps on the loop's clock (plant time = (monotonic - t0) x scale).
  void set_time_base(std::int64_t t0_ns, double scale) { hal_->set_time_base(t0_ns, scale); }
  // Waits (non-RT, start-up only) until every device has given a good sample or `timeout_s`
  // passes; on timeout *missing names the silent devices.
  bool wait_ready(double timeout_s, std::string* missing, bool gates_only = false);
  // One line per device: counters and quality (logs, acequiactl).
  std::vector<std::string> health_lines() const;

 private:
  FieldConfig cfg_{};
  int n_pools_ = 0, n_gates_ = 0;
  std::vector<std::unique_ptr<hal::ModbusLink>> links_;
  hal::ModbusLink* sensor_link_ = nullptr;
  hal::ModbusLink* gate_link_ = nullptr;
  std::unique_ptr<hal::CanGates> can_;
  std::unique_ptr<hal::FieldHal> hal_;
};

}  // namespace acequia::runtime
