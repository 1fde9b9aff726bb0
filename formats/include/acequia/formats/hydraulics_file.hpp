#pragma once
// The canal's hydraulics as data (deploy/sites/SITE/hydraulics.toml), read strictly: every key
// typed and range-checked, unknown keys refused, each message naming the file and the key
// ("hydraulics.toml: pools[2].length_m must be > 0, got -1"; array indices 0-based as written).
#include <string>
#include <string_view>

#include "acequia/sim_hal/saint_venant.hpp"

namespace acequia::formats {

using sim_hal::Hydraulics;

// Both throw ConfigError.
Hydraulics load_hydraulics(const std::string& path);
Hydraulics parse_hydraulics(const std::string& path_for_messages, std::string_view text);

}  // namespace acequia::formats
