#pragma once
// The controller-design settings file (controller.toml): horizons, weights, observer poles, PI
// tuning. Offline only (acequia-design and the tests); the firmware never reads it.
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/offline/design.hpp"

namespace acequia::formats {

// Throws ConfigError naming file and key.
control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site);

// The file's sections as the reference page shows them (`acequia-design --config-reference`,
// docs/CONFIG.md), from the descriptor tables load_design_settings reads.
std::vector<SectionDoc> design_settings_reference();

}  // namespace acequia::formats
