#pragma once
// The simulated PAC-UPC bench (acequia-rig): the canal plant (sim_hal::SimCanal) and the state of its
// field devices, shared by the rig's threads (plant, Modbus TCP, Modbus RTU, CAN, control socket),
// one file each. One mutex guards the plant and every device; this is a test tool, not real-time
// code. docs/RIG.md is the manual.
#include <fmt/format.h>
#include "acequia/control/index.hpp"

#include <array>
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/command_box.hpp"
#include "acequia/hal/device_profile.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "rig_devices.hpp"

namespace acequia::rig {

namespace codec = hal::codec;
using acequia::us;
using hal::mono_ns;
inline double sec(std::int64_t ns) {
  return static_cast<double>(ns) * 1e-9;
}

enum class GatesMode : std::uint8_t { kNone, kModbus, kCan };
enum class SensorMode : std::uint8_t { kOk, kStuck, kNan, kRange, kFault };
inline const char* sensor_mode_name(SensorMode m) {
  switch (m) {
    case SensorMode::kOk:
      return "ok";
    case SensorMode::kStuck:
      return "stuck";
    case SensorMode::kNan:
      return "nan";
    case SensorMode::kRange:
      return "range";
    case SensorMode::kFault:
      return "fault";
  }
  return "?";
}

struct Options {
  std::string site_path, scenario_path, trace_path, control_path;
  std::string plant, hydraulics_path;                  // empty: the scenario's plant, else linear
  std::string sensor_profile_path, gate_profile_path;  // empty: acequia's own register maps
  double flow_scale = 0.0;  // 0: the scenario's (saint-venant: operating flow / nominal)
  double time_scale = 1.0, duration_s = 0.0, sensor_period_s = 1.0, los_timeout_s = 1.0;
  std::string modbus_tcp, modbus_rtu, can_if;
  int baud = 19200;
  std::string parity = "N";
  std::string gates = "none";
  int sensor_unit_base = 10, gate_unit_base = 20, gate_node_base = 0, controller_node = 100;
};

// The rig's Modbus devices keep their registers as their device profile lays them out (by default
// acequia's own map, docs/RIG.md; --sensor-profile/--gate-profile for another vendor's).
struct Sensor {
  int unit = 0;
  std::vector<std::uint16_t> ir, hr;
  SensorMode mode = SensorMode::kOk;
  double stuck_m = 0.0, last_m = 0.0;
  std::uint32_t counter = 0;
  std::uint16_t status = 0;
};

struct Gate {
  // the command as the actuator holds it
  double target_m = 0.0;
  bool enable = false, halt = false;
  bool los = false;                                  // loss-of-signal stop (latched until link + new command)
  bool stall = false, local = false, fault = false;  // injected through the control socket
  bool sim_fault = false, sim_local = false;         // reported by SimCanal (scenario events)
  bool moved = false;                                // the position changed in the last fine step
  bool refused = false;                              // the last command was refused (out of range)
  bool no_target = false;                            // the last command was a halt without a target
  bool unreadable = false;                           // injected: Modbus reads get exception 0x04
  // Modbus
  int unit = 0;
  std::vector<std::uint16_t> ir, hr;
  std::uint16_t echo = 0;
  bool reset = false;           // the fault-reset bit of the last command (a drive resets on its rising edge)
  bool fault_persists = false;  // injected: a fault whose cause a reset cannot clear
  std::int64_t last_write_ns = 0;
  bool armed = false;  // LOS supervision starts with the first accepted write
  // CAN
  int node = 0;
  std::uint8_t nmt = codec::kNmtPreOperational;
  std::uint8_t seq = 0;
  bool hb_lost = false;
  bool boot_pending = true;
  codec::Frame last_status{};
  std::int64_t last_status_ns = 0, last_hb_ns = 0, ctrl_hb_ns = 0;
  bool status_sent = false;
};

struct Counters {
  std::uint64_t modbus_requests = 0, modbus_unknown_unit = 0, modbus_silent_drops = 0, modbus_rejected = 0,
                modbus_writes = 0, rtu_frames = 0, rtu_crc_errors = 0, rtu_other_unit = 0, can_malformed = 0,
                can_ignored = 0, can_commands = 0, can_status_tx = 0, can_hb_tx = 0, can_error_frames_rx = 0,
                los_stops = 0, tcp_clients = 0;
};

class Rig {
 public:
  Options o;
  GatesMode gates_mode = GatesMode::kNone;
  control::PlantModel site;                // the plant the devices belong to (limits, ranges)
  std::unique_ptr<sim_hal::SimCanal> sim;  // the plant behind the devices (linear or saint-venant)
  std::mutex mu;
  std::vector<Sensor> sensors;
  std::vector<Gate> gates;
  std::set<int> silent_units;
  Counters c;
  hal::SensorProfile sensor_profile;
  hal::GateProfile gate_profile;
  std::int64_t t0_ns = 0;
  std::int64_t steps = 0, steps_per_measure = 10;
  std::FILE* trace = nullptr;
  std::atomic<bool> stop{false}, done{false}, failed{false};
  std::atomic<double> plant_s{0.0};
  // CAN bus-off request from the control socket (seconds; <0 none)
  double bus_off_request_s = -1.0;

  template <typename... A>
  void log(fmt::format_string<A...> f, A&&... a) {
    const std::string m = fmt::format(f, std::forward<A>(a)...);
    fmt::print(stderr, "acequia-rig [wall {:.3f} s, plant {:.1f} s] {}\n", sec(mono_ns() - t0_ns),
               plant_s.load(), m);
  }

  [[nodiscard]] int n_pools() const { return site.n_pools; }
  [[nodiscard]] int n_gates() const { return site.n_gates; }
  [[nodiscard]] const control::Gate& gate_def(int g) const { return site.gates[us(g)]; }

  // ---- gates ----
  [[nodiscard]] bool enable_eff(int g) const;
  void apply_gates_locked();
  [[nodiscard]] std::uint16_t gate_status_locked(int g) const;
  [[nodiscard]] std::uint8_t gate_error_locked(int g) const;
  void refresh_gate_regs_locked();

  // ---- sensors ----
  void measure_locked();

  // ---- Modbus: one request PDU for `unit`; the response PDU's length in out (0: no answer, as a
  // silent or absent device on a serial line gives none) ----
  std::size_t handle_modbus_pdu(int unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                                bool rtu);
  // A command the gate took (Modbus or CAN): target, canonical control word (codec::kCtl*).
  void take_command_locked(int g, double target_m, std::uint16_t control);
  // Register tables sized to the profiles (start-up).
  void size_registers();

  // Modbus gates' loss of signal (wall time); called by the plant thread.
  void modbus_los_locked(std::int64_t now);

  std::string status_line_locked();

  std::string control_command(const std::string& line);
};

// The rig's threads; each returns when r.stop is set.
void plant_thread(Rig& r);

}  // namespace acequia::rig
