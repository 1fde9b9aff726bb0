#include "acequia/hal/lifecycle.hpp"

#include <string>

namespace acequia::hal {

const char* lifecycle_state_name(LifecycleState s) noexcept {
  switch (s) {
    case LifecycleState::kUnconfigured:
      return "unconfigured";
    case LifecycleState::kInactive:
      return "inactive";
    case LifecycleState::kActive:
      return "active";
    case LifecycleState::kFinalized:
      return "finalized";
  }
  return "?";
}

Lifecycle::~Lifecycle() {
  shutdown();
}

bool Lifecycle::refuse(const char* transition, std::string* err) const {
  if (err != nullptr)
    *err = std::string("HAL lifecycle: ") + transition + " is not a transition from " + lifecycle_state_name(state_);
  return false;
}

// A transition failed: leave the gates halted where they stand and the buses closed.
void Lifecycle::error_processing() noexcept {
  hal_.enter_safe_state();
  hal_.on_shutdown();
  state_ = LifecycleState::kFinalized;
}

bool Lifecycle::configure(std::string* err) {
  if (state_ != LifecycleState::kUnconfigured) return refuse("configure", err);
  if (!hal_.on_configure(err)) {
    error_processing();
    return false;
  }
  state_ = LifecycleState::kInactive;
  return true;
}

bool Lifecycle::activate(double timeout_s, std::string* err) {
  if (state_ != LifecycleState::kInactive) return refuse("activate", err);
  if (!hal_.on_activate(timeout_s, err)) {
    // Error processing: the gates halted where they stand; the buses stay open (inactive) so the
    // owner can read the devices' diagnostics before it shuts down.
    hal_.enter_safe_state();
    return false;
  }
  state_ = LifecycleState::kActive;
  return true;
}

bool Lifecycle::wait_for_gates(double timeout_s, std::string* missing) {
  if (state_ != LifecycleState::kInactive) return refuse("wait_for_gates", missing);
  return hal_.wait_for_gates(timeout_s, missing);
}

bool Lifecycle::deactivate(double timeout_s, std::string* err) {
  if (state_ != LifecycleState::kActive && state_ != LifecycleState::kInactive) return refuse("deactivate", err);
  const bool ok = hal_.on_deactivate(timeout_s, err);
  state_ = LifecycleState::kInactive;
  return ok;
}

void Lifecycle::shutdown() noexcept {
  if (state_ == LifecycleState::kFinalized) return;
  if (state_ == LifecycleState::kActive) {
    std::string ignored;
    (void)hal_.on_deactivate(1.0, &ignored);  // the gates halted before the buses close
  }
  hal_.on_shutdown();
  state_ = LifecycleState::kFinalized;
}

}  // namespace acequia::hal
