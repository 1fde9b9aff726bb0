#pragma once
// The hardware abstraction layer: what the loop sees of sensors and gates, whatever is underneath
// (the simulated canal, Modbus/CAN field devices). Shaped like ArduPilot's AP_HAL and
// ros2_control's hardware_interface: init() may allocate, log and fail; read_inputs(),
// write_outputs() and enter_safe_state() are RT-safe (noexcept, bounded, no allocation) and
// return a status the loop checks every tick.
#include <array>
#include <cstdint>
#include <string>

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
  double target_m = 0.0;  // absolute target opening
  bool enable = false;    // false: stop the motor where it is
};

struct OutputFrame {
  std::int64_t stamp_ns = 0;
  std::array<GateCommand, kMaxGates> gates{};
};

struct Health {
  std::uint64_t reads = 0, read_errors = 0, writes = 0, write_errors = 0;
};

class Hal {
 public:
  virtual ~Hal() = default;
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
