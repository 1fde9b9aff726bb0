// Saint-Venant chain of pools: the gate and weir laws and the smoothed square root (saint_venant.hpp
// documents them; the derivation of the scheme that uses them is at the top of saint_venant.cpp).
#include <cmath>

#include "acequia/sim_hal/saint_venant.hpp"

namespace acequia::sim_hal {

double smooth_sqrt(double x, double eps, double* dfdx) noexcept {
  if (x <= 0.0) {
    *dfdx = 0.0;
    return 0.0;
  }
  if (eps <= 0.0 || x >= eps) {
    const double s = std::sqrt(x);
    *dfdx = 0.5 / s;
    return s;
  }
  // f = s (2.5 u^2 - 1.5 u^3), u = x/eps, s = sqrt(eps): f(eps) = s and f'(eps) = s/eps (5 - 4.5) =
  // 1/(2 s) match the square root; f(0) = f'(0) = 0 match the zero branch; f' > 0 on (0, eps].
  const double s = std::sqrt(eps);
  const double u = x / eps;
  *dfdx = s / eps * (5.0 * u - 4.5 * u * u);
  return s * (2.5 * u * u - 1.5 * u * u * u);
}

const char* gate_regime_name(GateRegime r) noexcept {
  switch (r) {
    case GateRegime::kClosed:
      return "closed";
    case GateRegime::kFree:
      return "free";
    case GateRegime::kSubmerged:
      return "submerged";
    case GateRegime::kReversed:
      return "reversed";
  }
  return "?";
}

StructureFlow gate_law(const GateSpec& g, double opening_m, double z_up_m, double z_down_m, double sill_m,
                       double g_m_s2, double eps_m) noexcept {
  StructureFlow r;
  if (!(opening_m > 0.0) || !(g.width_m > 0.0)) return r;  // closed
  if (z_down_m > z_up_m) {
    r.regime = GateRegime::kReversed;  // would flow upstream: held at zero, never pumped back
    return r;
  }
  const double hu = z_up_m - sill_m;
  const double hd = z_down_m - sill_m;
  if (hu <= 0.0) {
    r.regime = GateRegime::kFree;  // nothing above the sill
    return r;
  }
  const bool lifted = opening_m >= hu;  // the leaf is clear of the water: the depth is the opening
  const double a = lifted ? hu : opening_m;
  const double da_dzu = lifted ? 1.0 : 0.0;
  const double c = g.cd * g.width_m * std::sqrt(2.0 * g_m_s2);
  double head = 0.0, dh_dzu = 0.0, dh_dzd = 0.0;
  if (hd <= g.cc * a) {
    r.regime = GateRegime::kFree;
    head = hu - g.cc * a;  // >= (1 - cc) hu > 0
    dh_dzu = 1.0 - g.cc * da_dzu;
  } else {
    r.regime = GateRegime::kSubmerged;
    head = hu - hd;  // >= 0 since z_down <= z_up
    dh_dzu = 1.0;
    dh_dzd = -1.0;
  }
  double df = 0.0;
  const double f = smooth_sqrt(head, eps_m, &df);
  r.q_m3_s = c * a * f;
  r.dq_dzu = c * (da_dzu * f + a * df * dh_dzu);
  r.dq_dzd = c * a * df * dh_dzd;
  return r;
}

StructureFlow weir_law(const SpillwaySpec& w, double z_m, double crest_elev_m, double g_m_s2) noexcept {
  StructureFlow r;
  r.regime = GateRegime::kFree;
  const double head = z_m - crest_elev_m;
  if (!(head > 0.0)) return r;
  const double c = w.cd * w.width_m * std::sqrt(2.0 * g_m_s2);
  const double sh = std::sqrt(head);
  r.q_m3_s = c * head * sh;
  r.dq_dzu = 1.5 * c * sh;
  return r;
}

}  // namespace acequia::sim_hal
