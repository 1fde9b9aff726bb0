#pragma once
// The simulated canal as a HAL backend of the firmware, for acequia-sitl only (the field binary does
// not carry it): [hal] kind = "sim", its scenario, plant and hydraulics. The firmware's code is the
// field binary's; only this backend is added, as ArduPilot builds SITL as a board of its own.
#include "acequia/runtime/hal_factory.hpp"

namespace acequia::sitl {

const runtime::HalBackend& sim_backend() noexcept;

}  // namespace acequia::sitl
