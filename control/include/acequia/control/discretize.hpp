#pragma once
// Exact zero-order-hold discretisation of G(s) = (b0 s + b1)/(s + a) e^{-tau s} with fractional
// dead time (the modified z-transform).
//
// Write G = b0 e^{-tau s} + c/(s + a) e^{-tau s} with c = b1 - a b0, i.e.
//   x' = -a x + v(t),  y = c x + b0 v(t),  v(t) = u(t - tau).
// With u held on [kT, (k+1)T) and tau = d T + theta, 0 <= theta < T, the delayed input over one
// period is u(k-d-1) on [kT, kT+theta) and u(k-d) on [kT+theta, (k+1)T), so
//   x(k+1) = phi x(k) + gamma1 u(k-d-1) + gamma2 u(k-d)
//   phi = e^{-aT}, gamma1 = e^{-a(T-theta)} (1 - e^{-a theta})/a, gamma2 = (1 - e^{-a(T-theta)})/a
// (a -> 0: gamma1 = theta, gamma2 = T - theta). Responses are right-continuous: at t = kT the value
// of v is u(k-d-1) if theta > 0 and u(k-d) if theta == 0, so
//   y(k) = c x(k) + b0 u(k - d - [theta > 0]).
#include <array>
#include <string>

#include "acequia/control/model.hpp"

namespace acequia::control {

struct ZohElement {
  double phi = 1.0;
  double gamma1 = 0.0;  // weight of u(k-d-1)
  double gamma2 = 0.0;  // weight of u(k-d)
  double c = 0.0;
  double b0 = 0.0;
  int d = 0;                // whole samples of dead time
  bool fractional = false;  // theta > 0
  // Sample lag of the feed-through term: y(k) contains b0 u(k - ft_lag).
  [[nodiscard]] int ft_lag() const noexcept { return d + (fractional ? 1 : 0); }
  // Oldest input sample the element needs: u(k - max_lag()).
  [[nodiscard]] int max_lag() const noexcept { return d + 1; }
};

// Tolerance on tau/T being a whole number of samples (relative to T).
inline constexpr double kDelayGridTol = 1e-9;

// Requires check_period(e's model, period_s, ...) to have passed: a period that is not finite and
// positive, or so short that a dead time spans more samples than an int holds, is refused there.
ZohElement discretize(const Element& e, double period_s) noexcept;

// The one check of a discretisation period, made before anything is discretised at it (the
// simulator's fine step, the observers' sensor period, the controller's Ts, the PI tuning step):
// finite, > 0, at most 3600 s, and every dead time of the model (gate elements and offtakes) spans
// fewer than `capacity_samples` samples of it. False with *why naming the element and the numbers.
bool check_period(const PlantModel& m, double period_s, int capacity_samples, const char* what,
                  std::string* why);

// The sampled transfer function num(z^-1)/den(z^-1) (den = 1 - phi z^-1), for reports and tests.
struct SampledTf {
  std::array<double, 64> num{};
  int num_len = 0;
  std::array<double, 2> den{};
};
SampledTf to_transfer_function(const ZohElement& z) noexcept;

}  // namespace acequia::control
