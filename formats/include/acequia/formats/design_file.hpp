#pragma once
// The controller-design settings file (controller.toml): horizons, weights, observer poles, PI
// tuning. Offline only (acequia-design and the tests); the firmware never reads it.
#include <string>

#include "acequia/offline/design.hpp"
#include "acequia/control/model.hpp"

namespace acequia::formats {

// Throws ConfigError naming file and key.
control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site);

}  // namespace acequia::formats
