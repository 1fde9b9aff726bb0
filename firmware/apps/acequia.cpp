// acequia: the gate-controller firmware for the field: `acequia check` validates a configuration;
// `acequia run` runs the control loop against the field devices (Modbus, CAN) on absolute
// CLOCK_MONOTONIC deadlines. It carries no simulator: the simulated canal runs under acequia-sitl
// (firmware/sitl), the same firmware with one more HAL backend. The command line is app/cli.hpp.
#include "acequia/app/cli.hpp"
#include "acequia/hal/guarded_main.hpp"

int main(int argc, char** argv) {
  const acequia::runtime::HalBackend backends[] = {acequia::runtime::field_backend()};
  return acequia::guarded_main("acequia",
                               [&] { return acequia::app::firmware_main(argc, argv, "acequia", backends); });
}
