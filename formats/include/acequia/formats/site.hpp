#pragma once
// The site file (TOML): the canal as the controller knows it (pools, gates, their dynamics and
// limits), read and validated whole at start-up. Everyone uses it: the firmware, the designer, the
// simulator, the identifier. Read through descriptor tables (formats/params.hpp): the reference of the
// format is in docs/CONFIG.md ("Site files").
#include <string>
#include <string_view>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/formats/params.hpp"

namespace acequia::formats {

// Throws ConfigError naming file and key.
control::PlantModel load_site(const std::string& path);
// The same from text already read (`path` names it in messages): tests and the fuzzer.
control::PlantModel parse_site(const std::string& path, std::string_view text);

// sha256 over a canonical text of everything the design depends on: dynamics and gate limits.
std::string model_hash(const control::PlantModel& m);

// The format's reference sections (docs/CONFIG.md), headings set.
std::vector<SectionDoc> site_reference();

}  // namespace acequia::formats
