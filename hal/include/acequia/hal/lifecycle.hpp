#pragma once
// The HAL's lifecycle with a state guard and an error transition, as ros2_control's hardware
// components have (unconfigured -> inactive -> active -> inactive -> finalized; a failed transition
// goes through error processing: the gates are halted, the buses closed, the HAL finalized). Every
// owner of a HAL -- `acequia run`, `acequia safe-stop`, the virtual-time run -- drives it through
// this one class, so a transition out of order is refused instead of half-done, and a HAL always
// ends finalized (its destructor finalizes what is left). A failed configure finalizes (nothing
// was started); a failed activate halts the gates and stays inactive. Non-RT: start-up and
// shutdown only.
#include <string>

#include "acequia/hal/hal.hpp"

namespace acequia::hal {

enum class LifecycleState : std::uint8_t { kUnconfigured, kInactive, kActive, kFinalized };
const char* lifecycle_state_name(LifecycleState s) noexcept;

class Lifecycle {
 public:
  explicit Lifecycle(Hal& hal) noexcept : hal_(hal) {}
  ~Lifecycle();
  Lifecycle(const Lifecycle&) = delete;
  Lifecycle& operator=(const Lifecycle&) = delete;

  // unconfigured -> inactive: open buses, start I/O (reading only). On failure: error processing
  // (finalized) and false with *err.
  bool configure(std::string* err);
  // inactive -> active: every device has answered within timeout_s. On failure: error processing
  // (the gates halted where they stand; the state stays inactive, so the owner can read the
  // devices' diagnostics before it shuts down) and false with *err naming the silent.
  bool activate(double timeout_s, std::string* err);
  // inactive -> inactive: wait until every gate actuator answers (safe-stop of a dead controller).
  bool wait_for_gates(double timeout_s, std::string* missing);
  // active or inactive -> inactive: every gate halted, the halts confirmed within timeout_s (false
  // and *err if not: the actuators' loss-of-signal stop then acts; the state is inactive anyway).
  bool deactivate(double timeout_s, std::string* err);
  // any -> finalized: from active the gates are halted first; idempotent.
  void shutdown() noexcept;

  [[nodiscard]] LifecycleState state() const noexcept { return state_; }
  [[nodiscard]] Hal& hal() noexcept { return hal_; }

 private:
  bool refuse(const char* transition, std::string* err) const;
  void error_processing() noexcept;
  Hal& hal_;
  LifecycleState state_ = LifecycleState::kUnconfigured;
};

}  // namespace acequia::hal
