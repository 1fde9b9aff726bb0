#pragma once
// Shared set-up of the libFuzzer harnesses (fuzz/README.md): the shipped PAC-UPC site, parsed once
// per process, is what the harnesses that need a site validate against.
#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>

#include "acequia/formats/site.hpp"
#include "acequia/control/model.hpp"

namespace acequia::fuzz {

inline const control::PlantModel& site() {
  static const control::PlantModel m = formats::load_site(ACEQUIA_SITE_DIR "/site.toml");
  return m;
}

// A one-pool canal (fuzz/data/site-1pool.toml): the gains harnesses parse its 2.5 KB gains file.
inline const control::PlantModel& site_1pool() {
  static const control::PlantModel m = formats::load_site(ACEQUIA_SOURCE_DIR "/fuzz/data/site-1pool.toml");
  return m;
}

inline std::string_view as_text(const std::uint8_t* data, std::size_t size) {
  return {reinterpret_cast<const char*>(data), size};
}

}  // namespace acequia::fuzz
