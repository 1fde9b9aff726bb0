#include "acequia/runtime/hal_factory.hpp"

#include <fmt/format.h>

#include "acequia/hal/field.hpp"
#include "acequia/runtime/field_setup.hpp"
#include "acequia/runtime/realtime_sim.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

namespace acequia::runtime {
namespace {

// The simulated canal inside this process: the scenario's plant (perturbed model, noise,
// quantisation, device faults), in real time at the loop clock or stepped in virtual time.
HalHandle make_sim(const Loaded& L, const HalOptions& o, std::string* err) {
  auto sim = std::make_shared<sim_hal::SimCanal>();
  control::PlantModel plant = L.site;
  sim_hal::SimSettings ss;
  std::vector<sim_hal::PlantEvent> ev;
  if (L.scenario) {
    plant = control::perturbed(L.site, L.scenario->gain_scale, L.scenario->delay_scale);
    ss = L.scenario->sim;
    ev = L.scenario->plant_events;
  }
  if (!sim->configure(plant, ss, ev, err)) {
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
  h.description = fmt::format("simulated canal ({}){}", o.virtual_time ? "virtual time" : "real time",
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
  return {L.cfg.sim_scenario.empty() ? "simulated canal: the site's model, no scenario"
                                     : "simulated canal: scenario " + L.cfg.sim_scenario};
}
std::vector<std::string> describe_field_hal(const Loaded& L) {
  return {"field: " + describe_field(L.cfg.field)};
}
std::vector<std::string> no_warnings(const Loaded&) {
  return {};
}
std::vector<std::string> field_hal_warnings(const Loaded& L) {
  auto w = field_warnings(L.cfg.field, L.site, L.cfg.can_restart_ms);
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
