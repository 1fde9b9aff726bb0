#pragma once
// The loop's clock: loop (plant) time = 1 + (monotonic - t0) x scale, in ns. On a real canal the
// scale is 1; the simulated canal and a bench rig may run k x real time. Only the firmware knows the
// scale: a HAL converts its devices' stamps through hal::LoopClock, so every supervision constant
// means plant seconds at any scale and the production field HAL has no notion of a time scale.
#include <cstdint>

#include "acequia/hal/hal.hpp"
#include "acequia/runtime/rt.hpp"

namespace acequia::runtime {

class ScaledLoopClock final : public hal::LoopClock {
 public:
  ScaledLoopClock(std::int64_t t0_ns, double scale) : t0_ns_(t0_ns), scale_(scale) {}
  [[nodiscard]] std::int64_t to_loop_ns(std::int64_t mono) const noexcept override {
    return 1 + static_cast<std::int64_t>(static_cast<double>(mono - t0_ns_) * scale_);
  }
  [[nodiscard]] std::int64_t now_ns() const noexcept { return to_loop_ns(mono_ns()); }
  // Loop time 0 is now (called once the devices are ready: tick k is at k sensor periods).
  void restart(std::int64_t t0_ns) noexcept { t0_ns_ = t0_ns; }
  [[nodiscard]] double scale() const noexcept { return scale_; }

 private:
  std::int64_t t0_ns_;
  double scale_;
};

}  // namespace acequia::runtime
