// The controller's configuration (runtime::parse_box), then what acequia-sitl's HAL backends load
// for it (runtime::prepare_backend: the simulated canal's scenario, plant and hydraulics). The text
// is the fuzzer's; it is named as if it lay in deploy/config/, so the relative paths of the shipped
// configurations (the PAC-UPC site and gains, scenarios, device profiles) resolve and the
// cross-checks behind them are reached. The files it names are read from disk (regular files only,
// bounded: formats::read_file); nothing is written.
#include "acequia/formats/toml_util.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/hal_factory.hpp"
#include "acequia/sitl/sim_backend.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  try {
    auto box = acequia::runtime::parse_box(ACEQUIA_SOURCE_DIR "/deploy/config/fuzz.toml",
                                           acequia::fuzz::as_text(data, size));
    const acequia::runtime::HalBackend backends[] = {acequia::runtime::field_backend(),
                                                     acequia::sitl::sim_backend()};
    (void)acequia::runtime::prepare_backend(backends, &box);
  } catch (const acequia::formats::ConfigError&) {
  }
  return 0;
}
