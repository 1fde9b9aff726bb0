#include "acequia/runtime/hal_factory.hpp"

#include <fmt/format.h>

#include "acequia/hal/field.hpp"
#include "acequia/runtime/field_setup.hpp"
#include "acequia/runtime/realtime_sim.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "acequia/sim_hal/sim_factory.hpp"

namespace acequia::runtime {
namespace {

// The simulated canal inside this process: the scenario's plant (perturbed model, noise,
// quantisation, device faults), in real time at the loop clock or stepped in virtual time.
HalHandle make_sim(const Loaded& L, const HalOptions& o, std::string* err) {
  sim_hal::PlantSpec spec;
  sim_hal::SimSettings ss;
  std::vector<sim_hal::PlantEvent> ev;
  if (L.scenario) {
    spec = L.scenario->plant_spec(L.cfg.site_path);
    ss = L.scenario->sim;
    ev = L.scenario->plant_events;
  }
  if (!L.cfg.sim_plant.empty())
    (void)sim_hal::parse_plant_kind(L.cfg.sim_plant, &spec.kind);  // checked by load_box
  if (!L.cfg.sim_hydraulics.empty()) spec.hydraulics_path = L.cfg.sim_hydraulics;
  if (spec.hydraulics_path.empty()) spec.hydraulics_path = sim_hal::default_hydraulics_path(L.cfg.site_path);
  std::shared_ptr<sim_hal::SimCanal> sim = sim_hal::make_sim_canal(L.site, spec, ss, ev, err);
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
  h.description = fmt::format("simulated canal, {} plant ({}){}", sim_hal::plant_kind_name(spec.kind),
                              o.virtual_time ? "virtual time" : "real time",
                              L.scenario ? ", scenario " + L.cfg.sim_scenario : "");
  h.owned = sim;
  return h;
}

// The field devices: level sensors on Modbus, gate actuators on CAN or Modbus.
HalHandle make_field(const Loaded& L, const HalOptions& o, std::string* err) {
  if (o.virtual_time) {
    *err = "--virtual runs the simulated canal; this configuration has hal.kind = field";
    return {};
  }
  HalHandle h;
  h.hal =
      std::make_shared<hal::FieldHal>(field_hal_config(L.cfg.field, L.site, o.loop_timeout_s, o.listen_only));
  h.external_devices = true;
  h.description = describe_field(L.cfg.field);
  return h;
}

std::vector<std::string> describe_sim(const Loaded& L) {
  const std::string plant = !L.cfg.sim_plant.empty() ? L.cfg.sim_plant
                            : L.scenario             ? sim_hal::plant_kind_name(L.scenario->plant_kind)
                                                     : "linear";
  return {fmt::format("simulated canal: {} plant{}", plant,
                      L.cfg.sim_scenario.empty() ? ", no scenario" : ", scenario " + L.cfg.sim_scenario)};
}
std::vector<std::string> describe_field_hal(const Loaded& L) {
  return {"field: " + describe_field(L.cfg.field)};
}
std::vector<std::string> no_warnings(const Loaded&) {
  return {};
}
std::vector<std::string> field_hal_warnings(const Loaded& L) {
  auto w = field_warnings(L.cfg.field, L.site, L.cfg.can_restart_ms, L.cfg.time_scale,
                          L.cfg.loop.supervision.levels[0].stale_s);
  if (L.cfg.time_scale != 1.0)
    w.push_back(fmt::format("time scale {} with field devices: only a simulated rig runs at that speed",
                            L.cfg.time_scale));
  return w;
}

constexpr HalBackend kHalBackends[] = {
    {HalKind::kSim, "sim", false, &make_sim, &describe_sim, &no_warnings},
    {HalKind::kField, "field", true, &make_field, &describe_field_hal, &field_hal_warnings},
};

}  // namespace

const HalBackend* hal_backend(HalKind k) noexcept {
  for (const auto& b : kHalBackends)
    if (b.kind == k) return &b;
  return nullptr;
}

HalHandle make_hal(const Loaded& box, const HalOptions& o, std::string* err) {
  const HalBackend* b = hal_backend(box.cfg.hal_kind);
  if (b == nullptr) {
    *err = "no HAL backend for this kind";
    return {};
  }
  HalHandle h = b->make(box, o, err);
  h.external_devices = b->external_devices;
  return h;
}

}  // namespace acequia::runtime
