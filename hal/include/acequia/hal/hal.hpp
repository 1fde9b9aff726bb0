#pragma once
// The hardware abstraction layer: what the loop sees of sensors and gates, whatever is underneath
// (the simulated canal, Modbus/CAN field devices). Shaped like ArduPilot's AP_HAL and
// ros2_control's hardware_interface:
//  - a lifecycle, non-RT (may allocate, block and fail), named as in ros2_control:
//    on_configure() opens buses and starts the I/O threads, reading only; on_activate() waits until
//    every device has given a good sample, then commands may flow; on_deactivate() halts every gate
//    and waits until the halts have gone out; on_shutdown() stops the threads and closes the buses;
//  - read_inputs(), write_outputs(), enter_safe_state() and fatal_error() are RT-safe (noexcept,
//    bounded, no allocation) and return a status the loop checks every tick;
//  - diagnostics(): one line per device for logs and the operator (non-RT).
// Which implementation runs is chosen once, by the firmware's HAL factory; nothing else asks.
#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "acequia/control/capacity.hpp"

namespace acequia::hal {

inline constexpr int kMaxPools = control::kMaxPools;
inline constexpr int kMaxGates = control::kMaxGates;

enum class Status : std::uint8_t { kOk = 0, kDegraded = 1, kError = 2 };

// Per-channel quality as the device reports it (the loop's supervisor judges the values too).
enum class Quality : std::uint8_t { kGood = 0, kUncertain = 1, kBad = 2 };

struct LevelSample {
  double level_m = 0.0;       // absolute water level
  std::int64_t stamp_ns = 0;  // when the device took this measurement
  std::uint32_t counter = 0;  // increments with every new measurement (stale detection)
  Quality quality = Quality::kBad;
};

struct GateSample {
  double opening_m = 0.0;  // measured absolute opening
  std::int64_t stamp_ns = 0;
  bool moving = false;
  bool fault = false;  // actuator reports a fault
  bool local = false;  // actuator in local/manual: not ours to command
  Quality quality = Quality::kBad;
};

struct InputFrame {
  std::int64_t stamp_ns = 0;
  std::array<LevelSample, kMaxPools> levels{};
  std::array<GateSample, kMaxGates> gates{};
};

struct GateCommand {
  double target_m = 0.0;     // absolute target opening
  bool enable = false;       // false: stop the motor where it is
  bool fault_reset = false;  // asks the drive to clear its latched fault (re-arm; sent as a pulse)
};

struct OutputFrame {
  std::int64_t stamp_ns = 0;
  std::array<GateCommand, kMaxGates> gates{};
};

struct Health {
  std::uint64_t reads = 0, read_errors = 0, writes = 0, write_errors = 0;
};

// One device as the operator sees it: "level sensor 1 (unit 11)", its quality, its counters.
struct DeviceDiagnostic {
  std::string device;
  Quality quality = Quality::kBad;
  std::string detail;  // counters and state, one line
  bool link = false;   // a link (a TCP connection, a serial line, a CAN bus), not a device
  // Links: how often it was lost since start (a connection reset, a bus-off, an interface lost),
  // so that an outage shorter than the logger's check is still told; and how long the last one
  // that ended lasted (< 0: not known).
  std::uint64_t outages = 0;
  double last_outage_s = -1.0;
};

// The loop's clock as a function of monotonic time, so that a HAL can hand over device stamps on
// it. The firmware owns it (at a bench rig it runs k x real time); a HAL only converts with it.
class LoopClock {
 public:
  virtual ~LoopClock() = default;
  // RT-safe. Loop time of a monotonic instant (both in ns).
  [[nodiscard]] virtual std::int64_t to_loop_ns(std::int64_t mono_ns) const noexcept = 0;
};

// A HAL whose time its owner advances: the simulated canal in virtual time. The one virtual-time
// loop (loop::run_virtual_time) ticks the control loop every few of its steps; nothing above it
// knows it is a simulation.
class Stepped {
 public:
  virtual ~Stepped() = default;
  [[nodiscard]] virtual std::int64_t time_ns() const noexcept = 0;  // its own clock
  [[nodiscard]] virtual double step_s() const noexcept = 0;         // one advance()
  virtual void advance() noexcept = 0;
};

class Hal {
 public:
  virtual ~Hal() = default;
  // ---- lifecycle (non-RT) ----
  // Opens buses and starts I/O, reading only. False with *err naming what failed.
  virtual bool on_configure(std::string* err) {
    (void)err;
    return true;
  }
  // Waits up to timeout_s until every device has given a good sample; false with *err naming the
  // silent devices (nothing has been commanded).
  virtual bool on_activate(double timeout_s, std::string* err) {
    (void)timeout_s;
    (void)err;
    return true;
  }
  // Halts every gate and waits up to timeout_s until the halts have gone out; false (and *err) if
  // that could not be confirmed (the actuators' loss-of-signal stop then acts).
  virtual bool on_deactivate(double timeout_s, std::string* err) {
    (void)timeout_s;
    (void)err;
    enter_safe_state();
    return true;
  }
  // Stops the I/O threads and closes the buses; idempotent.
  virtual void on_shutdown() noexcept {}
  // Waits up to timeout_s until every gate actuator answers (safe-stop from outside a dead
  // controller needs the gates only); false with *missing naming the silent ones.
  virtual bool wait_for_gates(double timeout_s, std::string* missing) {
    (void)timeout_s;
    (void)missing;
    return true;
  }
  // Per-device diagnostics (non-RT).
  [[nodiscard]] virtual std::vector<DeviceDiagnostic> diagnostics() const { return {}; }
  // Stamps are handed over on this clock from now on (call before on_activate()).
  virtual void set_clock(const LoopClock* clock) noexcept { (void)clock; }

  // ---- the loop's side (RT-safe) ----
  // A fault the HAL cannot recover from (a simulated plant that refused to go on): the run must
  // stop with this message. nullptr while all is well.
  [[nodiscard]] virtual const char* fatal_error() const noexcept { return nullptr; }
  [[nodiscard]] virtual int n_pools() const noexcept = 0;
  [[nodiscard]] virtual int n_gates() const noexcept = 0;
  // RT-safe.
  [[nodiscard]] virtual Status read_inputs(InputFrame& in) noexcept = 0;
  // RT-safe.
  [[nodiscard]] virtual Status write_outputs(const OutputFrame& out) noexcept = 0;
  // RT-safe. Stop every motor where it stands.
  virtual void enter_safe_state() noexcept = 0;
  [[nodiscard]] virtual Health health() const noexcept = 0;
};

}  // namespace acequia::hal
