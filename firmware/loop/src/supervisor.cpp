#include "acequia/loop/supervisor.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace acequia::loop {

const char* level_fault_name(std::uint16_t bit) noexcept {
  switch (bit) {
    case kLvlNan:
      return "not-finite";
    case kLvlRange:
      return "out-of-range";
    case kLvlRate:
      return "rate";
    case kLvlStuck:
      return "stuck";
    case kLvlStale:
      return "stale";
    case kLvlQuality:
      return "device-bad";
    default:
      return "?";
  }
}

const char* gate_fault_name(std::uint16_t bit) noexcept {
  switch (bit) {
    case kGateStall:
      return "stall";
    case kGateUncommanded:
      return "uncommanded-motion";
    case kGateActuator:
      return "actuator-fault";
    case kGateStale:
      return "position-unreadable";
    case kGateOverspeed:
      return "overspeed";
    default:
      return "?";
  }
}

namespace {
double sec(std::int64_t ns) {
  return static_cast<double>(ns) * 1e-9;
}
// When a gate sample was measured: the device's stamp when it gives one, else the loop's tick.
std::int64_t measured_at(const hal::GateSample& s, std::int64_t now_ns) {
  return s.stamp_ns > 0 ? s.stamp_ns : now_ns;
}
}  // namespace

LevelAllowances required_allowances(const SensorSpec& s) noexcept {
  const double sigma = std::max(0.0, s.noise_std_m), q = std::max(0.0, s.quantum_m);
  return LevelAllowances{5.0 * std::sqrt(2.0) * sigma + q, 2.0 * q + 3.0 * sigma};
}

SensorSpec declared_sensor(const control::Pool& pool, const SensorSpec* actual) noexcept {
  SensorSpec s{pool.sensor_noise_std_m, pool.sensor_quantum_m};
  if (actual != nullptr) {
    s.noise_std_m = std::max(s.noise_std_m, actual->noise_std_m);
    s.quantum_m = std::max(s.quantum_m, actual->quantum_m);
  }
  return s;
}

void fit_to_sensors(SupervisorConfig* cfg, const control::PlantModel& site,
                    const SensorSpec* actual) noexcept {
  for (int p = 0; p < site.n_pools; ++p) {
    const auto i = static_cast<std::size_t>(p);
    const LevelAllowances need = required_allowances(declared_sensor(site.pools[i], actual));
    LevelSupervision& l = cfg->levels[i];
    l.noise_m = std::max(l.noise_m, need.noise_m);
    l.stuck_change_m = std::max(l.stuck_change_m, need.stuck_change_m);
  }
}

void Supervisor::init(const control::PlantModel& site, const SupervisorConfig& cfg) noexcept {
  site_ = &site;
  cfg_ = cfg;
}

void Supervisor::start(const hal::InputFrame& in, std::int64_t now_ns) noexcept {
  for (int p = 0; p < site_->n_pools; ++p) {
    LevelState& s = lv_[idx(p)];
    LevelTrack& t = lt_[idx(p)];
    s = LevelState{};
    t = LevelTrack{};
    s.value_m = in.levels[idx(p)].level_m;
    t.counter = in.levels[idx(p)].counter;
    t.fresh_ns = t.good_ns = t.stuck_since_ns = now_ns;
    // No reference yet: the first judged sample sets it (with the model's level then).
    t.stuck_ref_m = std::numeric_limits<double>::quiet_NaN();
  }
  for (int g = 0; g < site_->n_gates; ++g) {
    gs_[idx(g)] = GateState{};
    GateTrack& t = gt_[idx(g)];
    t = GateTrack{};
    t.last_pos_m = t.last_target_m = t.stall_ref_m = in.gates[idx(g)].opening_m;
    t.last_ns = t.stall_since_ns = now_ns;
    t.restart_speed_window(in.gates[idx(g)].opening_m, measured_at(in.gates[idx(g)], now_ns));
  }
}

bool Supervisor::check_level(int p, const hal::LevelSample& smp, std::int64_t now_ns,
                             const LevelExpectation& ex) noexcept {
  LevelState& s = lv_[idx(p)];
  LevelTrack& t = lt_[idx(p)];
  const LevelSupervision& c = cfg_.levels[idx(p)];
  const control::Pool& pool = site_->pools[idx(p)];
  s.active = 0;
  // Time-based faults latch only once they have also been seen on min_ticks_to_latch ticks in a
  // row: a loop that was itself held up (a stalled machine; its missed ticks are skipped) finds
  // every sample old on its first tick back, although no device failed.
  const int min_ticks = cfg_.min_ticks_to_latch;
  bool fresh = smp.counter != t.counter;
  if (fresh) {
    t.counter = smp.counter;
    t.fresh_ns = now_ns;
    t.stale_ticks = 0;
  } else if (++t.stale_ticks >= min_ticks && sec(now_ns - t.fresh_ns) > c.stale_s) {
    s.active |= kLvlStale;
  }
  std::uint16_t reject = 0;
  const double v = smp.level_m;
  if (!fresh) {
    reject = s.active;  // nothing new to judge: not usable, but not a rejection of its own
  } else if (std::isfinite(v) && (v < pool.sensor_min_m || v > pool.sensor_max_m)) {
    // A value beyond the sensor's range is out of range, whatever else the device says about it
    // (a sensor sets its status bits on exactly that).
    reject = kLvlRange;
  } else if (smp.quality == hal::Quality::kBad) {
    reject = kLvlQuality;
  } else if (!std::isfinite(v)) {
    reject = kLvlNan;
  } else if (std::abs(v - s.value_m) > c.max_rate_m_s * sec(now_ns - t.good_ns) + c.noise_m) {
    reject = kLvlRate;
  }
  s.active |= reject;
  bool usable = false;
  if (fresh && reject == 0) {
    // Stuck: an identical reading while the canal should have moved. What it should have done is
    // the internal model's change since the reading froze (it knows the dead times and gains and
    // is driven by the applied openings) plus the residual's trend measured before the freeze (an
    // unmeasured offtake the controller compensates makes the model drift while the level stays).
    // The trend is known to within about stuck_change_m over its window, so the expected change
    // must beat stuck_change_m (1 + elapsed / window). Gate travel alone is no evidence: after a
    // long rest the gates move for a whole dead time before any level can.
    const double residual = v - ex.model_m;
    if (v != t.stuck_ref_m || !ex.known) {
      t.stuck_ref_m = v;
      t.stuck_since_ns = now_ns;
      t.model_ref_m = ex.model_m;
      t.trend_ref_m_s = t.trend_m_s(residual, now_ns, c.stuck_trend_window_s);
      t.stuck_confirmed = false;
    } else if (!t.stuck_confirmed) {
      const double elapsed = sec(now_ns - t.stuck_since_ns);
      const double expected = (ex.model_m - t.model_ref_m) + t.trend_ref_m_s * elapsed;
      const double need = c.stuck_change_m * (1.0 + elapsed / c.stuck_trend_window_s);
      if (elapsed > c.stuck_s && std::abs(expected) > need) t.stuck_confirmed = true;
    }
    if (t.stuck_confirmed) {
      s.active |= kLvlStuck;
    } else {
      if (t.res_n == 0 || sec(now_ns - t.res_ns[idx((t.res_head + kTrendSamples - 1) % kTrendSamples)]) >=
                              kTrendSampleS - 1e-6)
        t.push_residual(residual, now_ns);
      s.value_m = v;
      t.good_ns = now_ns;
      usable = true;
    }
  }
  if (reject != 0) t.reject_bits |= reject;
  t.bad_ticks = usable ? 0 : t.bad_ticks + 1;
  if (usable) t.reject_bits = 0;
  s.age_s = sec(now_ns - t.good_ns);
  // The cause is gone when the last new sample passed every check. A tick that brings no new
  // sample (the sensor's period is the tick's, or longer, or the two drift) judges nothing: it
  // keeps the last judgement until the sample is old enough to be stale.
  if (fresh) t.last_sample_ok = usable;
  s.cause_gone = fresh ? usable : t.last_sample_ok && (s.active & kLvlStale) == 0;
  // Latch: stale and stuck at once, rejected samples after bad_after_s (and min_ticks) in a row.
  s.latched |= s.active & (kLvlStale | kLvlStuck);
  if (!usable && s.age_s > c.bad_after_s && t.bad_ticks >= min_ticks)
    s.latched |= static_cast<std::uint16_t>(t.reject_bits & ~kLvlStale);
  s.quality = s.latched != 0 ? hal::Quality::kBad : (usable ? hal::Quality::kGood : hal::Quality::kUncertain);
  return usable && s.latched == 0;
}

void Supervisor::LevelTrack::push_residual(double r, std::int64_t at_ns) noexcept {
  res_m[idx(res_head)] = r;
  res_ns[idx(res_head)] = at_ns;
  res_head = (res_head + 1) % kTrendSamples;
  res_n = std::min(res_n + 1, kTrendSamples);
}

double Supervisor::LevelTrack::trend_m_s(double r_now, std::int64_t now_ns, double window_s) const noexcept {
  // The oldest stored residual within the window; a trend needs at least a minute of history.
  for (int k = res_n; k > 0; --k) {
    const std::size_t i = idx((res_head + kTrendSamples - k) % kTrendSamples);
    const double span = sec(now_ns - res_ns[i]);
    if (span <= window_s + 1e-6) return span >= 60.0 ? (r_now - res_m[i]) / span : 0.0;
  }
  return 0.0;
}

void Supervisor::check_gate(int g, const hal::GateSample& smp, double target_m, bool enabled,
                            std::int64_t now_ns) noexcept {
  GateState& s = gs_[idx(g)];
  GateTrack& t = gt_[idx(g)];
  const GateSupervision& c = cfg_.gates[idx(g)];
  const control::Gate& gate = site_->gates[idx(g)];
  s.local = smp.local;
  if (smp.fault) s.latched |= kGateActuator;
  if (smp.quality == hal::Quality::kBad || !std::isfinite(smp.opening_m)) {
    if (t.bad_since_ns < 0) t.bad_since_ns = now_ns;  // counted from the first tick that saw it
    if (sec(now_ns - t.bad_since_ns) > cfg_.levels[0].bad_after_s) s.latched |= kGateStale;
    return;  // nothing to judge the motion on
  }
  t.bad_since_ns = -1;
  const double pos = smp.opening_m;
  // Speed is judged on the device's stamps when it gives them, else on the loop's ticks, and over a
  // window rather than between two samples: a field device's position lags its stamp by a varying
  // amount (its own update period, the bus), so two close samples can show a normal gate moving at
  // several times its rate. Over the window a timing error of up to (factor - 1) x window is
  // tolerated; a jump larger than factor x rate x window is caught on the sample that shows it.
  const std::int64_t at_ns = measured_at(smp, now_ns);
  // What the gate is supposed to do: go to the target if enabled, stand still otherwise.
  const double goal = enabled ? target_m : (t.was_enabled ? t.last_pos_m : t.last_target_m);
  if (!s.local) {
    const double elapsed = sec(at_ns - t.speed_ref_ns);
    if (elapsed >= 0.0) {
      const double limit = c.overspeed_factor * gate.max_rate_m_s * std::max(elapsed, c.overspeed_window_s);
      if (std::abs(pos - t.speed_ref_m) > limit + 1e-4) s.latched |= kGateOverspeed;
      if (elapsed >= c.overspeed_window_s) t.restart_speed_window(pos, at_ns);
    } else {
      t.restart_speed_window(pos, at_ns);  // the stamps went backwards (a device restarted)
    }
    const double err = std::abs(pos - goal);
    if (std::abs(goal - t.last_target_m) > 1e-9 || enabled != t.was_enabled) t.min_err_m = err;
    t.min_err_m = std::min(t.min_err_m, err);
    if (err > t.min_err_m + c.uncommanded_m) s.latched |= kGateUncommanded;
    // Stall: told to go somewhere, not moving.
    if (enabled && err > c.stall_tol_m) {
      if (std::abs(pos - t.stall_ref_m) > 1e-4) {
        t.stall_ref_m = pos;
        t.stall_since_ns = now_ns;
      } else if (sec(now_ns - t.stall_since_ns) > c.stall_s) {
        s.latched |= kGateStall;
      }
    } else {
      t.stall_ref_m = pos;
      t.stall_since_ns = now_ns;
    }
  } else {
    t.min_err_m = 0.0;
    t.stall_ref_m = pos;
    t.stall_since_ns = now_ns;
    t.restart_speed_window(pos, at_ns);  // moved by hand: judged from where it is when back
  }
  t.last_pos_m = pos;
  t.last_target_m = goal;
  t.was_enabled = enabled;
  t.last_ns = now_ns;
}

void Supervisor::ack() noexcept {
  for (int p = 0; p < site_->n_pools; ++p) lv_[idx(p)].acked = lv_[idx(p)].latched != 0;
  for (int g = 0; g < site_->n_gates; ++g) gs_[idx(g)].acked = gs_[idx(g)].latched != 0;
}

std::uint32_t Supervisor::rearm(const hal::InputFrame& in, std::int64_t now_ns) noexcept {
  std::uint32_t cleared = 0;
  for (int p = 0; p < site_->n_pools; ++p) {
    LevelState& s = lv_[idx(p)];
    LevelTrack& t = lt_[idx(p)];
    const hal::LevelSample& smp = in.levels[idx(p)];
    const control::Pool& pool = site_->pools[idx(p)];
    if (s.latched == 0) continue;
    // Only a reading that passed every check on its tick (the cause is gone: what status shows)
    // and is still present and plausible re-arms a sensor; it becomes the new reference.
    const bool ok = s.cause_gone && smp.quality != hal::Quality::kBad && std::isfinite(smp.level_m) &&
                    smp.level_m >= pool.sensor_min_m && smp.level_m <= pool.sensor_max_m;
    if (!ok) continue;
    s = LevelState{};
    s.value_m = smp.level_m;
    s.cause_gone = true;
    t.counter = smp.counter;
    t.fresh_ns = t.good_ns = t.stuck_since_ns = now_ns;
    t.stuck_ref_m = std::numeric_limits<double>::quiet_NaN();
    t.stuck_confirmed = false;
    t.last_sample_ok = true;
    t.clear_trend();
    t.reject_bits = 0;
    t.stale_ticks = t.bad_ticks = 0;
    t.reported = 0;
    cleared |= 1U << p;
  }
  for (int g = 0; g < site_->n_gates; ++g) {
    GateState& s = gs_[idx(g)];
    GateTrack& t = gt_[idx(g)];
    const hal::GateSample& smp = in.gates[idx(g)];
    if (s.latched == 0) continue;
    if (smp.fault || smp.quality == hal::Quality::kBad || !std::isfinite(smp.opening_m)) continue;
    s.latched = 0;
    s.acked = false;
    t.last_pos_m = t.last_target_m = t.stall_ref_m = smp.opening_m;
    t.min_err_m = 0.0;
    t.was_enabled = false;
    t.stall_since_ns = t.last_ns = now_ns;
    t.restart_speed_window(smp.opening_m, measured_at(smp, now_ns));
    t.reported = 0;
    cleared |= 1U << (16 + g);
  }
  return cleared;
}

std::uint16_t Supervisor::take_new_level_faults(int p) noexcept {
  const std::uint16_t n = static_cast<std::uint16_t>(lv_[idx(p)].latched & ~lt_[idx(p)].reported);
  lt_[idx(p)].reported |= n;
  return n;
}

std::uint16_t Supervisor::take_new_gate_faults(int g) noexcept {
  const std::uint16_t n = static_cast<std::uint16_t>(gs_[idx(g)].latched & ~gt_[idx(g)].reported);
  gt_[idx(g)].reported |= n;
  return n;
}

}  // namespace acequia::loop
