#pragma once
// The gains file: TOML written by acequia-design at full precision (%.17g), with provenance and a
// sha256 over every byte before its [checksum] table. Loading validates everything (schema,
// dimensions against the site, Ts, model hash, checksum, finiteness) and throws ConfigError with a
// message naming the file and the field.
#include <memory>
#include <string>

#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::config {

std::string gains_to_text(const control::Gains& g);
void write_gains(const std::string& path, const control::Gains& g);  // atomic: temp + rename

// `text` overload for tests; `expected_ts_s` <= 0 means "any".
std::unique_ptr<control::Gains> load_gains(const std::string& path, const control::PlantModel& site,
                                           double expected_ts_s = 0.0);
std::unique_ptr<control::Gains> parse_gains(const std::string& path, const std::string& text,
                                            const control::PlantModel& site, double expected_ts_s = 0.0);

std::string sha256_hex(const std::string& data);

}  // namespace acequia::config
