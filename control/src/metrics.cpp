#include "acequia/control/metrics.hpp"

#include <algorithm>
#include <cmath>

namespace acequia::control {

void MetricsAccumulator::begin(double t0, double step_time_s, double step_m, double dt) noexcept {
  *this = MetricsAccumulator{};
  t0_ = t0;
  t_step_ = step_time_s;
  step_ = step_m;
  dt_ = dt;
}

void MetricsAccumulator::add(double t, double y, double w) noexcept {
  const double e = y - w;
  if (t >= t0_) {
    iae_ += std::abs(e) * dt_;
    itse_ += (t - t0_) * e * e * dt_;
    itae_ += (t - t0_) * std::abs(e) * dt_;
    ise_ += e * e * dt_;
    max_dev_ = std::max(max_dev_, std::abs(e));
  }
  if (step_ != 0.0 && t >= t_step_) {
    const double mag = std::abs(step_);
    const bool out2 = std::abs(e) > 0.02 * mag, out5 = std::abs(e) > 0.05 * mag;
    if (out2) last_out2_ = t;
    if (out5) last_out5_ = t;
    out2_at_end_ = out2;
    out5_at_end_ = out5;
    // Overshoot: excursion past the new setpoint in the direction of the step.
    max_over_ = std::max(max_over_, (step_ > 0.0 ? e : -e));
  }
}

PoolMetrics MetricsAccumulator::finish(double t_end) const noexcept {
  PoolMetrics m;
  m.max_abs_dev_m = max_dev_;
  m.iae = iae_;
  m.itse = itse_;
  m.itae = itae_;
  m.rms_m = t_end > t0_ ? std::sqrt(ise_ / (t_end - t0_)) : 0.0;
  if (step_ != 0.0) {
    const double inf = std::numeric_limits<double>::infinity();
    m.stepped = true;
    // Settled at the first sample after the last one outside the band.
    m.settling_2pct_s = out2_at_end_ ? inf : (last_out2_ < 0.0 ? 0.0 : last_out2_ + dt_ - t_step_);
    m.settling_5pct_s = out5_at_end_ ? inf : (last_out5_ < 0.0 ? 0.0 : last_out5_ + dt_ - t_step_);
    m.overshoot_pct = 100.0 * max_over_ / std::abs(step_);
  }
  return m;
}

}  // namespace acequia::control

namespace acequia::control {

void GateWear::begin(double opening_m, double deadband_m) noexcept {
  *this = GateWear{};
  last_m_ = turn_m_ = opening_m;
  deadband_m_ = deadband_m;
}

void GateWear::add(double opening_m) noexcept {
  if (!std::isfinite(opening_m)) return;
  travel_m_ += std::abs(opening_m - last_m_);
  last_m_ = opening_m;
  // turn_m_: the extreme reached in the present direction (the start, before any motion). A turn
  // counts once the gate has come back more than the deadband from it.
  if (dir_ == 0) {
    if (std::abs(opening_m - turn_m_) > deadband_m_) {
      dir_ = opening_m > turn_m_ ? 1 : -1;
      turn_m_ = opening_m;
    }
  } else if ((opening_m - turn_m_) * dir_ > 0.0) {
    turn_m_ = opening_m;
  } else if ((turn_m_ - opening_m) * dir_ > deadband_m_) {
    ++reversals_;
    dir_ = -dir_;
    turn_m_ = opening_m;
  }
}

}  // namespace acequia::control
