#pragma once
// The canal's hydraulics as data (deploy/sites/SITE/hydraulics.toml), read strictly through the
// descriptor tables of params.hpp: every key typed and range-checked, unknown keys refused, each
// message naming the file and the key ("hydraulics.toml: pools[2].length_m must be in (0, 100000] m,
// got -1"; array indices 0-based as written); the rules between keys are checked after the tables.
#include <string>
#include <string_view>
#include <vector>

#include "acequia/formats/params.hpp"
#include "acequia/sim_hal/saint_venant.hpp"

namespace acequia::formats {

using sim_hal::Hydraulics;

// Both throw ConfigError.
Hydraulics load_hydraulics(const std::string& path);
Hydraulics parse_hydraulics(const std::string& path_for_messages, std::string_view text);

// The reference page's sections for the file (docs/CONFIG.md, `acequia-sim --config-reference`),
// from the descriptor tables the reader uses.
std::vector<SectionDoc> hydraulics_reference();

}  // namespace acequia::formats
