#pragma once
// The layout of the controller's Ts-rate state, z = [one state per pole group, per-gate input
// history u(k-1..k-L_g)], as it follows from the site discretised at Ts. The designer builds its
// matrices on it and the gains loader checks a gains file against it, so the runtime side needs no
// designer (no dynamic matrices, no optimiser) to validate what it loads. Fixed-size, no allocation.
//
// A pole group is the elements of one pool that share a pole: two integrators feeding one level are
// one integrator as far as the level is concerned, and merging them keeps the realisation minimal
// (no unobservable modes at 1 in the closed loop). The group's state is sum_e c_e x_e.
#include <array>
#include <string>

#include "acequia/control/capacity.hpp"
#include "acequia/control/discretize.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

struct StateLayout {
  int n_elements = 0;  // gate elements of every pool, in site order (ChainSim's order)
  int n_groups = 0;
  int n_states = 0;
  std::array<ZohElement, kMaxElements> zoh{};  // each element discretised at Ts
  std::array<int, kMaxElements> element_pool{}, element_gate{}, element_group{};
  std::array<double, kMaxElements> element_coef{};  // c_e of the element's group state
  std::array<int, kMaxElements> group_pool{};
  std::array<double, kMaxElements> group_pole{};  // a [1/s]
  std::array<int, kMaxGates> hist_len{};          // L_g: Ts samples of history kept for gate g
  std::array<int, kMaxGates> offset{};            // index of u_g(k-1) in z
};

// False (and *err says which gate) when the site does not fit this build's capacity; *out is filled
// either way.
bool state_layout(const PlantModel& m, double ts_s, StateLayout* out, std::string* err);

}  // namespace acequia::control
