// The setpoint schedule CSV (runtime::parse_schedule) against the shipped PAC-UPC site.
#include "acequia/formats/toml_util.hpp"
#include "acequia/runtime/schedule.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  try {
    (void)acequia::runtime::parse_schedule("fuzz/schedule.csv", acequia::fuzz::as_text(data, size),
                                           acequia::fuzz::site(), 1e-3);
  } catch (const acequia::formats::ConfigError&) {
  }
  return 0;
}
