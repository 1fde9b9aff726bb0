#pragma once
// The gains file: TOML written by acequia-design at full precision (%.17g), with provenance and a
// sha256 over every byte before its [checksum] table. Loading validates everything (schema,
// dimensions against the site, Ts, model hash, checksum, finiteness, the bounds below, and that
// every law the file carries stabilises the site's nominal model) and throws ConfigError with a
// message naming the file and the field.
#include <memory>
#include <string>
#include <vector>

#include "acequia/formats/params.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::formats {

// What a gains file's plain numbers may be (the loader refuses anything else naming the key; the
// design-settings reader refuses settings that would give a file outside them). docs/SAFETY.md.
struct GainsBounds {
  // PI: kp in (0, max] m of gate travel per m of level error: the designer tunes kp > 0 (each PI
  // drives the gate that raises its pool) and 1000 asks 1 m of travel for a 1 mm error, beyond any
  // gate. ti_s in [Ts x min_ti_per_ts, max_ti_s]: an integral time below a tenth of the control
  // period integrates each period's error more than ten times over; above a day it removes no offset
  // within an operating day.
  static constexpr double kMaxKp = 1000.0;
  static constexpr double kMinTiPerTs = 0.1;
  static constexpr double kMaxTiS = 86400.0;
  // Time constants (reference trajectory, disturbance model and its filter, estimate low-pass):
  // [0, 1 day]; 0 means "none".
  static constexpr double kMaxTimeConstantS = 86400.0;
  // The residual's pole a [rad/s] in dr/dt = -a r + psi: a canal pool's pole, [0, 1] (time constants
  // of a second or more).
  static constexpr double kMaxResidualPoleRadS = 1.0;
  // The observers' continuous poles [rad/s]: stable, [-100, 0) (faster than -100 rad/s is a deadbeat
  // estimator at any sensor period acequia runs).
  static constexpr double kMinObserverPoleRadS = -100.0;
  // The noise design's offtake model: rate steps up to 0.1 m/s (far faster than a canal level moves),
  // about once per interval of at most a year.
  static constexpr double kMaxRateStepMS = 0.1;
  // The noise the observers were designed for: at most a tenth of the pool's sensor range (the site
  // declares at most 5 % of noise and 5 % of quantum).
  static constexpr double kMaxNoiseSpanFraction = 0.1;
  static constexpr double kMaxRateStepIntervalS = 365.0 * 86400.0;
  // The design's weights (delta, lambda: provenance of k0), > 0 and at most 1e9.
  static constexpr double kMaxWeight = 1e9;
  // Every matrix entry (gains, free response, observer, constraint patterns) within +-1e6: the
  // shipped designs' largest is below 2; a larger one is no design.
  static constexpr double kMaxMatrixEntry = 1e6;
};

std::string gains_to_text(const control::Gains& g);
void write_gains(const std::string& path, const control::Gains& g);  // atomic: temp + rename

// `text` overload for tests; `expected_ts_s` <= 0 means "any".
std::unique_ptr<control::Gains> load_gains(const std::string& path, const control::PlantModel& site,
                                           double expected_ts_s = 0.0);
std::unique_ptr<control::Gains> parse_gains(const std::string& path, const std::string& text,
                                            const control::PlantModel& site, double expected_ts_s = 0.0);

std::string sha256_hex(const std::string& data);

// The bounds above as reference-page sections (docs/CONFIG.md, "Gains files").
std::vector<SectionDoc> gains_reference();

}  // namespace acequia::formats
