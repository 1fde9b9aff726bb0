#pragma once
// One call for everyone who runs the simulated canal (acequia-sim and the tests through the scenario
// runner, the firmware's simulated HAL, acequia-rig): which plant behind SimCanal, from where.
//
//   formats::PlantSpec spec;                  // or formats::Scenario::plant_spec()
//   spec.kind = sim_hal::PlantKind::kSaintVenant;
//   spec.hydraulics_path = formats::default_hydraulics_path(site_path);
//   auto canal = formats::make_sim_canal(site, spec, settings, events, &err);
//   if (!canal) fail(err);                    // names the file and key, or the setting
//
// Non-RT (loads files, allocates). The canal it returns is as RT-safe as SimCanal.
#include <memory>
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/sim_hal/plant.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::formats {

using sim_hal::PlantEvent;
using sim_hal::PlantKind;
using sim_hal::SimCanal;
using sim_hal::SimSettings;

struct PlantSpec {
  PlantKind kind = PlantKind::kLinear;
  std::string hydraulics_path;  // for plants that need one (saint-venant); empty: none given
  double flow_scale = 1.0;      // operating flow / nominal (saint-venant only; linear: 1)
  double gain_scale = 1.0;      // linear only: the S5 perturbation of the site's elements
  double delay_scale = 1.0;
};

// hydraulics.toml beside the site file: the default when a plant needs one and none was named.
std::string default_hydraulics_path(const std::string& site_path);

// The plant of `spec` for `site` (loading its hydraulics file if it needs one), behind SimCanal's
// motors, sensors and device faults. nullptr with *err if anything is refused; a bad hydraulics
// file is named with its key ("hydraulics.toml: pools[1].length_m must be > 0, got -1").
std::unique_ptr<SimCanal> make_sim_canal(const control::PlantModel& site, const PlantSpec& spec,
                                         const SimSettings& settings, const std::vector<PlantEvent>& events,
                                         std::string* err);

}  // namespace acequia::formats
