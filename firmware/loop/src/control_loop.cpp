#include "acequia/loop/control_loop.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

namespace acequia::loop {

bool ControlLoop::init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal,
                       control::Law law, std::string* err) {
  if (hal.n_pools() != site.n_pools || hal.n_gates() != site.n_gates) {
    *err = fmt::format("HAL has {} level sensors / {} gates, the site {} / {}", hal.n_pools(), hal.n_gates(),
                       site.n_pools, site.n_gates);
    return false;
  }
  if (!ctl_.init(site, gains, err)) return false;
  site_ = &site;
  hal_ = &hal;
  n_pools_ = site.n_pools;
  n_gates_ = site.n_gates;
  m_ = ctl_.sensor_ticks_per_control();
  snap_ = Snapshot{};
  snap_.law = law;
  for (int p = 0; p < n_pools_; ++p) {
    w_dev_[idx(p)] = 0.0;
    snap_.pools[idx(p)].setpoint_m = site.pools[idx(p)].level_op_m;
  }
  return true;
}

bool ControlLoop::validate(int p, const hal::LevelSample& s) const noexcept {
  // Minimal guard: quality, finiteness, sensor range. (Rate, stuck and stale supervision live in
  // the firmware's supervisor.) A value that fails never reaches the observer, the GPC or a gate.
  const control::Pool& pl = site_->pools[idx(p)];
  return s.quality != hal::Quality::kBad && std::isfinite(s.level_m) && s.level_m >= pl.sensor_min_m &&
         s.level_m <= pl.sensor_max_m;
}

bool ControlLoop::start(std::string* err) {
  if (hal_->read_inputs(in_) == hal::Status::kError) {
    *err = "HAL read failed at start-up";
    return false;
  }
  for (int p = 0; p < n_pools_; ++p) {
    if (!validate(p, in_.levels[idx(p)])) {
      *err = fmt::format("pool {}: level sensor gives no usable value at start-up ({})", p + 1,
                         in_.levels[idx(p)].level_m);
      return false;
    }
    y_dev_[idx(p)] = in_.levels[idx(p)].level_m - site_->pools[idx(p)].level_op_m;
  }
  for (int g = 0; g < n_gates_; ++g) {
    const hal::GateSample& gs = in_.gates[idx(g)];
    if (gs.quality == hal::Quality::kBad || !std::isfinite(gs.opening_m)) {
      *err = fmt::format("gate {}: opening not readable at start-up", g + 1);
      return false;
    }
    u_dev_[idx(g)] = gs.opening_m - site_->gates[idx(g)].opening_op_m;
  }
  ctl_.reset(y_dev_.data(), u_dev_.data());
  snap_.tick = 0;
  return true;
}

void ControlLoop::set_setpoint_m(int pool, double level_m) noexcept {
  if (pool < 0 || pool >= n_pools_ || !std::isfinite(level_m)) return;
  const control::Pool& pl = site_->pools[idx(pool)];
  const double v = std::clamp(level_m, pl.sensor_min_m, pl.sensor_max_m);
  snap_.pools[idx(pool)].setpoint_m = v;
  w_dev_[idx(pool)] = v - pl.level_op_m;
}

void ControlLoop::tick() noexcept {
  // read
  if (hal_->read_inputs(in_) == hal::Status::kError) ++snap_.hal_errors;
  // validate
  bool all_valid = true;
  for (int p = 0; p < n_pools_; ++p) {
    const std::size_t i = idx(p);
    valid_[i] = validate(p, in_.levels[i]);
    if (valid_[i]) {
      y_dev_[i] = in_.levels[i].level_m - site_->pools[i].level_op_m;
      snap_.pools[i].level_m = in_.levels[i].level_m;
    } else {
      ++snap_.invalid_samples;
      all_valid = false;
    }
    snap_.pools[i].valid = valid_[i];
  }
  // estimate
  ctl_.on_sensor(y_dev_.data(), valid_.data());
  // control + limit, every Ts
  const bool control_tick = (snap_.tick % static_cast<std::uint64_t>(m_)) == 0;
  if (control_tick) {
    const control::Law law = all_valid ? snap_.law : control::Law::kHold;
    ctl_.on_control(w_dev_.data(), law, u_dev_.data());
    snap_.applied_law = law;
  }
  // write: every tick, so an actuator with a loss-of-signal timer keeps seeing us
  out_.stamp_ns = in_.stamp_ns;
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    out_.gates[i].target_m = site_->gates[i].opening_op_m + ctl_.applied(g);
    out_.gates[i].enable = true;
    snap_.gates[i].command_m = out_.gates[i].target_m;
    snap_.gates[i].position_m = in_.gates[i].opening_m;
  }
  if (hal_->write_outputs(out_) == hal::Status::kError) ++snap_.hal_errors;
  // snapshot
  for (int p = 0; p < n_pools_; ++p) {
    snap_.pools[idx(p)].residual_m = ctl_.residual(p);
    snap_.pools[idx(p)].disturbance_rate_m_s = ctl_.disturbance_rate(p);
  }
  snap_.stamp_ns = in_.stamp_ns;
  snap_.control_tick = control_tick;
  ++snap_.tick;
}

}  // namespace acequia::loop
