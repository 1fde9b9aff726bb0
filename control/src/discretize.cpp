#include "acequia/control/discretize.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

namespace acequia::control {

bool check_period(const PlantModel& m, double period_s, int capacity_samples, const char* what,
                  std::string* why) {
  if (!std::isfinite(period_s) || !(period_s > 0.0) || period_s > 3600.0) {
    *why = fmt::format("{} must be in (0, 3600] s, got {}", what, period_s);
    return false;
  }
  auto fits = [&](const Element& e, int p, const char* el) {
    const double samples = e.tau_s / period_s + 1.0;  // max_lag() = d + 1
    if (samples < static_cast<double>(capacity_samples)) return true;
    *why = fmt::format(
        "{} = {} s is too short for pool {} {}: its dead time of {} s would span {:.0f} samples, this build "
        "keeps {}",
        what, period_s, p + 1, el, e.tau_s, samples, capacity_samples - 1);
    return false;
  };
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pool = m.pools[static_cast<std::size_t>(p)];
    for (int i = 0; i < pool.n_elements; ++i)
      if (!fits(pool.elements[static_cast<std::size_t>(i)], p, "element")) return false;
    if (pool.has_offtake && !fits(pool.offtake, p, "offtake")) return false;
  }
  return true;
}

ZohElement discretize(const Element& e, double period_s) noexcept {
  ZohElement z;
  const double T = period_s;
  double q = e.tau_s / T;
  double d = std::floor(q + kDelayGridTol);
  double theta = e.tau_s - d * T;
  if (theta < kDelayGridTol * T) theta = 0.0;
  // Saturate instead of overflowing (undefined) when a caller skipped check_period: the capacity
  // checks downstream then refuse the element.
  z.d = d < 1e9 ? static_cast<int>(d) : 1'000'000'000;
  z.fractional = theta > 0.0;
  z.c = e.b1 - e.a * e.b0;
  z.b0 = e.b0;
  if (e.a == 0.0) {
    z.phi = 1.0;
    z.gamma1 = theta;
    z.gamma2 = T - theta;
  } else {
    const double a = e.a;
    z.phi = std::exp(-a * T);
    // expm1 keeps full precision for small a*T (slow pools).
    z.gamma2 = -std::expm1(-a * (T - theta)) / a;
    z.gamma1 = std::exp(-a * (T - theta)) * (-std::expm1(-a * theta)) / a;
  }
  return z;
}

SampledTf to_transfer_function(const ZohElement& z) noexcept {
  // Y = [c (gamma2 z^{-d-1} + gamma1 z^{-d-2})] / (1 - phi z^-1) U + b0 z^{-m} U, m = ft_lag
  // => num = c gamma2 z^{-d-1} + c gamma1 z^{-d-2} + b0 (z^{-m} - phi z^{-m-1}).
  SampledTf tf;
  tf.den = {1.0, -z.phi};
  const int m = z.ft_lag();
  const int len = std::max(z.d + 3, m + 2);
  tf.num_len = len;
  auto at = [&](int i) -> double& { return tf.num[static_cast<std::size_t>(i)]; };
  at(z.d + 1) += z.c * z.gamma2;
  at(z.d + 2) += z.c * z.gamma1;
  at(m) += z.b0;
  at(m + 1) -= z.b0 * z.phi;
  // Trim trailing zeros.
  while (tf.num_len > 1 && tf.num[static_cast<std::size_t>(tf.num_len - 1)] == 0.0) --tf.num_len;
  return tf;
}

PlantModel perturbed(const PlantModel& m, double gain_scale, double delay_scale) {
  PlantModel p = m;
  for (int i = 0; i < p.n_pools; ++i) {
    auto& pool = p.pools[static_cast<std::size_t>(i)];
    for (int k = 0; k < pool.n_elements; ++k) {
      auto& e = pool.elements[static_cast<std::size_t>(k)];
      e.b0 *= gain_scale;
      e.b1 *= gain_scale;
      e.tau_s *= delay_scale;
    }
  }
  return p;
}

}  // namespace acequia::control
