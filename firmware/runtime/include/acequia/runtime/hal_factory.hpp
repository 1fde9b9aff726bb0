#pragma once
// Which HAL implementations a binary carries, and the one place that builds one. The configuration
// names a kind ([hal] kind); make_hal() builds it from the backends the binary registered, and
// nothing else in the firmware asks which backend it runs on: the loop, the services and safe-stop
// use the hal::Hal interface (lifecycle, diagnostics, safe state) only. The field binary `acequia`
// registers the field devices alone (it carries no simulator); `acequia-sitl` adds the simulated
// canal (firmware/sitl), as ArduPilot builds SITL as a board of its own. Adding a backend is one
// class, one HalBackend, its config section and its tests (docs/ARCHITECTURE.md, "Recipes").
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "acequia/hal/hal.hpp"
#include "acequia/runtime/box_config.hpp"

namespace acequia::runtime {

struct HalOptions {
  bool virtual_time = false;    // sim: advance the plant from the loop, as fast as possible
  bool listen_only = false;     // commissioning: command nothing
  double loop_timeout_s = 0.0;  // field: stop keeping a hung loop's commands alive after this
};

struct HalHandle {
  std::shared_ptr<hal::Hal> hal;  // what the loop runs on
  // Virtual time only: the plant the loop's owner advances between ticks.
  hal::Stepped* stepped = nullptr;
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
  // Loads and checks what the backend itself needs (its own files, keyed in the configuration) and
  // keeps it in box->hal_data; may fit the loop's configuration to it. Throws formats::ConfigError
  // naming file and key. nullptr: nothing to prepare.
  void (*prepare)(Loaded* box);
};
using HalBackends = std::span<const HalBackend>;

// The field devices: level sensors on Modbus, gate actuators on CAN or Modbus.
const HalBackend& field_backend() noexcept;
// The backend of `kind` among `backends`; nullptr if this binary does not carry it.
const HalBackend* find_backend(HalBackends backends, HalKind kind) noexcept;
// The configured kind's backend prepared (its files loaded and checked); throws formats::ConfigError,
// also when this binary does not carry that kind (naming the binary that does).
const HalBackend& prepare_backend(HalBackends backends, Loaded* box);
// Builds the configured HAL (not yet configured: drive it through hal::Lifecycle); an empty handle
// and *err if it cannot be built.
HalHandle make_hal(const Loaded& box, const HalOptions& o, HalBackends backends, std::string* err);

}  // namespace acequia::runtime
