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
  double iae = 0.0;    // integral |e| dt from t0 [m s]
  double itse = 0.0;   // integral (t - t0) e^2 dt [m^2 s^2]
  double itae = 0.0;   // integral (t - t0) |e| dt [m s^2]
  double rms_m = 0.0;  // sqrt(integral e^2 dt / (t_end - t0)) [m]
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
  double max_over_ = 0.0, max_dev_ = 0.0, iae_ = 0.0, itse_ = 0.0, itae_ = 0.0, ise_ = 0.0;
};

// Actuator wear from a gate's measured opening, sampled at a fine step: the distance travelled and
// the direction reversals (a motion against the previous one, beyond deadband_m of travel since
// the last turn, so that a standing gate's jitter is not counted).
class GateWear {
 public:
  void begin(double opening_m, double deadband_m = 1e-5) noexcept;
  void add(double opening_m) noexcept;  // RT-safe
  [[nodiscard]] double travel_m() const noexcept { return travel_m_; }
  [[nodiscard]] long reversals() const noexcept { return reversals_; }

 private:
  double last_m_ = 0.0, turn_m_ = 0.0, deadband_m_ = 1e-5, travel_m_ = 0.0;
  int dir_ = 0;  // -1 closing, +1 opening, 0 not yet moved
  long reversals_ = 0;
};

}  // namespace acequia::control
