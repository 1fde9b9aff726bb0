#include "acequia/loop/control_loop.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

namespace acequia::loop {

const char* mode_name(Mode m) noexcept {
  switch (m) {
    case Mode::kAuto:
      return "auto";
    case Mode::kPi:
      return "pi";
    case Mode::kManual:
      return "manual";
    case Mode::kHold:
      return "hold";
  }
  return "?";
}

const char* command_error_name(CommandError e) noexcept {
  switch (e) {
    case CommandError::kOk:
      return "ok";
    case CommandError::kBadIndex:
      return "no such pool or gate";
    case CommandError::kNotFinite:
      return "value is not a finite number";
    case CommandError::kOutOfRange:
      return "value outside the allowed range";
    case CommandError::kRampTooFast:
      return "ramp faster than the configured maximum";
    case CommandError::kQueueFull:
      return "command queue full";
    case CommandError::kStillLatched:
      return "still latched: the cause is still there";
  }
  return "?";
}

LoopConfig config_for_law(control::Law law) {
  LoopConfig c;
  if (law == control::Law::kPi) {
    c.initial_mode = Mode::kPi;
  } else if (law == control::Law::kHold) {
    c.initial_mode = Mode::kHold;
  } else {
    c.auto_law = law;
  }
  return c;
}

bool ControlLoop::init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal,
                       control::Law law, std::string* err) {
  return init(site, gains, hal, config_for_law(law), err);
}

bool ControlLoop::init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal,
                       const LoopConfig& cfg, std::string* err) {
  if (hal.n_pools() != site.n_pools || hal.n_gates() != site.n_gates) {
    *err = fmt::format("HAL has {} level sensors / {} gates, the site {} / {}", hal.n_pools(), hal.n_gates(),
                       site.n_pools, site.n_gates);
    return false;
  }
  if (!ctl_.init(site, gains, err)) return false;
  ctl_.set_limit_mode(cfg.limits);
  ctl_.set_move_solver(cfg.move_solver);
  site_ = &site;
  gains_ = &gains;
  hal_ = &hal;
  cfg_ = cfg;
  n_pools_ = site.n_pools;
  n_gates_ = site.n_gates;
  m_ = ctl_.sensor_ticks_per_control();
  dt_s_ = gains.sensor_period_s;
  // Whatever the configuration says, no allowance is below what the site's declared sensors need.
  fit_to_sensors(&cfg_.supervision, site, cfg.has_actual_sensor ? &cfg.actual_sensor : nullptr);
  sup_.init(site, cfg_.supervision);
  snap_ = Snapshot{};
  snap_.n_pools = n_pools_;
  snap_.n_gates = n_gates_;
  snap_.auto_law = cfg.auto_law;
  snap_.box_mode = cfg.initial_mode;
  snap_.monitor_only = cfg.monitor_only;
  for (int p = 0; p < n_pools_; ++p) {
    w_dev_[idx(p)] = 0.0;
    ramp_[idx(p)] = 0.0;
    snap_.pools[idx(p)].setpoint_m = snap_.pools[idx(p)].target_m = site.pools[idx(p)].level_op_m;
  }
  for (int g = 0; g < n_gates_; ++g) snap_.gates[idx(g)].mode = cfg.initial_mode;
  return true;
}

bool ControlLoop::start(std::int64_t now_ns, std::string* err) {
  if (hal_->read_inputs(in_) == hal::Status::kError) {
    *err = "HAL read failed at start-up";
    return false;
  }
  now_ns_ = now_ns != 0 ? now_ns : in_.stamp_ns;
  for (int p = 0; p < n_pools_; ++p) {
    const hal::LevelSample& s = in_.levels[idx(p)];
    const control::Pool& pl = site_->pools[idx(p)];
    if (s.quality == hal::Quality::kBad || !std::isfinite(s.level_m) || s.level_m < pl.sensor_min_m ||
        s.level_m > pl.sensor_max_m) {
      *err = fmt::format("pool {}: level sensor gives no usable value at start-up ({})", p + 1, s.level_m);
      return false;
    }
    y_dev_[idx(p)] = s.level_m - pl.level_op_m;
    snap_.pools[idx(p)].level_m = s.level_m;
    snap_.pools[idx(p)].valid = true;
  }
  for (int g = 0; g < n_gates_; ++g) {
    const hal::GateSample& gs = in_.gates[idx(g)];
    if (gs.quality == hal::Quality::kBad || !std::isfinite(gs.opening_m)) {
      *err = fmt::format("gate {}: opening not readable at start-up", g + 1);
      return false;
    }
    u_dev_[idx(g)] = gs.opening_m - site_->gates[idx(g)].opening_op_m;
    snap_.gates[idx(g)].manual_m = gs.opening_m;
    snap_.gates[idx(g)].command_m = gs.opening_m;
    snap_.gates[idx(g)].position_m = gs.opening_m;
  }
  ctl_.reset(y_dev_.data(), u_dev_.data());
  sup_.start(in_, now_ns_);
  snap_.tick = 0;
  stopped_ = false;
  emit(EventKind::kStarted, -1, 0);
  return true;
}

void ControlLoop::emit(EventKind k, int index, std::uint32_t code, double a, double b) noexcept {
  Event e;
  e.t_ns = now_ns_;
  e.kind = k;
  e.index = static_cast<std::int16_t>(index);
  e.code = code;
  e.a = a;
  e.b = b;
  events_.push(e);
}

void ControlLoop::set_setpoint_m(int pool, double level_m, double ramp_m_s) noexcept {
  Command c;
  c.kind = CommandKind::kSetpoint;
  c.index = static_cast<std::int16_t>(pool);
  c.value = level_m;
  c.ramp_m_s = ramp_m_s;
  apply(c);
}

void ControlLoop::set_law(control::Law law) noexcept {
  Command c;
  c.kind = CommandKind::kBoxMode;
  if (law == control::Law::kPi) {
    c.mode = Mode::kPi;
  } else if (law == control::Law::kHold) {
    c.mode = Mode::kHold;
  } else {
    cfg_.auto_law = law;
    snap_.auto_law = law;
    c.mode = Mode::kAuto;
  }
  apply(c);
}

CommandError validate_command(const Command& c, const control::PlantModel& site,
                              const LoopConfig& cfg) noexcept {
  switch (c.kind) {
    case CommandKind::kSetpoint: {
      if (c.index < 0 || c.index >= site.n_pools) return CommandError::kBadIndex;
      if (!std::isfinite(c.value) || !std::isfinite(c.ramp_m_s)) return CommandError::kNotFinite;
      const control::Pool& pl = site.pools[static_cast<std::size_t>(c.index)];
      // The pool's operating band (within the sensor range): the site's level_min_m .. level_max_m.
      if (c.value < pl.band_min_m() || c.value > pl.band_max_m()) return CommandError::kOutOfRange;
      if (c.ramp_m_s < 0.0 || c.ramp_m_s > cfg.max_ramp_m_s) return CommandError::kRampTooFast;
      return CommandError::kOk;
    }
    case CommandKind::kMode:
      if (c.index < 0 || c.index >= site.n_gates) return CommandError::kBadIndex;
      return CommandError::kOk;
    case CommandKind::kManualOpening: {
      if (c.index < 0 || c.index >= site.n_gates) return CommandError::kBadIndex;
      if (!std::isfinite(c.value)) return CommandError::kNotFinite;
      const control::Gate& gt = site.gates[static_cast<std::size_t>(c.index)];
      if (c.value < gt.min_opening_m || c.value > gt.max_opening_m) return CommandError::kOutOfRange;
      return CommandError::kOk;
    }
    case CommandKind::kBoxMode:
    case CommandKind::kAck:
    case CommandKind::kRearm:
      return CommandError::kOk;
  }
  return CommandError::kBadIndex;
}

void ControlLoop::record(std::uint32_t id, CommandError e, std::uint32_t detail) noexcept {
  snap_.last_command_id = id;
  snap_.last_command_result = e;
  snap_.recent_results[snap_.recent_head % kRecentCommandResults] = CommandResult{id, e, detail};
  ++snap_.recent_head;
}

void ControlLoop::apply(const Command& c) noexcept {
  const CommandError e = validate_command(c, *site_, cfg_);
  ++snap_.commands;
  // A re-arm answers once it is done (finish_rearm): a tripped drive first gets its reset pulse.
  if (!(e == CommandError::kOk && c.kind == CommandKind::kRearm)) record(c.id, e, 0);
  if (e != CommandError::kOk) {
    emit(EventKind::kCommandRefused, c.index, static_cast<std::uint32_t>(e), c.value);
    return;
  }
  // Whatever it changes must be durable before it is answered (the re-arm bumps it when it is done).
  if (c.kind != CommandKind::kRearm) ++snap_.state_gen;
  switch (c.kind) {
    case CommandKind::kSetpoint: {
      PoolSnapshot& ps = snap_.pools[idx(c.index)];
      ps.target_m = c.value;
      const double ramp = c.ramp_m_s > 0.0 ? c.ramp_m_s : cfg_.default_ramp_m_s;
      ramp_[idx(c.index)] = ramp;
      ps.ramp_m_s = ramp;
      if (ramp <= 0.0) {
        ps.setpoint_m = c.value;
        w_dev_[idx(c.index)] = c.value - site_->pools[idx(c.index)].level_op_m;
      }
      emit(EventKind::kSetpointChanged, c.index, 0, c.value, ramp);
      break;
    }
    case CommandKind::kMode:
      snap_.gates[idx(c.index)].mode = c.mode;
      if (c.mode == Mode::kManual) snap_.gates[idx(c.index)].manual_m = snap_.gates[idx(c.index)].position_m;
      emit(EventKind::kModeChanged, c.index, static_cast<std::uint32_t>(c.mode));
      break;
    case CommandKind::kBoxMode:
      snap_.box_mode = c.mode;
      for (int g = 0; g < n_gates_; ++g) {
        snap_.gates[idx(g)].mode = c.mode;
        if (c.mode == Mode::kManual) snap_.gates[idx(g)].manual_m = snap_.gates[idx(g)].position_m;
      }
      emit(EventKind::kModeChanged, -1, static_cast<std::uint32_t>(c.mode));
      break;
    case CommandKind::kManualOpening:
      snap_.gates[idx(c.index)].manual_m = c.value;
      snap_.gates[idx(c.index)].mode = Mode::kManual;
      emit(EventKind::kModeChanged, c.index, static_cast<std::uint32_t>(Mode::kManual), c.value);
      break;
    case CommandKind::kAck:
      sup_.ack();
      emit(EventKind::kAlarmAcked, -1, 0);
      break;
    case CommandKind::kRearm: {
      // Drives that report their own fault get the fault-reset pulse first (never in monitor-only:
      // nothing is written there); the answer waits for theirs.
      std::uint32_t drive = 0;
      for (int g = 0; g < n_gates_; ++g)
        if (in_.gates[idx(g)].fault) drive |= 1U << g;
      if (cfg_.monitor_only) drive = 0;
      if (n_rearms_ > 0 || drive != 0) {
        if ((drive & ~reset_gates_) != 0) {  // (re)start the pulse: a drive not yet getting it
          reset_gates_ |= drive;
          rearm_ticks_ = -1;  // progress_rearm() counts this tick as the pulse's first
          emit(EventKind::kFaultResetSent, -1, drive);
        }
        if (n_rearms_ < kMaxRearmsWaiting)
          rearm_ids_[idx(n_rearms_++)] = c.id;
        else
          record(c.id, CommandError::kQueueFull, 0);
        break;
      }
      rearm_ids_[0] = c.id;
      n_rearms_ = 1;
      finish_rearm();
      break;
    }
  }
}

void ControlLoop::progress_rearm() noexcept {
  if (n_rearms_ == 0 || reset_gates_ == 0) return;
  ++rearm_ticks_;
  if (rearm_ticks_ == kResetPulseTicks) pulse_end_ns_ = now_ns_;  // this tick writes the fall
  if (rearm_ticks_ <= kResetPulseTicks) return;
  bool answered = true;
  for (int g = 0; g < n_gates_; ++g)
    if ((reset_gates_ >> g) & 1U) answered = answered && in_.gates[idx(g)].stamp_ns > pulse_end_ns_;
  if (answered || rearm_ticks_ >= kResetPulseTicks + kResetAnswerTicks) finish_rearm();
}

void ControlLoop::finish_rearm() noexcept {
  const std::uint32_t cleared = sup_.rearm(in_, now_ns_);
  for (int p = 0; p < n_pools_; ++p)
    if (cleared & (1U << p)) {
      // The sensor is back: restart its observer and residual from the measurement (bumpless).
      ctl_.reset_pool(p, in_.levels[idx(p)].level_m - site_->pools[idx(p)].level_op_m);
      emit(EventKind::kFaultCleared, p, 0);
    }
  for (int g = 0; g < n_gates_; ++g)
    if (cleared & (1U << (16 + g))) emit(EventKind::kFaultCleared, 100 + g, 0);
  if (snap_.box_faults != 0) emit(EventKind::kFaultCleared, -1, snap_.box_faults);
  snap_.box_faults = 0;
  snap_.timing.consecutive_overruns = 0;
  // Never "ok" while something stays latched: bit p for a pool, bit 8 + g for a gate.
  std::uint32_t still = 0;
  for (int p = 0; p < n_pools_; ++p)
    if (sup_.level(p).latched != 0) still |= 1U << p;
  for (int g = 0; g < n_gates_; ++g)
    if (sup_.gate(g).latched != 0) still |= 1U << (8 + g);
  // The drives that got the reset: which answered and still report their fault, which did not answer.
  for (int g = 0; g < n_gates_; ++g) {
    if (((reset_gates_ >> g) & 1U) == 0) continue;
    const hal::GateSample& smp = in_.gates[idx(g)];
    if (smp.stamp_ns <= pulse_end_ns_)
      still |= 1U << (24 + g);
    else if (smp.fault)
      still |= 1U << (16 + g);
  }
  const CommandError res = still != 0 ? CommandError::kStillLatched : CommandError::kOk;
  ++snap_.state_gen;  // faults cleared (or not): the answer waits until that is durable
  for (int k = 0; k < n_rearms_; ++k) record(rearm_ids_[idx(k)], res, still);
  if (still != 0)
    emit(EventKind::kCommandRefused, -1, static_cast<std::uint32_t>(CommandError::kStillLatched),
         static_cast<double>(still));
  n_rearms_ = 0;
  reset_gates_ = 0;
  rearm_ticks_ = 0;
}

void ControlLoop::note_timing(const TickTiming& tt) noexcept {
  TimingStats& t = snap_.timing;
  t.last_wake_latency_s = tt.wake_latency_s;
  t.max_wake_latency_s = std::max(t.max_wake_latency_s, tt.wake_latency_s);
  t.last_tick_s = tt.tick_s;
  t.max_tick_s = std::max(t.max_tick_s, tt.tick_s);
  int b = 0;  // decade of the tick time: < 10 us, < 100 us, ... >= 10 ms
  double lim = 1e-5;
  while (b < 7 && tt.tick_s >= lim) {
    ++b;
    lim *= 10.0;
  }
  ++t.hist[idx(b)];
  t.skipped_periods += tt.skipped;
  t.consecutive_overruns = tt.consecutive;
  if (tt.overran) {
    ++t.overruns;
    // index: what was late (1 the wake-up, 2 the tick, 3 both); a: tick [s]; b: wake latency [s]
    emit(EventKind::kOverrun, static_cast<std::int16_t>((tt.late_wakeup ? 1 : 0) | (tt.late_tick ? 2 : 0)),
         tt.consecutive, tt.tick_s, tt.wake_latency_s);
    if (tt.escalate && (snap_.box_faults & kBoxOverrun) == 0) {
      snap_.box_faults |= kBoxOverrun;
      ++snap_.state_gen;
      emit(EventKind::kBoxFault, -1, snap_.box_faults);
    }
  }
}

void ControlLoop::safe_stop() noexcept {
  if (!cfg_.monitor_only) hal_->enter_safe_state();
  stopped_ = true;
  for (int g = 0; g < n_gates_; ++g) {
    snap_.gates[idx(g)].enabled = false;
    snap_.gates[idx(g)].reason = GateReason::kStop;
    emit(EventKind::kGateCommand, g, static_cast<std::uint32_t>(GateReason::kStop),
         snap_.gates[idx(g)].position_m, snap_.gates[idx(g)].position_m);
  }
  emit(EventKind::kStopped, -1, 0);
}

void ControlLoop::tick(std::int64_t now_ns) noexcept {
  auto clk = [this]() noexcept -> std::int64_t { return phase_clock_ != nullptr ? phase_clock_() : 0; };
  const std::int64_t t_start = clk();
  // commands
  Command c;
  while (commands_.pop(&c)) apply(c);
  // read
  if (hal_->read_inputs(in_) == hal::Status::kError) ++snap_.hal_errors;  // counters stall: stale later
  now_ns_ = now_ns != 0 ? now_ns : in_.stamp_ns;
  progress_rearm();
  const std::int64_t t_read = clk();
  // validate and supervise
  supervise_gates();
  // The internal model first advances over the period that just ended, so the stuck check judges
  // each level against what the model expects now (the observers only see the samples after).
  ctl_.advance_model();
  supervise_levels();
  latch_new_gate_faults();
  // estimate
  ctl_.on_sensor(y_dev_.data(), valid_.data());
  // What drives each gate now: fault response, local, or the operator's mode.
  for (int g = 0; g < n_gates_; ++g) decide_gate(g);
  const std::int64_t t_est = clk();
  // control + limit, every Ts
  const bool control_tick = (snap_.tick % static_cast<std::uint64_t>(m_)) == 0;
  if (control_tick) ctl_.on_control(w_dev_.data(), dir_.data(), u_dev_.data());
  const std::int64_t t_ctl = clk();
  // write: every tick, so an actuator with a loss-of-signal timer keeps seeing us
  write_gates(control_tick);
  if (phase_clock_ != nullptr) {
    const std::int64_t t_end = clk();
    const std::int64_t ph[4] = {t_read - t_start, t_est - t_read, t_ctl - t_est, t_end - t_ctl};
    for (int i = 0; i < 4; ++i)
      snap_.timing.max_phase_s[i] = std::max(snap_.timing.max_phase_s[i], static_cast<double>(ph[i]) * 1e-9);
  }
  // snapshot
  for (int p = 0; p < n_pools_; ++p) {
    snap_.pools[idx(p)].residual_m = ctl_.residual(p);
    snap_.pools[idx(p)].disturbance_rate_m_s = ctl_.disturbance_rate(p);
  }
  snap_.stamp_ns = now_ns_;
  snap_.control_tick = control_tick;
  snap_.events_dropped = events_.dropped();
  ++snap_.tick;
}

void ControlLoop::supervise_gates() noexcept {
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    sup_.check_gate(g, in_.gates[i], out_.gates[i].target_m, out_.gates[i].enable && snap_.tick > 0, now_ns_);
    if (std::isfinite(in_.gates[i].opening_m)) snap_.gates[i].position_m = in_.gates[i].opening_m;
  }
}

void ControlLoop::supervise_levels() noexcept {
  for (int p = 0; p < n_pools_; ++p) {
    const std::size_t i = idx(p);
    valid_[i] = sup_.check_level(p, in_.levels[i], now_ns_, LevelExpectation{ctl_.model_level(p), true});
    const LevelState& ls = sup_.level(p);
    if (valid_[i])
      y_dev_[i] = ls.value_m - site_->pools[i].level_op_m;
    else
      ++snap_.invalid_samples;
    PoolSnapshot& ps = snap_.pools[i];
    ps.valid = valid_[i];
    ps.level_m = ls.value_m;
    ps.quality = ls.quality;
    ps.faults = ls.latched;
    ps.active = ls.active;
    ps.cause_gone = ls.cause_gone;
    ps.acked = ls.acked;
    ps.age_s = ls.age_s;
    if (const std::uint16_t nf = sup_.take_new_level_faults(p)) {
      ++snap_.state_gen;
      emit(EventKind::kFaultLatched, p, nf, in_.levels[i].level_m);
    }
    // setpoint ramp
    if (ramp_[i] > 0.0 && ps.setpoint_m != ps.target_m) {
      const double step = ramp_[i] * dt_s_;
      ps.setpoint_m += std::clamp(ps.target_m - ps.setpoint_m, -step, step);
      w_dev_[i] = ps.setpoint_m - site_->pools[i].level_op_m;
    }
  }
}

void ControlLoop::latch_new_gate_faults() noexcept {
  for (int g = 0; g < n_gates_; ++g) {
    if (const std::uint16_t nf = sup_.take_new_gate_faults(g)) {
      ++snap_.state_gen;
      emit(EventKind::kFaultLatched, 100 + g, nf, in_.gates[idx(g)].opening_m);
    }
  }
}

void ControlLoop::decide_gate(int g) noexcept {
  const std::size_t i = idx(g);
  GateSnapshot& gsn = snap_.gates[i];
  const GateSupervision& gc = cfg_.supervision.gates[i];
  const control::Gate& gate = site_->gates[i];
  bool pool_bad = false;
  for (int p = 0; p < n_pools_; ++p) pool_bad = pool_bad || (gains_->pi_gate[idx(p)] == g && sup_.pool_bad(p));
  const double meas_dev = snap_.gates[i].position_m - gate.opening_op_m;
  control::GateDirective& d = dir_[i];
  gsn.local = sup_.gate(g).local;
  gsn.faults = sup_.gate(g).latched;
  gsn.acked = sup_.gate(g).acked;
  if (stopped_) {
    gsn.reason = GateReason::kStop;
    d = {control::GateDirective::Kind::kFollow, control::Law::kHold, meas_dev};
  } else if (sup_.gate_faulted(g) || pool_bad || snap_.box_faults != 0) {
    if (gc.action == FaultAction::kPreset && !sup_.gate_faulted(g)) {
      gsn.reason = GateReason::kFaultPreset;
      d = {control::GateDirective::Kind::kTowards, control::Law::kHold, gc.preset_opening_m - gate.opening_op_m};
    } else {  // a faulted gate itself is never driven anywhere: stop it
      gsn.reason = GateReason::kFaultHold;
      d = {control::GateDirective::Kind::kFollow, control::Law::kHold, meas_dev};
    }
  } else if (gsn.local) {
    gsn.reason = GateReason::kLocal;
    d = {control::GateDirective::Kind::kFollow, control::Law::kHold, meas_dev};
  } else {
    switch (gsn.mode) {
      case Mode::kAuto:
        gsn.reason = GateReason::kControl;
        d = {control::GateDirective::Kind::kLaw, cfg_.auto_law, 0.0};
        break;
      case Mode::kPi:
        gsn.reason = GateReason::kControl;
        d = {control::GateDirective::Kind::kLaw, control::Law::kPi, 0.0};
        break;
      case Mode::kManual:
        gsn.reason = GateReason::kManual;
        d = {control::GateDirective::Kind::kTowards, control::Law::kHold, gsn.manual_m - gate.opening_op_m};
        break;
      case Mode::kHold:
        gsn.reason = GateReason::kHold;
        d = {control::GateDirective::Kind::kLaw, control::Law::kHold, 0.0};
        break;
    }
  }
}

void ControlLoop::write_gates(bool control_tick) noexcept {
  out_.stamp_ns = now_ns_;
  for (int g = 0; g < n_gates_; ++g) {
    const std::size_t i = idx(g);
    GateSnapshot& gsn = snap_.gates[i];
    const bool stop = gsn.reason == GateReason::kFaultHold || gsn.reason == GateReason::kLocal ||
                      gsn.reason == GateReason::kStop;
    out_.gates[i].enable = !stop;
    // Re-arm: the drive's fault-reset bit, held for kResetPulseTicks (the drive clears on its edge).
    out_.gates[i].fault_reset =
        n_rearms_ > 0 && ((reset_gates_ >> g) & 1U) != 0 && rearm_ticks_ < kResetPulseTicks;
    out_.gates[i].target_m = stop ? gsn.position_m : site_->gates[i].opening_op_m + ctl_.applied(g);
    if (cfg_.monitor_only) {
      // Nothing is commanded: show the command, and let the model see the opening the gate kept.
      gsn.would_command_m = out_.gates[i].target_m;
      if (control_tick) ctl_.override_applied(g, gsn.position_m - site_->gates[i].opening_op_m);
      out_.gates[i].enable = false;
      out_.gates[i].target_m = gsn.position_m;
    }
    gsn.enabled = out_.gates[i].enable;
    gsn.command_m = out_.gates[i].target_m;
    if (control_tick)
      emit(EventKind::kGateCommand, g, static_cast<std::uint32_t>(gsn.reason), gsn.command_m, gsn.position_m);
  }
  if (!cfg_.monitor_only && hal_->write_outputs(out_) == hal::Status::kError) ++snap_.hal_errors;
}

const char* gate_label(const GateSnapshot& g, control::Law auto_law) noexcept {
  switch (g.reason) {
    case GateReason::kControl:
      return g.mode == Mode::kPi ? "pi" : control::law_name(auto_law);
    case GateReason::kManual:
      return "manual";
    case GateReason::kHold:
      return "hold";
    case GateReason::kFaultHold:
      return "fault-hold";
    case GateReason::kFaultPreset:
      return "fault-preset";
    case GateReason::kLocal:
      return "local";
    case GateReason::kStop:
      return "stopped";
  }
  return "?";
}

std::string describe_still_latched(std::uint32_t detail, int n_pools, int n_gates) {
  std::string out;
  auto add = [&](const std::string& t) { out += (out.empty() ? "" : "; ") + t; };
  for (int p = 0; p < n_pools; ++p)
    if ((detail >> p) & 1U) add("pool " + std::to_string(p + 1) + " still latched");
  for (int g = 0; g < n_gates; ++g) {
    const std::string n = "gate " + std::to_string(g + 1);
    if ((detail >> (16 + g)) & 1U)
      add(n + ": the drive still reports its fault after the reset (its cause is still there)");
    else if ((detail >> (24 + g)) & 1U)
      add(n + ": the drive did not answer the reset");
    else if ((detail >> (8 + g)) & 1U)
      add(n + " still latched");
  }
  return out;
}

bool find_command_result(const Snapshot& s, std::uint32_t id, CommandResult* out) noexcept {
  for (std::size_t k = 0; k < kRecentCommandResults; ++k) {
    const CommandResult& r = s.recent_results[k];
    if (id != 0 && r.id == id) {
      *out = r;
      return true;
    }
  }
  return false;
}

}  // namespace acequia::loop
