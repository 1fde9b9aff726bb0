#pragma once
// Closed-loop performance figures, accumulated online over a fine-step signal (no storage).
#include <limits>

namespace acequia::control {

struct PoolMetrics {
  bool stepped = false;
  double settling_2pct_s = std::numeric_limits<double>::quiet_NaN();  // NaN: not a stepped pool
  double settling_5pct_s = std::numeric_limits<double>::quiet_NaN();  // +inf: never settled
  double overshoot_pct = std::numeric_limits<double>::quiet_NaN();
  double max_abs_dev_m = 0.0;
  double iae = 0.0;   // integral |e| dt from t0 [m s]
  double itse = 0.0;  // integral (t - t0) e^2 dt [m^2 s^2]
};

class MetricsAccumulator {
 public:
  // t0: start of the integrals; step_time/step_m: the pool's setpoint step (step_m == 0: none).
  void begin(double t0, double step_time_s, double step_m, double dt) noexcept;
  // RT-safe. One sample: level y and setpoint w (both deviations), at time t.
  void add(double t, double y, double w) noexcept;
  [[nodiscard]] PoolMetrics finish(double t_end) const noexcept;

 private:
  double t0_ = 0.0, t_step_ = 0.0, step_ = 0.0, dt_ = 0.0;
  double last_out2_ = -1.0, last_out5_ = -1.0;
  bool out2_at_end_ = false, out5_at_end_ = false;
  double max_over_ = 0.0, max_dev_ = 0.0, iae_ = 0.0, itse_ = 0.0;
};

}  // namespace acequia::control
