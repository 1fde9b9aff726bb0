#pragma once
// The firmware's command line (check, run, safe-stop, install-gains, can-network, config-reference),
// one definition for the field binary `acequia` and the simulated one `acequia-sitl`, which differ
// only in the HAL backends they carry.
#include "acequia/runtime/hal_factory.hpp"

namespace acequia::app {

// program: "acequia" or "acequia-sitl" (in --help and messages). Returns the exit status.
int firmware_main(int argc, char** argv, const char* program, runtime::HalBackends backends);

}  // namespace acequia::app
