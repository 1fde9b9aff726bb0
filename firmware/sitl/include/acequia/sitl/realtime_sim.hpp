#pragma once
// The simulated canal as the firmware's HAL in real (or k x real) time: every read first advances
// the plant to the present loop time (bounded work: the fine steps of one sensor period), so the
// loop drives it without an extra thread and without knowing it is simulated.
#include <cstdint>

#include "acequia/runtime/rt.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::sitl {

class RealtimeSim final : public hal::Hal {
 public:
  explicit RealtimeSim(sim_hal::SimCanal& sim) : sim_(sim) {}
  [[nodiscard]] int n_pools() const noexcept override { return sim_.n_pools(); }
  [[nodiscard]] int n_gates() const noexcept override { return sim_.n_gates(); }
  void set_clock(const hal::LoopClock* clock) noexcept override { clock_ = clock; }
  [[nodiscard]] hal::Status read_inputs(hal::InputFrame& in) noexcept override {
    catch_up();
    return sim_.read_inputs(in);
  }
  [[nodiscard]] hal::Status write_outputs(const hal::OutputFrame& out) noexcept override {
    return sim_.write_outputs(out);
  }
  void enter_safe_state() noexcept override { sim_.enter_safe_state(); }
  [[nodiscard]] hal::Health health() const noexcept override { return sim_.health(); }
  [[nodiscard]] const char* fatal_error() const noexcept override { return sim_.fatal_error(); }

 private:
  void catch_up() noexcept {
    if (clock_ == nullptr || sim_.fatal_error() != nullptr) return;  // a refused plant does not advance
    const double plant_t = static_cast<double>(clock_->to_loop_ns(runtime::mono_ns()) - 1) * 1e-9;
    int guard = 100000;  // never more than this per read (a stalled process must not spin forever)
    while (sim_.time_s() + 0.5 * sim_.step_s() < plant_t && guard-- > 0) sim_.advance();
  }
  sim_hal::SimCanal& sim_;
  const hal::LoopClock* clock_ = nullptr;
};

}  // namespace acequia::sitl
