#include "acequia/hal/modbus_link.hpp"

#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <tuple>

#include <fmt/format.h>

namespace acequia::hal {

ModbusLink::ModbusLink(const ModbusLinkConfig& cfg, std::unique_ptr<ModbusIo> io)
    : cfg_(cfg), io_(std::move(io)) {
  cmds_.set_travel(cfg_.n_gates, cfg_.gate_min_m, cfg_.gate_max_m);
}

void ModbusLink::start() {
  stop_ = false;
  th_.start("acq-modbus", kServiceStackBytes, [this] { run(); });
}

void ModbusLink::stop() {
  stop_ = true;
  if (th_.joinable()) th_.join();
  // A command handed over but not yet written (a halt at shutdown) is written now, once.
  if (io_ && connected_) {
    for (int g = 0; g < cfg_.n_gates; ++g) {
      BusCommand c;
      if (!cmds_.take(g, &c) || c.gen <= cmds_.done_gen(g)) continue;
      if (write_gate(g, c) == MbError::kOk) cmds_.done(g, c.gen);
    }
  }
  if (io_ && connected_) io_->close();
  connected_ = false;
}

std::array<std::uint64_t, kReplyCheckKinds> ModbusLink::reply_refusals() const noexcept {
  std::array<std::uint64_t, kReplyCheckKinds> r{};
  for (std::size_t k = 0; k < kReplyCheckKinds; ++k) r[k] = refusals_[k].load(std::memory_order_relaxed);
  return r;
}

std::string ModbusLink::last_error() const {
  std::lock_guard<std::mutex> g(err_mu_);
  return err_;
}

std::string ModbusLink::sensor_problem(int i) const {
  std::lock_guard<std::mutex> g(err_mu_);
  return sensor_problem_[us(i)];
}

std::string ModbusLink::gate_problem(int i) const {
  std::lock_guard<std::mutex> g(err_mu_);
  return gate_problem_[us(i)];
}

void ModbusLink::set_problem(std::string* slot, std::string text) {
  std::lock_guard<std::mutex> g(err_mu_);
  if (*slot != text) *slot = std::move(text);
}

template <class Profile>
MbError ModbusLink::read_device(int unit, const Profile& p, std::uint16_t* ir, std::uint16_t* hr,
                                AtomicHealth& h, std::int64_t* sent) {
  const RegSpan in = read_span(p, RegTable::kInput), hold = read_span(p, RegTable::kHolding);
  MbError e = MbError::kOk;
  bool first = true;
  for (const auto& [span, regs, input] : {std::tuple{in, ir, true}, std::tuple{hold, hr, false}}) {
    if (span.count == 0) continue;
    std::int64_t t = 0;
    e = request(false, unit, span.first, span.count, regs, h, &t, input);
    if (first) *sent = t;
    first = false;
    if (e != MbError::kOk) return e;
  }
  return e;
}

// The command as the device's profile lays it out: the target and the control word, in one write
// when they are contiguous (the default map), else two. A halt without a target (kCtlNoTarget: the
// gate's opening is not known) writes the control word only: the drive keeps the target it has.
MbError ModbusLink::write_gate(int g, const BusCommand& c) {
  const GateProfile& p = cfg_.gate_profile;
  const int unit = cfg_.gate_unit[us(g)];
  if ((c.control & codec::kCtlNoTarget) != 0) {
    std::uint16_t ctl = device_control(p, static_cast<std::uint16_t>(c.control & ~codec::kCtlNoTarget));
    return request(true, unit, p.control.address, 1, &ctl, gh_[us(g)]);
  }
  RegSpan a, b;
  const bool one = write_spans(p, &a, &b);
  std::array<std::uint16_t, 4> ra{}, rb{};
  if (!encode_field(p.target, c.target_m, ra.data(), a, cfg_.word_order)) {
    AtomicHealth::inc(gh_[us(g)].write_errors);
    return MbError::kOther;  // the target cannot be represented in the device's type and scale
  }
  const std::uint16_t ctl = device_control(p, c.control);
  (one ? ra : rb)[static_cast<std::size_t>(p.control.address - (one ? a : b).first)] = ctl;
  const MbError e = request(true, unit, a.first, a.count, ra.data(), gh_[us(g)]);
  if (one || e != MbError::kOk) return e;
  return request(true, unit, b.first, b.count, rb.data(), gh_[us(g)]);
}

LevelSample ModbusLink::level(int i, std::int64_t now_ns) const noexcept {
  LevelRead r;
  if (!levels_[us(i)].read(&r)) {  // never read (or a torn read): bad, and no number to mistake
    LevelSample none;
    none.level_m = std::nan("");
    return none;
  }
  r.s.quality = age_quality(r.s.quality, now_ns - r.good_ns, cfg_.uncertain_after_s, cfg_.bad_after_s);
  return r.s;
}

GateSample ModbusLink::gate(int i, std::int64_t now_ns) const noexcept {
  GateRead r;
  if (!gates_[us(i)].read(&r)) {
    GateSample none;
    none.opening_m = std::nan("");
    return none;
  }
  r.s.quality = age_quality(r.s.quality, now_ns - r.good_ns, cfg_.uncertain_after_s, cfg_.bad_after_s);
  return r.s;
}

bool ModbusLink::command(int i, const GateCommand& c) noexcept {
  if (!cmds_.put(i, c)) AtomicHealth::inc(gh_[us(i)].write_errors);  // refused: halted instead
  return connected_.load(std::memory_order_relaxed);
}

bool ModbusLink::wait_written(double timeout_s) const {
  return cmds_.wait_done(timeout_s, [this] { return !connected_.load(); });
}

void ModbusLink::halt_all() noexcept {
  for (int g = 0; g < cfg_.n_gates; ++g) {
    GateRead r;  // a gate never read has no position: halted with no target (CommandBox::halt)
    cmds_.halt(g, gates_[us(g)].read(&r) ? r.s.opening_m : std::nan(""));
  }
}

MbError ModbusLink::request(bool write, int unit, int addr, int n, std::uint16_t* regs, AtomicHealth& h,
                            std::int64_t* sent_mono, bool input) {
  MbError e = MbError::kOther;
  for (int attempt = 0; attempt <= cfg_.retries; ++attempt) {
    int exc = 0;
    if (sent_mono != nullptr) *sent_mono = mono_ns();
    e = write   ? io_->write_registers(unit, addr, n, regs, &exc)
        : input ? io_->read_input_registers(unit, addr, n, regs, &exc)
                : io_->read_holding_registers(unit, addr, n, regs, &exc);
    switch (e) {
      case MbError::kOk:
        return e;
      case MbError::kTimeout:
        AtomicHealth::inc(h.timeouts);
        io_->flush();  // a late reply must not be taken for the next request's
        break;
      case MbError::kBadReply: {
        // Never decoded (LibmodbusIo judged it: hal/modbus_reply.hpp); counted per kind for the link.
        AtomicHealth::inc(h.bad_replies);
        const auto k = static_cast<std::size_t>(io_->last_refusal());
        refusals_[k < kReplyCheckKinds ? k : static_cast<std::size_t>(ReplyCheck::kOther)].fetch_add(
            1, std::memory_order_relaxed);
        io_->flush();
        break;
      }
      case MbError::kException:
        AtomicHealth::inc(h.exceptions);
        return e;  // the device answered: asking again gives the same answer
      case MbError::kLinkLost:
        AtomicHealth::inc(h.link_errors);
        return e;
      case MbError::kOther:
        AtomicHealth::inc(h.link_errors);
        break;
    }
  }
  return e;
}

// One poll_once cycle: its clock, what it asked and what was answered, whether the link was lost.
struct ModbusLink::Cycle {
  std::int64_t now_ns = 0;      // the cycle's start
  std::int64_t cycle_mono = 0;  // mono_ns() then
  bool loop_alive = true;
  bool lost = false;
  int answered = 0, asked = 0;
  [[nodiscard]] std::int64_t stamp(std::int64_t sent) const noexcept { return now_ns + (sent - cycle_mono); }
  bool link_lost(MbError e) noexcept {
    if (e == MbError::kLinkLost) lost = true;
    return lost;
  }
};

bool ModbusLink::connect_if_due(std::int64_t now_ns) {
  if (now_ns < next_connect_ns_) return false;
  std::string err;
  if (!io_->connect(&err)) {
    {
      std::lock_guard<std::mutex> g(err_mu_);
      err_ = err;
    }
    reconnects_.fetch_add(1);
    next_connect_ns_ = now_ns + to_ns(backoff_s_);
    backoff_s_ = std::min(backoff_s_ * 2.0, cfg_.reconnect_max_backoff_s);
    return false;
  }
  backoff_s_ = 0.1;
  if (lost_at_ns_ >= 0) last_outage_s_ = static_cast<double>(now_ns - lost_at_ns_) * 1e-9;
  lost_at_ns_ = -1;
  connected_ = true;
  return true;
}

void ModbusLink::write_pending(int g, Cycle& cy) {
  AtomicHealth& h = gh_[us(g)];
  BusCommand c;
  if (cmds_.take(g, &c) && (cy.loop_alive || c.gen > cmds_.done_gen(g))) {
    // A gate in local/manual at the actuator belongs to the operator there: it gets neither
    // enable nor halt from us (control word 0), so a remote halt cannot fight the local controls.
    GateRead last;
    const bool local = gates_[us(g)].read(&last) && last.s.local;
    BusCommand w = c;
    constexpr auto kKeep = static_cast<std::uint16_t>(codec::kCtlFaultReset | codec::kCtlNoTarget);
    if (local && (c.control & ~kKeep) == codec::kCtlHalt)
      w.control = static_cast<std::uint16_t>(c.control & kKeep);
    AtomicHealth::inc(h.writes);
    ++cy.asked;
    const MbError e = write_gate(g, w);
    if (e == MbError::kOk) {
      ++cy.answered;
      cmds_.done(g, c.gen);
      if (have_echo_[us(g)] && !echo_pending_[us(g)]) echo_pending_[us(g)] = true;
    } else {
      AtomicHealth::inc(h.write_errors);
      (void)cy.link_lost(e);
    }
  }
}

void ModbusLink::read_gate(int g, Cycle& cy) {
  AtomicHealth& h = gh_[us(g)];
  const int unit = cfg_.gate_unit[us(g)];
  const GateProfile& gp = cfg_.gate_profile;
  std::array<std::uint16_t, 125> ir{}, hr{};
  ++cy.asked;
  std::int64_t sent = 0;
  const MbError e = read_device(unit, gp, ir.data(), hr.data(), h, &sent);
  if (e != MbError::kOk) {
    (void)cy.link_lost(e);
    return;  // keep the last sample; it ages to uncertain and bad
  }
  ++cy.answered;
  const RegSpan gin = read_span(gp, RegTable::kInput), ghold = read_span(gp, RegTable::kHolding);
  auto regs_of = [&](const RegField& f) { return f.table == RegTable::kInput ? ir.data() : hr.data(); };
  auto span_of = [&](const RegField& f) { return f.table == RegTable::kInput ? gin : ghold; };
  const std::uint16_t st =
      canonical_gate_status(gp, field_u16(gp.status, regs_of(gp.status), span_of(gp.status)));
  GateSample s;
  const std::int64_t t_read = cy.stamp(sent);
  s.opening_m = decode_field(gp.position, regs_of(gp.position), span_of(gp.position), cfg_.word_order);
  s.stamp_ns = t_read;
  s.moving = (st & codec::kStMoving) != 0;
  s.fault = (st & codec::kStFault) != 0;
  s.local = (st & codec::kStLocal) != 0;
  s.quality = Quality::kGood;
  // Echo: a write the actuator took advances its counter; one that it did not is reported.
  if (gp.echo.present) {
    const std::uint16_t echo = field_u16(gp.echo, regs_of(gp.echo), span_of(gp.echo));
    if (echo_pending_[us(g)]) {
      echo_missed_[us(g)] = echo == echo_ref_[us(g)];
      if (echo_missed_[us(g)]) AtomicHealth::inc(h.echo_errors);
      echo_pending_[us(g)] = false;
    }
    echo_ref_[us(g)] = echo;
    have_echo_[us(g)] = true;
    if (echo_missed_[us(g)]) s.quality = Quality::kUncertain;
  }
  const double lo = cfg_.gate_min_m[us(g)], hi = cfg_.gate_max_m[us(g)];
  if (!std::isfinite(s.opening_m) || (hi > lo && (s.opening_m < lo - 0.01 || s.opening_m > hi + 0.01))) {
    AtomicHealth::inc(h.bad_values);  // never passed on as a position
    const double sw =
        decode_field_swapped(gp.position, regs_of(gp.position), span_of(gp.position), cfg_.word_order);
    set_problem(
        &gate_problem_[us(g)],
        std::isfinite(sw) && sw >= lo - 0.01 && sw <= hi + 0.01
            ? fmt::format("gate {} reads {:.6g} m: check word_order (the other order reads {:.4f} m)", g + 1,
                          s.opening_m, sw)
            : fmt::format("gate {} reads {:.6g} m, outside its travel [{}, {}] m: check the profile's "
                          "position type, scale and address",
                          g + 1, s.opening_m, lo, hi));
    GateRead prev;
    if (gates_[us(g)].read(&prev)) {
      prev.s.quality = Quality::kBad;
      gates_[us(g)].publish(prev);
    }
    return;
  }
  AtomicHealth::inc(h.ok);
  set_problem(&gate_problem_[us(g)], {});
  gates_[us(g)].publish(GateRead{s, t_read});
}

void ModbusLink::read_sensor(int p, Cycle& cy) {
  AtomicHealth& h = sh_[us(p)];
  const SensorProfile& sp = cfg_.sensor_profile;
  std::array<std::uint16_t, 125> ir{}, hr{};
  ++cy.asked;
  std::int64_t sent = 0;
  const MbError e = read_device(cfg_.sensor_unit[us(p)], sp, ir.data(), hr.data(), h, &sent);
  if (e != MbError::kOk) {
    (void)cy.link_lost(e);
    return;
  }
  ++cy.answered;
  const RegSpan sin = read_span(sp, RegTable::kInput), shold = read_span(sp, RegTable::kHolding);
  auto regs_of = [&](const RegField& f) { return f.table == RegTable::kInput ? ir.data() : hr.data(); };
  auto span_of = [&](const RegField& f) { return f.table == RegTable::kInput ? sin : shold; };
  LevelSample s;
  const std::int64_t t_read = cy.stamp(sent);
  s.level_m = decode_field(sp.level, regs_of(sp.level), span_of(sp.level), cfg_.word_order);
  s.stamp_ns = t_read;
  // Without a counter register every read is a new measurement (staleness is the link's age).
  s.counter = sp.counter.present ? field_u16(sp.counter, regs_of(sp.counter), span_of(sp.counter))
                                 : ++synth_counter_[us(p)];
  const std::uint16_t st =
      sp.status.present
          ? canonical_sensor_status(sp, field_u16(sp.status, regs_of(sp.status), span_of(sp.status)))
          : 0;
  s.quality = Quality::kGood;
  // A value no level sensor of this range can read (beyond the range by more than its width on
  // either side) is a decoding error: a wrong word order, type, scale or address.
  const double lo = cfg_.sensor_min_m[us(p)], hi = cfg_.sensor_max_m[us(p)], w = hi - lo;
  const bool absurd = !std::isfinite(s.level_m) || (w > 0.0 && (s.level_m < lo - w || s.level_m > hi + w));
  if (absurd && std::isfinite(s.level_m)) {
    const double sw = decode_field_swapped(sp.level, regs_of(sp.level), span_of(sp.level), cfg_.word_order);
    set_problem(
        &sensor_problem_[us(p)],
        std::isfinite(sw) && sw >= lo - w && sw <= hi + w
            ? fmt::format("level {} reads {:.6g} m: check word_order (the other order reads {:.4f} m)", p + 1,
                          s.level_m, sw)
            : fmt::format("level {} reads {:.6g} m, far outside its range [{}, {}] m: check the profile's "
                          "level type, scale and address",
                          p + 1, s.level_m, lo, hi));
  } else if (!absurd) {
    set_problem(&sensor_problem_[us(p)], {});
  }
  if ((st & (kSensorFault | kSensorRange)) != 0 || absurd) {
    AtomicHealth::inc(h.bad_values);
    s.quality = Quality::kBad;  // the supervisor rejects it (and says why in its fault bits)
  } else {
    AtomicHealth::inc(h.ok);
  }
  levels_[us(p)].publish(LevelRead{s, t_read});
}

void ModbusLink::poll_once(std::int64_t now_ns) {
  if (!connected_ && !connect_if_due(now_ns)) return;
  Cycle cy;
  cy.now_ns = now_ns;
  // Each sample is stamped when the request that it answered went out: the device's value is no
  // older than its last measurement before that and, for a gate, was read between the request and
  // the reply. Stamping on arrival would add the time the reply waited for this thread to run (a
  // busy machine), which shows a gate moving faster than it does. Per request, so a slow device
  // earlier in the cycle does not shift later samples; `now_ns` is the cycle's start.
  cy.cycle_mono = mono_ns();
  // A hung loop: stop rewriting its last commands, the actuators' loss-of-signal stop follows.
  cy.loop_alive = cmds_.loop_alive(cfg_.loop_timeout_s);
  // Gates: the pending command first (then the read shows its echo), then the state.
  for (int g = 0; g < cfg_.n_gates && !cy.lost; ++g) {
    write_pending(g, cy);
    if (cy.lost) break;
    read_gate(g, cy);
  }
  for (int p = 0; p < cfg_.n_sensors && !cy.lost; ++p) read_sensor(p, cy);
  // Nobody answered anything, cycle after cycle: on TCP the connection may be dead without
  // having been reset (a gateway or firewall dropped it); start a new one.
  dead_cycles_ = (cy.asked > 0 && cy.answered == 0) ? dead_cycles_ + 1 : 0;
  if (!cy.lost && cfg_.endpoint.transport == Transport::kTcp && cfg_.dead_cycles_reconnect > 0 &&
      dead_cycles_ >= cfg_.dead_cycles_reconnect) {
    cy.lost = true;
    dead_cycles_ = 0;
  }
  if (cy.lost) {
    io_->close();
    lost_at_ns_ = now_ns;
    losses_.fetch_add(1);
    connected_ = false;
    next_connect_ns_ = now_ns + to_ns(backoff_s_);
    reconnects_.fetch_add(1);
  }
}

void ModbusLink::run() {
  const std::int64_t period = to_ns(cfg_.poll_period_s);
  std::int64_t next = mono_ns();
  while (!stop_.load(std::memory_order_relaxed)) {
    poll_once(mono_ns());
    next += period;
    const std::int64_t now = mono_ns();
    if (next < now) next = now;  // a slow cycle: no catching up in a burst
    while (!stop_.load(std::memory_order_relaxed)) {
      const std::int64_t left = next - mono_ns();
      if (left <= 0) break;
      std::this_thread::sleep_for(std::chrono::nanoseconds(std::min<std::int64_t>(left, 50'000'000)));
    }
  }
}

}  // namespace acequia::hal
