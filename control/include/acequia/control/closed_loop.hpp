#pragma once
// The nominal closed loops a gains file promises, computed on the runtime side at start-up from the
// site's model and the loaded gains (no designer, no optimiser: the Ts model is rebuilt from the
// state layout, the eigenvalues come from Eigen's dense solver). Allocates (dynamic Eigen): call it
// once, before the loop runs, never in it.
//
// Each law's nominal loop, limits inactive, plant = the site's Eq. 10 model:
//  - GPC: z(k+1) = (A + B (E - K0 Phi)) z on the Ts model, E picking u(k-1) (the velocity form);
//    the same matrix as acequia-design's "nominal closed-loop spectral radius".
//  - GPC+GPI: on the exact model the residual y - y_model is driven by the plant's own initial state
//    only, so the observers sit in cascade with the GPC loop: its eigenvalues are the GPC's and the
//    observers' error dynamics (I - l e1') Phi_o at the sensor period, taken over one control period
//    (|z|^(Ts/h)) so that the two compare.
//  - PI: every pool's velocity-form PI (Controller::pi_moves) closed at once on the whole model at Ts,
//    state [z; e(k-1) per pool]; a gate no PI drives is held (a constant input: no mode of its own).
// The first-order filters the gains also carry (estimate low-pass, reference trajectory, plain GPC's
// disturbance filter) have poles exp(-Ts/tau) < 1 for any tau >= 0 and are not counted.
#include <array>
#include <string>

#include "acequia/control/capacity.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

struct ClosedLoopRadii {
  double gpc = 0.0;        // spectral radius per control period of the GPC loop (nothing held)
  double observers = 0.0;  // the worst pool's GPI observer error dynamics, per control period
  std::array<double, kMaxPools> observer{};  // each pool's, per sensor period
  double gpc_gpi = 0.0;                      // max(gpc, observers)
  double pi = 0.0;                           // every pool's PI closed at once, per control period
};

// False with *err when the gains do not fit the model (dimensions, layout) or the closed loop cannot
// be evaluated (a matrix that is not finite: absurd gains, or the eigenvalue solver did not converge).
bool closed_loop_radii(const PlantModel& m, const Gains& g, ClosedLoopRadii* out, std::string* err);

}  // namespace acequia::control
