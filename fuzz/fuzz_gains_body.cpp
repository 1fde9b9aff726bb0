// The gains file behind its checksum: the input is a gains file's body, the harness appends the
// [checksum] table acequia-design would write for it, so every input reaches the schema, dimension,
// hash and finiteness checks (config::parse_gains). Seed: fuzz/data/gains-1pool.toml without its
// checksum, against the one-pool site of fuzz/data.
#include "acequia/config/gains_file.hpp"
#include "acequia/config/toml_util.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::string text(acequia::fuzz::as_text(data, size));
  if (text.empty() || text.back() != '\n') text += '\n';
  text += "[checksum]\nsha256 = \"" + acequia::config::sha256_hex(text) + "\"\n";
  try {
    (void)acequia::config::parse_gains("fuzz/gains.toml", text, acequia::fuzz::site_1pool());
  } catch (const acequia::config::ConfigError&) {
  }
  return 0;
}
