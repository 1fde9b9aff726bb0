// The gains file behind its checksum: the input is a gains file's body, the harness appends the
// [checksum] table acequia-design would write for it, so every input reaches the schema, dimension,
// hash and finiteness checks (formats::parse_gains). Seed: fuzz/data/gains-1pool.toml without its
// checksum, against the one-pool site of fuzz/data.
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::string text(acequia::fuzz::as_text(data, size));
  if (text.empty() || text.back() != '\n') text += '\n';
  text += "[checksum]\nsha256 = \"" + acequia::formats::sha256_hex(text) + "\"\n";
  try {
    (void)acequia::formats::parse_gains("fuzz/gains.toml", text, acequia::fuzz::site_1pool());
  } catch (const acequia::formats::ConfigError&) {
  }
  return 0;
}
