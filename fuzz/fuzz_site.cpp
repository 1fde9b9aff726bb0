// The site file parser (config::parse_site): any text is parsed or refused with ConfigError.
#include "acequia/config/site.hpp"
#include "acequia/config/toml_util.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  try {
    const auto m = acequia::config::parse_site("fuzz/site.toml", acequia::fuzz::as_text(data, size));
    (void)acequia::config::model_hash(m);
  } catch (const acequia::config::ConfigError&) {
  }
  return 0;
}
