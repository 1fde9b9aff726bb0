#pragma once
// The canal as data: a chain of pools whose downstream levels respond to gate openings through
// first-order-plus-delay / IDZ elements  G(s) = (b0 s + b1) / (s + a) * exp(-tau s).
// Levels h [m] and gate openings u [m] are deviations from the operating point; time in s.
#include <array>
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
};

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
