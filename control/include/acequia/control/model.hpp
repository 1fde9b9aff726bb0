#pragma once
// The canal as data: a chain of pools whose downstream levels respond to gate openings through
// first-order-plus-delay / IDZ elements  G(s) = (b0 s + b1) / (s + a) * exp(-tau s).
// Levels h [m] and gate openings u [m] are deviations from the operating point; time in s.
#include <algorithm>
#include <array>
#include <limits>
#include <string>

#include "acequia/control/capacity.hpp"

namespace acequia::control {

struct Element {
  int gate = 0;  // 0-based gate index; -1 for the offtake input of a pool
  double b0 = 0.0;
  double b1 = 0.0;
  double a = 0.0;      // pole [1/s], 0 for an integrator
  double tau_s = 0.0;  // dead time [s]
};

struct Pool {
  std::string name;
  // A level's answer to its gates: the sum of the elements. A gate may appear twice with two poles
  // (two time scales of one answer); the site loader refuses more, or one pole twice.
  std::array<Element, kMaxElementsPerPool> elements{};
  int n_elements = 0;
  bool has_offtake = false;
  Element offtake{};          // level response to the pool's offtake input (unmeasured disturbance)
  double level_op_m = 0.0;    // operating level (absolute)
  double sensor_min_m = 0.0;  // valid sensor range (absolute)
  double sensor_max_m = 0.0;
  // The installed sensor as declared by the site (not part of the dynamics, not in the model hash):
  // white noise standard deviation and the reading's quantum, 0 when not declared. The supervision
  // allowances are sized from these (loop::required_allowances).
  double sensor_noise_std_m = 0.0;
  double sensor_quantum_m = 0.0;
  // The operating band (absolute, not part of the dynamics, not in the model hash): every setpoint --
  // operator, SCADA, schedule, scenario -- lies in it. The site file's level_min_m / level_max_m,
  // by default the sensor range less a tenth of its span at each end (at most half the room to the
  // operating level; formats::parse_site);
  // a model built in code without one is bounded by the sensor range alone.
  double level_min_m = -std::numeric_limits<double>::infinity();
  double level_max_m = std::numeric_limits<double>::infinity();
  [[nodiscard]] double band_min_m() const noexcept { return std::max(sensor_min_m, level_min_m); }
  [[nodiscard]] double band_max_m() const noexcept { return std::min(sensor_max_m, level_max_m); }
};

// The default operating band keeps a tenth of the sensor span at each end: at the top the freeboard
// below the sensor's full scale (a site file knows its sensor, not its bank: the top of the range is
// where the sensor is mounted above the water), at the bottom a pool never drawn down to where its
// sensor reads empty; and at either end a level held on the range's edge would trip the out-of-range
// fault on its own noise. Never more than half the room between the operating level and that end,
// though: on a sensor far wider than the canal (0..10 m on a pool run at 0.8 m) the band still holds
// the operating level. (Divided, not multiplied by 0.1: 1.5 m gives 0.15 m exactly as written.)
inline constexpr double kDefaultBandMarginDivisor = 10.0;
inline double default_band_min_m(const Pool& p) noexcept {
  return p.sensor_min_m + std::min((p.sensor_max_m - p.sensor_min_m) / kDefaultBandMarginDivisor,
                                   (p.level_op_m - p.sensor_min_m) / 2.0);
}
inline double default_band_max_m(const Pool& p) noexcept {
  return p.sensor_max_m - std::min((p.sensor_max_m - p.sensor_min_m) / kDefaultBandMarginDivisor,
                                   (p.sensor_max_m - p.level_op_m) / 2.0);
}

struct Gate {
  std::string name;
  double opening_op_m = 0.0;   // operating opening (absolute)
  double min_opening_m = 0.0;  // absolute travel limits
  double max_opening_m = 0.0;
  double max_rate_m_s = 0.0;  // motor travel rate
};

struct PlantModel {
  std::string site_name;
  int n_pools = 0;
  int n_gates = 0;
  std::array<Pool, kMaxPools> pools{};
  std::array<Gate, kMaxGates> gates{};
};

// Scale every gain (b0, b1) and every dead time: the robustness cases (S5) run on such a plant.
PlantModel perturbed(const PlantModel& m, double gain_scale, double delay_scale);

}  // namespace acequia::control
