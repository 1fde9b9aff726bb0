#pragma once
// Device profile files (deploy/devices/*.toml): the register map of a level sensor or a gate
// actuator model (hal/device_profile.hpp says what each field means). Read strictly, like every
// other file (unknown keys, types, ranges; messages name the file and key). The reference of the
// format is in docs/CONFIG.md ("Device profiles").
#include <string>
#include <vector>

#include "acequia/formats/params.hpp"
#include "acequia/hal/device_profile.hpp"

namespace acequia::formats {

hal::SensorProfile load_sensor_profile(const std::string& path);  // throws ConfigError
hal::GateProfile load_gate_profile(const std::string& path);
// The same from text (tests, fuzzing).
hal::SensorProfile parse_sensor_profile(const std::string& path, const std::string& text);
hal::GateProfile parse_gate_profile(const std::string& path, const std::string& text);

// Whether two profiles map the same registers (the name and description aside).
bool same_map(const hal::SensorProfile& a, const hal::SensorProfile& b);
bool same_map(const hal::GateProfile& a, const hal::GateProfile& b);

// The format's reference sections (docs/CONFIG.md).
std::vector<SectionDoc> device_profile_reference();

}  // namespace acequia::formats
