// Gradually-varied flow, integrated independently of the solver: the reference the steady-state
// tests compare the Saint-Venant plant with, and the profile the reachability bound uses.
#pragma once

#include <algorithm>
#include <cmath>
#include <vector>

#include "acequia/sim_hal/saint_venant.hpp"

namespace acequia::test {

// Gradually-varied flow dh/dx = (S0 - Sf)/(1 - Fr^2) for a prismatic trapezoidal channel, RK4
// upstream from the depth at x = L; returns the depth at each x of `xs`.
inline std::vector<double> gvf_profile(const sim_hal::PoolSpec& p, double q, double h_end,
                                       const std::vector<double>& xs, double g) {
  const auto dhdx = [&](double h) {
    const double a = (p.bottom_width_m + p.side_slope * h) * h;
    const double b = p.bottom_width_m + 2.0 * p.side_slope * h;
    const double per = p.bottom_width_m + 2.0 * h * std::sqrt(1.0 + p.side_slope * p.side_slope);
    const double r = a / per;
    const double sf = p.manning_n * p.manning_n * q * std::fabs(q) / (a * a * std::pow(r, 4.0 / 3.0));
    const double fr2 = q * q * b / (g * a * a * a);
    return (p.bed_slope - sf) / (1.0 - fr2);
  };
  std::vector<double> out(xs.size());
  double x = p.length_m, h = h_end;
  const double dx = 0.05;
  for (std::size_t k = xs.size(); k-- > 0;) {
    while (x - xs[k] > 1e-12) {
      const double step = -std::min(dx, x - xs[k]);
      const double k1 = dhdx(h), k2 = dhdx(h + 0.5 * step * k1), k3 = dhdx(h + 0.5 * step * k2),
                   k4 = dhdx(h + step * k3);
      h += step / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4);
      x += step;
    }
    out[k] = h;
  }
  return out;
}

}  // namespace acequia::test
