#pragma once
// The one place that knows which HAL implementations exist. The configuration names one by an
// enum ([hal] kind); make_hal() builds it from the registry below, and nothing else in the
// firmware asks which backend it runs on: the loop, the services and safe-stop use the hal::Hal
// interface (lifecycle, diagnostics, safe state) only. Adding a backend is one class, one row in
// kHalBackends, its config section and its tests (docs/ARCHITECTURE.md, "Recipes").
#include <memory>
#include <string>
#include <vector>

#include "acequia/hal/hal.hpp"
#include "acequia/runtime/box_config.hpp"

namespace acequia::sim_hal {
class SimCanal;
}

namespace acequia::runtime {

struct HalOptions {
  bool virtual_time = false;    // sim: advance the plant from the loop, as fast as possible
  bool listen_only = false;     // commissioning: command nothing
  double loop_timeout_s = 0.0;  // field: stop keeping a hung loop's commands alive after this
};

struct HalHandle {
  std::shared_ptr<hal::Hal> hal;  // what the loop runs on
  // Virtual time only: the plant the loop's owner advances between ticks.
  sim_hal::SimCanal* stepped = nullptr;
  // Its devices live outside this process (a safe-stop from outside has something to halt).
  bool external_devices = false;
  std::string description;  // one line for the log
  // Keeps what `hal` refers to alive.
  std::shared_ptr<void> owned;
};

struct HalBackend {
  HalKind kind;
  const char* name;
  bool external_devices;
  HalHandle (*make)(const Loaded& box, const HalOptions& o, std::string* err);
  // What `acequia check` prints about this backend's configuration, and what is valid but unwise.
  std::vector<std::string> (*describe)(const Loaded& box);
  std::vector<std::string> (*warnings)(const Loaded& box);
};

// Builds the configured HAL (not yet configured: call on_configure()); an empty handle and *err if
// it cannot be built.
HalHandle make_hal(const Loaded& box, const HalOptions& o, std::string* err);
const HalBackend* hal_backend(HalKind k) noexcept;

}  // namespace acequia::runtime
