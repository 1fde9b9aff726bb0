#include "acequia/hal/modbus_link.hpp"

#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>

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
      std::uint16_t regs[3] = {0, 0, c.control};
      codec::put_f32(static_cast<float>(c.target_m), cfg_.word_order, regs);
      if (request(true, cfg_.gate_unit[us(g)], 0, 3, regs, gh_[us(g)]) == MbError::kOk) cmds_.done(g, c.gen);
    }
  }
  if (io_ && connected_) io_->close();
  connected_ = false;
}

std::string ModbusLink::last_error() const {
  std::lock_guard<std::mutex> g(err_mu_);
  return err_;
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
    GateRead r;
    cmds_.halt(g, gates_[us(g)].read(&r) ? r.s.opening_m : cfg_.gate_min_m[us(g)]);
  }
}

MbError ModbusLink::request(bool write, int unit, int addr, int n, std::uint16_t* regs, AtomicHealth& h,
                            std::int64_t* sent_mono) {
  MbError e = MbError::kOther;
  for (int attempt = 0; attempt <= cfg_.retries; ++attempt) {
    int exc = 0;
    if (sent_mono != nullptr) *sent_mono = mono_ns();
    e = write ? io_->write_registers(unit, addr, n, regs, &exc)
              : io_->read_input_registers(unit, addr, n, regs, &exc);
    switch (e) {
      case MbError::kOk:
        return e;
      case MbError::kTimeout:
        AtomicHealth::inc(h.timeouts);
        io_->flush();  // a late reply must not be taken for the next request's
        break;
      case MbError::kBadReply:
        AtomicHealth::inc(h.bad_replies);
        io_->flush();
        break;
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

void ModbusLink::poll_once(std::int64_t now_ns) {
  if (!connected_) {
    if (now_ns < next_connect_ns_) return;
    std::string err;
    if (!io_->connect(&err)) {
      {
        std::lock_guard<std::mutex> g(err_mu_);
        err_ = err;
      }
      reconnects_.fetch_add(1);
      next_connect_ns_ = now_ns + to_ns(backoff_s_);
      backoff_s_ = std::min(backoff_s_ * 2.0, cfg_.reconnect_max_backoff_s);
      return;
    }
    backoff_s_ = 0.1;
    connected_ = true;
  }
  bool lost = false;
  int answered = 0, asked = 0;
  // Each sample is stamped when the request that it answered went out: the device's value is no
  // older than its last measurement before that and, for a gate, was read between the request and
  // the reply. Stamping on arrival would add the time the reply waited for this thread to run (a
  // busy machine), which shows a gate moving faster than it does. Per request, so a slow device
  // earlier in the cycle does not shift later samples; `now_ns` is the cycle's start.
  const std::int64_t cycle_mono = mono_ns();
  auto stamp = [&](std::int64_t sent) noexcept { return now_ns + (sent - cycle_mono); };
  // A hung loop: stop rewriting its last commands, the actuators' loss-of-signal stop follows.
  const bool loop_alive = cmds_.loop_alive(cfg_.loop_timeout_s);
  auto link_lost = [&](MbError e) {
    if (e == MbError::kLinkLost) lost = true;
    return lost;
  };
  // Gates: the pending command first (then the read shows its echo), then the state.
  for (int g = 0; g < cfg_.n_gates && !lost; ++g) {
    AtomicHealth& h = gh_[us(g)];
    const int unit = cfg_.gate_unit[us(g)];
    BusCommand c;
    if (cmds_.take(g, &c) && (loop_alive || c.gen > cmds_.done_gen(g))) {
      // A gate in local/manual at the actuator belongs to the operator there: it gets neither
      // enable nor halt from us (control word 0), so a remote halt cannot fight the local controls.
      GateRead last;
      const bool local = gates_[us(g)].read(&last) && last.s.local;
      std::uint16_t regs[3] = {0, 0, local && c.control == codec::kCtlHalt ? std::uint16_t{0} : c.control};
      codec::put_f32(static_cast<float>(c.target_m), cfg_.word_order, regs);
      AtomicHealth::inc(h.writes);
      ++asked;
      const MbError e = request(true, unit, 0, 3, regs, h);
      if (e == MbError::kOk) {
        ++answered;
        cmds_.done(g, c.gen);
        if (have_echo_[us(g)] && !echo_pending_[us(g)]) echo_pending_[us(g)] = true;
      } else {
        AtomicHealth::inc(h.write_errors);
        if (link_lost(e)) break;
      }
    }
    std::uint16_t r[4] = {0, 0, 0, 0};
    ++asked;
    std::int64_t sent = 0;
    const MbError e = request(false, unit, 0, 4, r, h, &sent);
    if (e != MbError::kOk) {
      if (link_lost(e)) break;
      continue;  // keep the last sample; it ages to uncertain and bad
    }
    ++answered;
    AtomicHealth::inc(h.ok);
    GateSample s;
    const std::int64_t t_read = stamp(sent);
    s.opening_m = static_cast<double>(codec::get_f32(r, cfg_.word_order));
    s.stamp_ns = t_read;
    s.moving = (r[2] & codec::kStMoving) != 0;
    s.fault = (r[2] & codec::kStFault) != 0;
    s.local = (r[2] & codec::kStLocal) != 0;
    s.quality = Quality::kGood;
    // Echo: a write the actuator took advances its counter; one that it did not is reported.
    if (echo_pending_[us(g)]) {
      echo_missed_[us(g)] = r[3] == echo_ref_[us(g)];
      if (echo_missed_[us(g)]) AtomicHealth::inc(h.echo_errors);
      echo_pending_[us(g)] = false;
    }
    echo_ref_[us(g)] = r[3];
    have_echo_[us(g)] = true;
    if (echo_missed_[us(g)]) s.quality = Quality::kUncertain;
    const double lo = cfg_.gate_min_m[us(g)], hi = cfg_.gate_max_m[us(g)];
    if (!std::isfinite(s.opening_m) || (hi > lo && (s.opening_m < lo - 0.01 || s.opening_m > hi + 0.01))) {
      AtomicHealth::inc(h.bad_values);  // never passed on as a position
      GateRead prev;
      if (gates_[us(g)].read(&prev)) {
        prev.s.quality = Quality::kBad;
        gates_[us(g)].publish(prev);
      }
      continue;
    }
    gates_[us(g)].publish(GateRead{s, t_read});
  }
  for (int p = 0; p < cfg_.n_sensors && !lost; ++p) {
    AtomicHealth& h = sh_[us(p)];
    std::uint16_t r[4] = {0, 0, 0, 0};
    ++asked;
    std::int64_t sent = 0;
    const MbError e = request(false, cfg_.sensor_unit[us(p)], 0, 4, r, h, &sent);
    if (e != MbError::kOk) {
      if (link_lost(e)) break;
      continue;
    }
    ++answered;
    AtomicHealth::inc(h.ok);
    LevelSample s;
    const std::int64_t t_read = stamp(sent);
    s.level_m = static_cast<double>(codec::get_f32(r, cfg_.word_order));
    s.stamp_ns = t_read;
    s.counter = r[3];
    s.quality = Quality::kGood;
    if ((r[2] & 0x3U) != 0 || !std::isfinite(s.level_m)) {
      AtomicHealth::inc(h.bad_values);
      s.quality = Quality::kBad;  // the supervisor rejects it (and says why in its fault bits)
    }
    levels_[us(p)].publish(LevelRead{s, t_read});
  }
  // Nobody answered anything, cycle after cycle: on TCP the connection may be dead without
  // having been reset (a gateway or firewall dropped it); start a new one.
  dead_cycles_ = (asked > 0 && answered == 0) ? dead_cycles_ + 1 : 0;
  if (!lost && cfg_.endpoint.transport == Transport::kTcp && cfg_.dead_cycles_reconnect > 0 &&
      dead_cycles_ >= cfg_.dead_cycles_reconnect) {
    lost = true;
    dead_cycles_ = 0;
  }
  if (lost) {
    io_->close();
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
