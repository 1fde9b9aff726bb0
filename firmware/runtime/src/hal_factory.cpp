#include "acequia/runtime/hal_factory.hpp"

#include <fmt/format.h>

#include "acequia/formats/toml_util.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/runtime/field_setup.hpp"

namespace acequia::runtime {
namespace {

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

std::vector<std::string> describe_field_hal(const Loaded& L) {
  return {"field: " + describe_field(L.cfg.field)};
}

std::vector<std::string> field_hal_warnings(const Loaded& L) {
  auto w = field_warnings(L.cfg.field, L.site, L.cfg.can_restart_ms, L.cfg.time_scale,
                          L.cfg.loop.supervision.levels[0].stale_s);
  if (L.cfg.time_scale != 1.0)
    w.push_back(fmt::format("time scale {} with field devices: only a simulated rig runs at that speed",
                            L.cfg.time_scale));
  return w;
}

constexpr HalBackend kField{HalKind::kField, "field", true, &make_field, &describe_field_hal, &field_hal_warnings,
                            nullptr};

}  // namespace

const HalBackend& field_backend() noexcept {
  return kField;
}

const HalBackend* find_backend(HalBackends backends, HalKind kind) noexcept {
  for (const auto& b : backends)
    if (b.kind == kind) return &b;
  return nullptr;
}

const HalBackend& prepare_backend(HalBackends backends, Loaded* box) {
  const HalBackend* b = find_backend(backends, box->cfg.hal_kind);
  if (b == nullptr)
    throw formats::ConfigError(fmt::format(
        "{}: hal.kind = \"{}\" is not carried by this binary: the field firmware `acequia` runs field devices "
        "only; run the simulated canal with `acequia-sitl` (same configuration, same commands)",
        box->cfg.path, hal_kind_name(box->cfg.hal_kind)));
  if (b->prepare != nullptr) b->prepare(box);
  return *b;
}

HalHandle make_hal(const Loaded& box, const HalOptions& o, HalBackends backends, std::string* err) {
  const HalBackend* b = find_backend(backends, box.cfg.hal_kind);
  if (b == nullptr) {
    *err = fmt::format("hal.kind = \"{}\" is not carried by this binary", hal_kind_name(box.cfg.hal_kind));
    return {};
  }
  HalHandle h = b->make(box, o, err);
  h.external_devices = b->external_devices;
  return h;
}

}  // namespace acequia::runtime
