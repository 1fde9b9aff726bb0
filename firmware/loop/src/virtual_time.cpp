#include "acequia/loop/virtual_time.hpp"

namespace acequia::loop {

VirtualTimeResult run_virtual_time(ControlLoop& lp, hal::Hal& hal, hal::Stepped& plant, long last_step,
                                   long steps_per_tick, const VirtualTimeHooks& hooks) {
  VirtualTimeResult r;
  const long per = steps_per_tick < 1 ? 1 : steps_per_tick;
  for (long k = 0;; ++k) {
    if (k % per == 0) {
      if (hooks.before_tick && !hooks.before_tick(k)) break;
      lp.tick(plant.time_ns());
      ++r.ticks;
      const bool go_on = !hooks.after_tick || hooks.after_tick(k);
      if (hooks.on_step) hooks.on_step(k);
      r.steps = k + 1;
      if (!go_on) break;
    } else {
      if (hooks.on_step) hooks.on_step(k);
      r.steps = k + 1;
    }
    if ((r.fatal = hal.fatal_error()) != nullptr) break;
    if (k == last_step) break;
    plant.advance();
    if ((r.fatal = hal.fatal_error()) != nullptr) break;
  }
  return r;
}

}  // namespace acequia::loop
