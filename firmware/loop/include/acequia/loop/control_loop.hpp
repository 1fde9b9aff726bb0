#pragma once
// One control loop for every use: the firmware on the gate controller, the scenario runner in
// virtual time, the bench at a time scale. It sees only the HAL; who owns time calls tick() once
// per sensor period. Each tick: read -> validate -> estimate -> (every Ts) control -> limit ->
// write -> snapshot. init() and start() may allocate and fail; tick() and the setters are RT-safe.
#include <array>
#include <cstdint>
#include <string>

#include "acequia/control/controller.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"
#include "acequia/hal/hal.hpp"

namespace acequia::loop {

struct PoolSnapshot {
  double level_m = 0.0;               // last measured level (absolute)
  double setpoint_m = 0.0;            // absolute
  double residual_m = 0.0;            // measured minus internal model
  double disturbance_rate_m_s = 0.0;  // GPI estimate, averaged and low-passed
  bool valid = false;                 // the last measurement passed validation
};

struct GateSnapshot {
  double command_m = 0.0;   // absolute target
  double position_m = 0.0;  // measured
};

struct Snapshot {
  std::int64_t stamp_ns = 0;
  std::uint64_t tick = 0;
  bool control_tick = false;
  control::Law law = control::Law::kHold;          // requested law
  control::Law applied_law = control::Law::kHold;  // what ran at the last control tick
  std::uint64_t invalid_samples = 0;
  std::uint64_t hal_errors = 0;
  std::array<PoolSnapshot, control::kMaxPools> pools{};
  std::array<GateSnapshot, control::kMaxGates> gates{};
};

class ControlLoop {
 public:
  bool init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal, control::Law law,
            std::string* err);
  // Reads the present levels and gate openings and initialises the controller from them: nothing
  // moves at start-up (the first commands are the measured openings).
  bool start(std::string* err);
  // RT-safe. One sensor period.
  void tick() noexcept;
  // RT-safe. Absolute setpoint; clamped into the pool's sensor range.
  void set_setpoint_m(int pool, double level_m) noexcept;
  void set_law(control::Law law) noexcept { snap_.law = law; }
  [[nodiscard]] const Snapshot& snapshot() const noexcept { return snap_; }
  [[nodiscard]] const control::Controller& controller() const noexcept { return ctl_; }
  [[nodiscard]] int ticks_per_control() const noexcept { return m_; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  bool validate(int p, const hal::LevelSample& s) const noexcept;

  const control::PlantModel* site_ = nullptr;
  hal::Hal* hal_ = nullptr;
  control::Controller ctl_;
  int m_ = 1;
  int n_pools_ = 0, n_gates_ = 0;
  hal::InputFrame in_{};
  hal::OutputFrame out_{};
  std::array<double, control::kMaxPools> y_dev_{}, w_dev_{};
  std::array<bool, control::kMaxPools> valid_{};
  std::array<double, control::kMaxGates> u_dev_{};
  Snapshot snap_{};
};

}  // namespace acequia::loop
