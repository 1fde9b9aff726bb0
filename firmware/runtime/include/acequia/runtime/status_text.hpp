#pragma once
// Text for operators: the `status` answer of the operator socket, fault names for logs.
#include <cstdint>
#include <string>

#include "acequia/control/model.hpp"
#include "acequia/hal/hal.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

std::string format_status(const loop::Snapshot& s, const control::PlantModel& site);
const char* quality_name(hal::Quality q) noexcept;
std::string level_faults_text(std::uint16_t bits);  // "stuck,stale" or "-"
std::string gate_faults_text(std::uint16_t bits);

}  // namespace acequia::runtime
