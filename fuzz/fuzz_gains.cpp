// The gains file (formats::parse_gains) as it is read: the checksum layer first. Against the one-pool
// site of fuzz/data (its gains file is the seed), any control period.
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string text(acequia::fuzz::as_text(data, size));
  try {
    (void)acequia::formats::parse_gains("fuzz/gains.toml", text, acequia::fuzz::site_1pool());
  } catch (const acequia::formats::ConfigError&) {
  }
  return 0;
}
