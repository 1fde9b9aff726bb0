// The site file parser (formats::parse_site): any text is parsed or refused with ConfigError.
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  try {
    const auto m = acequia::formats::parse_site("fuzz/site.toml", acequia::fuzz::as_text(data, size));
    (void)acequia::formats::model_hash(m);
  } catch (const acequia::formats::ConfigError&) {
  }
  return 0;
}
