#pragma once
// The simulated canal as the firmware's HAL in real (or k x real) time: every read first advances
// the plant to the present monotonic time (bounded work: the fine steps of one sensor period), so
// the loop drives it without an extra thread and without knowing it is simulated.
#include <cstdint>

#include "acequia/runtime/rt.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::runtime {

class RealtimeSim final : public hal::Hal {
 public:
  RealtimeSim(sim_hal::SimCanal& sim, double time_scale, std::int64_t start_ns)
      : sim_(sim), scale_(time_scale), start_ns_(start_ns) {}
  [[nodiscard]] int n_pools() const noexcept override { return sim_.n_pools(); }
  [[nodiscard]] int n_gates() const noexcept override { return sim_.n_gates(); }
  [[nodiscard]] hal::Status read_inputs(hal::InputFrame& in) noexcept override {
    catch_up();
    return sim_.read_inputs(in);
  }
  [[nodiscard]] hal::Status write_outputs(const hal::OutputFrame& out) noexcept override {
    return sim_.write_outputs(out);
  }
  void enter_safe_state() noexcept override { sim_.enter_safe_state(); }
  [[nodiscard]] hal::Health health() const noexcept override { return sim_.health(); }

 private:
  void catch_up() noexcept {
    const double plant_t = static_cast<double>(mono_ns() - start_ns_) * 1e-9 * scale_;
    int guard = 100000;  // never more than this per read (a stalled process must not spin forever)
    while (sim_.time_s() + 0.5 * sim_.step_s() < plant_t && guard-- > 0) sim_.advance();
  }
  sim_hal::SimCanal& sim_;
  double scale_;
  std::int64_t start_ns_;
};

}  // namespace acequia::runtime
