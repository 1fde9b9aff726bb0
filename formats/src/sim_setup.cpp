#include "acequia/formats/sim_setup.hpp"

#include <fmt/format.h>

#include <filesystem>
#include <optional>

#include "acequia/formats/toml_util.hpp"
#include "acequia/formats/hydraulics_file.hpp"

namespace acequia::formats {
using namespace sim_hal;

std::string default_hydraulics_path(const std::string& site_path) {
  return (std::filesystem::path(site_path).parent_path() / "hydraulics.toml").string();
}

std::unique_ptr<SimCanal> make_sim_canal(const control::PlantModel& site, const PlantSpec& spec,
                                         const SimSettings& settings, const std::vector<PlantEvent>& events,
                                         std::string* err) {
  std::optional<Hydraulics> hyd;
  if (plant_needs_hydraulics(spec.kind)) {
    if (spec.hydraulics_path.empty()) {
      *err = fmt::format(
          "the {} plant needs a hydraulics file (hydraulics.toml beside the site file, or name one)",
          plant_kind_name(spec.kind));
      return nullptr;
    }
    try {
      hyd = load_hydraulics(spec.hydraulics_path);
    } catch (const formats::ConfigError& e) {
      *err = e.what();
      return nullptr;
    }
  }
  PlantSettings ps;
  ps.fine_step_s = settings.fine_step_s;
  ps.flow_scale = spec.flow_scale;
  ps.gain_scale = spec.gain_scale;
  ps.delay_scale = spec.delay_scale;
  std::unique_ptr<Plant> plant = make_plant(spec.kind, site, hyd ? &*hyd : nullptr, ps, err);
  if (!plant) {
    if (hyd) *err = fmt::format("{} plant ({}): {}", plant_kind_name(spec.kind), spec.hydraulics_path, *err);
    return nullptr;
  }
  auto canal = std::make_unique<SimCanal>();
  if (!canal->configure(site, std::move(plant), settings, events, err)) return nullptr;
  return canal;
}

}  // namespace acequia::formats
