// acequia-sitl: the firmware with the simulated canal as one more HAL backend ([hal] kind = "sim"),
// software in the loop, as ArduPilot builds SITL as a board of its own: the same loop, supervision,
// services, state and command line as the field binary `acequia`, for the demo, commissioning
// rehearsals and the end-to-end tests; never installed on a gate box in its place.
#include "acequia/app/cli.hpp"
#include "acequia/hal/guarded_main.hpp"
#include "acequia/sitl/sim_backend.hpp"

int main(int argc, char** argv) {
  const acequia::runtime::HalBackend backends[] = {acequia::runtime::field_backend(), acequia::sitl::sim_backend()};
  return acequia::guarded_main("acequia-sitl",
                               [&] { return acequia::app::firmware_main(argc, argv, "acequia-sitl", backends); });
}
