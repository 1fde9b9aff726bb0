#pragma once
// The site file (TOML): the canal as the controller knows it (pools, gates, their dynamics and
// limits), read and validated whole at start-up. Everyone uses it: the firmware, the designer, the
// simulator, the identifier.
#include <string>
#include <string_view>

#include "acequia/control/model.hpp"

namespace acequia::formats {

// Throws ConfigError naming file and key.
control::PlantModel load_site(const std::string& path);
// The same from text already read (`path` names it in messages): tests and the fuzzer.
control::PlantModel parse_site(const std::string& path, std::string_view text);

// sha256 over a canonical text of everything the design depends on: dynamics and gate limits.
std::string model_hash(const control::PlantModel& m);

}  // namespace acequia::formats
