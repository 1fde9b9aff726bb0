// The persisted state file (runtime::parse_state). First byte even: the rest is the file as read
// (the checksum layer first); odd: the rest is a body and the harness appends the checksum the
// firmware would write, so the fields behind it are reached; a state that parses is judged for its
// age. Seeds are states written for config_hash "fuzz" (versions 1 and 2).
#include <string>

#include "acequia/formats/gains_file.hpp"
#include "acequia/runtime/state_file.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1) return 0;
  std::string text(acequia::fuzz::as_text(data + 1, size - 1));
  if ((data[0] & 1U) != 0) {
    if (text.empty() || text.back() != '\n') text += '\n';
    text += "[checksum]\nsha256 = \"" + acequia::formats::sha256_hex(text) + "\"\n";
  }
  acequia::runtime::PersistedState st;
  std::string why;
  if (acequia::runtime::parse_state("fuzz/state.toml", text, "fuzz", &st, &why) ==
      acequia::runtime::StateLoad::kOk) {
    acequia::runtime::SaveStamp now{7, "0f0e0d0c-0b0a-0908-0706-050403020100", 1e5, 1e9};
    (void)acequia::runtime::judge_age(st, now, 3600.0);
  }
  return 0;
}
