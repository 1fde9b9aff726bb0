#include "acequia/sitl/sim_backend.hpp"

#include <fmt/format.h>

#include "acequia/formats/scenario.hpp"
#include "acequia/formats/sim_setup.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "acequia/sitl/realtime_sim.hpp"

namespace acequia::sitl {
namespace {
using runtime::HalHandle;
using runtime::HalOptions;
using runtime::Loaded;

// What prepare() loaded: the scenario (if any) and the plant it runs.
struct SimData {
  formats::Scenario scenario;
  bool has_scenario = false;
  formats::PlantSpec spec;
};

const SimData& data(const Loaded& L) {
  return *static_cast<const SimData*>(L.hal_data.get());
}

// Loads and checks the scenario, the plant kind and its hydraulics file as named by [hal]; the
// supervision follows the simulated sensors when they are noisier than the site declares.
void prepare_sim(Loaded* L) {
  const runtime::BoxConfig& c = L->cfg;
  auto d = std::make_shared<SimData>();
  if (!c.sim_scenario.empty()) {
    try {
      d->scenario = formats::load_scenario(c.sim_scenario);
    } catch (const formats::ConfigError& e) {
      const std::string what = e.what();
      if (what.rfind(c.sim_scenario + ":", 0) == 0 &&
          (what.find("cannot open") != std::string::npos || what.find("not a regular file") != std::string::npos))
        throw formats::ConfigError(fmt::format("{}: hal.scenario names {}", c.path, what));
      throw;
    }
    formats::check_scenario(d->scenario, L->site);
    if (const std::string why = formats::check_scenario_timing(d->scenario, L->site, c.sensor_period_s);
        !why.empty())
      throw formats::ConfigError(fmt::format("{}: {}", c.sim_scenario, why));
    d->has_scenario = true;
    d->spec = d->scenario.plant_spec(c.site_path);
  }
  if (!c.sim_plant.empty() && !sim_hal::parse_plant_kind(c.sim_plant, &d->spec.kind))
    throw formats::ConfigError(fmt::format("{}: hal.plant must be one of {}, got '{}'", c.path,
                                           sim_hal::plant_kind_names(), c.sim_plant));
  if (!c.sim_hydraulics.empty()) d->spec.hydraulics_path = c.sim_hydraulics;
  if (d->spec.hydraulics_path.empty()) d->spec.hydraulics_path = formats::default_hydraulics_path(c.site_path);
  if (d->has_scenario) {
    const loop::SensorSpec simulated{d->scenario.sim.noise_std_m, d->scenario.sim.quantum_m};
    runtime::check_sensor_allowances(c, L->site, &simulated, "the larger of the site's and the scenario's");
    L->cfg.loop.has_actual_sensor = true;
    L->cfg.loop.actual_sensor = simulated;
  }
  L->hal_data = d;
}

// The simulated canal inside this process: the scenario's plant (perturbed model, noise,
// quantisation, device faults), in real time at the loop clock or stepped in virtual time.
HalHandle make_sim(const Loaded& L, const HalOptions& o, std::string* err) {
  const SimData& d = data(L);
  const sim_hal::SimSettings ss = d.has_scenario ? d.scenario.sim : sim_hal::SimSettings{};
  const std::vector<sim_hal::PlantEvent> ev =
      d.has_scenario ? d.scenario.plant_events : std::vector<sim_hal::PlantEvent>{};
  std::shared_ptr<sim_hal::SimCanal> sim = formats::make_sim_canal(L.site, d.spec, ss, ev, err);
  if (!sim) {
    *err = "simulated canal: " + *err;
    return {};
  }
  HalHandle h;
  if (o.virtual_time) {
    h.stepped = sim.get();
    h.hal = sim;
  } else {
    h.hal = std::make_shared<RealtimeSim>(*sim);
  }
  h.description = fmt::format("simulated canal, {} plant ({}){}", sim_hal::plant_kind_name(d.spec.kind),
                              o.virtual_time ? "virtual time" : "real time",
                              d.has_scenario ? ", scenario " + L.cfg.sim_scenario : "");
  h.owned = sim;
  return h;
}

std::vector<std::string> describe_sim(const Loaded& L) {
  return {fmt::format("simulated canal: {} plant{}", sim_hal::plant_kind_name(data(L).spec.kind),
                      L.cfg.sim_scenario.empty() ? ", no scenario" : ", scenario " + L.cfg.sim_scenario)};
}

std::vector<std::string> no_warnings(const Loaded&) {
  return {};
}

constexpr runtime::HalBackend kSim{runtime::HalKind::kSim, "sim", false, &make_sim, &describe_sim, &no_warnings,
                                   &prepare_sim};
}  // namespace

const runtime::HalBackend& sim_backend() noexcept {
  return kSim;
}

}  // namespace acequia::sitl
