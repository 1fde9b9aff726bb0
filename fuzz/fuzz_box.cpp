// The controller's configuration (runtime::parse_box). The text is the fuzzer's; it is named as if it
// lay in deploy/config/, so the relative paths of the shipped configurations (the PAC-UPC site and
// gains, scenarios, device profiles) resolve and the cross-checks behind them are reached. The files it
// names are read from disk (regular files only, bounded: config::read_file); nothing is written.
#include "acequia/config/toml_util.hpp"
#include "acequia/runtime/box_config.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  try {
    (void)acequia::runtime::parse_box(ACEQUIA_SOURCE_DIR "/deploy/config/fuzz.toml",
                                      acequia::fuzz::as_text(data, size));
  } catch (const acequia::config::ConfigError&) {
  }
  return 0;
}
