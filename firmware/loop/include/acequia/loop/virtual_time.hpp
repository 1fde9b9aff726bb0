#pragma once
// The one virtual-time loop, for the firmware's `run --virtual` and the scenario runner
// (tools/sim): the plant (a hal::Stepped HAL, the simulated canal) advances in its own fine steps,
// as fast as the machine goes, and the control loop ticks every `steps_per_tick` of them at the
// plant's time. Nothing here knows it is a simulation beyond the Stepped interface.
//
//   for k = 0, 1, ...:  every steps_per_tick-th step: on_tick(k) (before it: the owner's commands),
//                       the loop's tick, after_tick(k); then on_step(k); then the plant advances
//                       (not after the last step), and a fatal HAL error ends the run.
#include <cstdint>
#include <functional>
#include <string>

#include "acequia/hal/hal.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::loop {

struct VirtualTimeHooks {
  // Before the tick at step k (setpoint events, operator commands); false: stop here (no tick).
  std::function<bool(long k)> before_tick;
  // After the tick at step k (publish, metrics, trace); false: stop after this step.
  std::function<bool(long k)> after_tick;
  // After every step k (fine-step metrics); may be empty.
  std::function<void(long k)> on_step;
};

struct VirtualTimeResult {
  long ticks = 0, steps = 0;
  const char* fatal = nullptr;  // the HAL's fatal error, if that ended the run
};

// Runs steps 0 .. last_step (last_step < 0: until a hook says stop or the HAL fails).
VirtualTimeResult run_virtual_time(ControlLoop& lp, hal::Hal& hal, hal::Stepped& plant, long last_step,
                                   long steps_per_tick, const VirtualTimeHooks& hooks);

}  // namespace acequia::loop
