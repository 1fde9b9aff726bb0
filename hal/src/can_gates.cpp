#include "acequia/hal/can_gates.hpp"

#include <poll.h>
#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>

namespace acequia::hal {

CanGates::CanGates(const CanGatesConfig& cfg, std::unique_ptr<CanPort> port)
    : cfg_(cfg), port_(std::move(port)) {
  cmds_.set_travel(cfg_.n_gates, cfg_.gate_min_m, cfg_.gate_max_m);
  gate_of_node_.fill(-1);
  for (int g = 0; g < cfg_.n_gates; ++g) {
    const int n = cfg_.node[us(g)];
    if (n >= 1 && n <= 127) gate_of_node_[static_cast<std::size_t>(n)] = g;
  }
}

void CanGates::start(std::int64_t now_ns, bool thread) {
  if (!cfg_.listen_only)
    for (int g = 0; g < cfg_.n_gates; ++g) send_nmt_start(g, now_ns);
  if (!thread) return;
  stop_ = false;
  th_.start("acq-can", kServiceStackBytes, [this] { run(); });
}

void CanGates::stop() {
  stop_ = true;
  if (th_.joinable()) th_.join();
}

CanBusHealth CanGates::bus_health() const noexcept {
  CanBusHealth h{bus_off_.load(), restarted_.load(), warnings_.load(),    passive_.load(),
                 other_.load(),   unknown_.load(),   tx_rejected_.load(), 0,
                 up_.load()};
  h.link_down = link_down_.load();
  return h;
}

GateSample CanGates::gate(int i, std::int64_t now_ns) const noexcept {
  Published p;
  if (!pub_[us(i)].read(&p)) {
    GateSample none;
    none.opening_m = std::nan("");  // no number to mistake for a position
    return none;
  }
  GateSample s = p.s;
  if (p.status_ns < 0) s.opening_m = std::nan("");
  const bool fresh = p.status_ns >= 0 && p.heartbeat_ns >= 0 &&
                     now_ns - p.status_ns <= to_ns(cfg_.status_timeout_s) &&
                     now_ns - p.heartbeat_ns <= to_ns(cfg_.heartbeat_timeout_s);
  if (!p.bus_ok || !p.reread || (!p.operational && !cfg_.listen_only) || !fresh)
    s.quality = Quality::kBad;
  else if (!p.echo_ok)
    s.quality = Quality::kUncertain;
  else
    s.quality = Quality::kGood;
  return s;
}

bool CanGates::command(int i, const GateCommand& c) noexcept {
  if (!cmds_.put(i, c)) AtomicHealth::inc(gh_[us(i)].write_errors);  // refused: halted instead
  return up_.load(std::memory_order_relaxed);
}

bool CanGates::wait_sent(double timeout_s) const {
  return cmds_.wait_done(timeout_s, [this] { return cfg_.listen_only || !up_.load(); });
}

void CanGates::halt_all() noexcept {
  for (int g = 0; g < cfg_.n_gates; ++g) {
    Published p;  // no status ever received: no position, halted with no target (CommandBox::halt)
    cmds_.halt(g, pub_[us(g)].read(&p) && p.status_ns >= 0 ? p.s.opening_m : std::nan(""));
  }
}

void CanGates::send_nmt_start(int g, std::int64_t now_ns) noexcept {
  if (!port_->send(codec::encode_nmt_start(cfg_.node[us(g)]))) tx_rejected_.fetch_add(1);
  tr_[us(g)].nmt_ns = now_ns;
}

void CanGates::on_error(const codec::BusErrors& e, std::int64_t now_ns) noexcept {
  if (e.warning) warnings_.fetch_add(1);
  if (e.passive) passive_.fetch_add(1);
  if (e.other) other_.fetch_add(1);
  if (e.bus_off) {
    bus_off_.fetch_add(1);
    bus_ = BusState::kBusOff;
    for (int g = 0; g < cfg_.n_gates; ++g) {
      AtomicHealth::inc(gh_[us(g)].link_errors);
      tr_[us(g)].p.reread = false;  // what we knew of the gates is not trusted any more
    }
  }
  if (e.restarted) {
    restarted_.fetch_add(1);
    if (bus_ == BusState::kBusOff) {
      bus_ = BusState::kRecovering;
      recover_ns_ = now_ns;
    }
  }
}

void CanGates::on_frame(const codec::Frame& f, std::int64_t now_ns) noexcept {
  if (bus_ == BusState::kBusOff) {  // traffic again: the bus is back
    bus_ = BusState::kRecovering;
    recover_ns_ = now_ns;
  }
  const std::uint32_t id = f.id;
  const bool is_status = id > codec::kCobStatus && id <= codec::kCobStatus + 127;
  const bool is_hb = id > codec::kCobHeartbeat && id <= codec::kCobHeartbeat + 127;
  const int node = static_cast<int>(is_status ? id - codec::kCobStatus : id - codec::kCobHeartbeat);
  const int g = (is_status || is_hb) ? gate_of_node_[static_cast<std::size_t>(node)] : -1;
  if (g < 0) {
    unknown_.fetch_add(1);
    return;
  }
  Track& t = tr_[us(g)];
  AtomicHealth& h = gh_[us(g)];
  if (is_status) {
    codec::GateStatus st;
    if (codec::decode_status(node, f, &st) != codec::DecodeError::kOk) {
      AtomicHealth::inc(h.bad_replies);  // short or long: counted, never decoded
      return;
    }
    const double lo = cfg_.gate_min_m[us(g)], hi = cfg_.gate_max_m[us(g)];
    if (hi > lo && (st.opening_m < lo - 0.01 || st.opening_m > hi + 0.01)) {
      AtomicHealth::inc(h.bad_values);  // an impossible position is never passed on
      return;
    }
    AtomicHealth::inc(h.ok);
    t.p.s.opening_m = st.opening_m;
    t.p.s.stamp_ns = now_ns;
    t.p.s.moving = (st.status & codec::kStMoving) != 0;
    t.p.s.fault = (st.status & codec::kStFault) != 0;
    t.p.s.local = (st.status & codec::kStLocal) != 0;
    t.p.status_ns = now_ns;
    t.p.reread = true;
    if (t.sent_gen != 0) {
      if (st.echo_seq == t.seq) {
        t.p.echo_ok = true;
        t.echo_counted = false;
        t.seq_ns = -1;  // nothing outstanding
      } else if (t.seq_ns >= 0 && now_ns - t.seq_ns > to_ns(cfg_.echo_timeout_s)) {
        t.p.echo_ok = false;
        if (!t.echo_counted) AtomicHealth::inc(h.echo_errors);
        t.echo_counted = true;
      }
    }
  } else {
    std::uint8_t nmt = 0;
    if (codec::decode_heartbeat(node, f, &nmt) != codec::DecodeError::kOk) {
      AtomicHealth::inc(h.bad_replies);
      return;
    }
    t.p.heartbeat_ns = now_ns;
    t.p.operational = nmt == codec::kNmtOperational;
    if (!t.p.operational && !cfg_.listen_only && bus_ == BusState::kUp &&
        now_ns - t.nmt_ns > to_ns(cfg_.nmt_retry_s))
      send_nmt_start(g, now_ns);  // a node that rebooted comes back pre-operational
  }
}

void CanGates::step(std::int64_t now_ns) noexcept {
  codec::Frame f;
  codec::BusErrors e;
  for (int k = 0; k < 512; ++k) {  // bounded: a babbling bus cannot keep this thread here
    const int r = port_->receive(&f, &e);
    if (r == 0) break;
    if (r == 2)
      on_error(e, now_ns);
    else
      on_frame(f, now_ns);
  }
  // The interface itself gone (adapter unplugged) or down: as a bus-off, and the socket is opened
  // again once a second until it works.
  if (!port_->link_ok()) {
    if (bus_ != BusState::kBusOff) {
      link_down_.fetch_add(1);
      bus_ = BusState::kBusOff;
      for (int g = 0; g < cfg_.n_gates; ++g) {
        AtomicHealth::inc(gh_[us(g)].link_errors);
        tr_[us(g)].p.reread = false;
      }
    }
    if (reopen_ns_ < 0 || now_ns - reopen_ns_ > 1'000'000'000LL) {
      reopen_ns_ = now_ns;
      try {
        std::string err;
        if (port_->reopen(&err)) {
          bus_ = BusState::kRecovering;
          recover_ns_ = now_ns;
        }
      } catch (...) {  // out of memory while reopening: try again in a second
      }
    }
  }
  if (bus_ == BusState::kRecovering) {
    bool all = true;
    for (int g = 0; g < cfg_.n_gates; ++g) all = all && tr_[us(g)].p.reread;
    // One dead node must not keep the others stopped: after the recovery timeout the bus is up
    // and the gates that have not reported stay bad (their faults latch).
    if (all || (recover_ns_ >= 0 && now_ns - recover_ns_ > to_ns(cfg_.recovery_timeout_s))) {
      bus_ = BusState::kUp;
      if (!cfg_.listen_only)
        for (int g = 0; g < cfg_.n_gates; ++g) send_nmt_start(g, now_ns);
    }
  }
  const bool up = bus_ == BusState::kUp;
  up_.store(up, std::memory_order_relaxed);
  const bool loop_alive = cmds_.loop_alive(cfg_.loop_timeout_s);
  if (up && !cfg_.listen_only) {
    if (loop_alive && (hb_ns_ < 0 || now_ns - hb_ns_ >= to_ns(cfg_.heartbeat_period_s))) {
      if (!port_->send(codec::encode_heartbeat(cfg_.controller_node, codec::kNmtOperational)))
        tx_rejected_.fetch_add(1);
      hb_ns_ = now_ns;
    }
    for (int g = 0; g < cfg_.n_gates; ++g) {
      Track& t = tr_[us(g)];
      BusCommand c;
      if (!cmds_.take(g, &c)) continue;  // nothing is sent before the loop commands
      const bool changed = c.gen != t.sent_gen;
      if (!changed && (!loop_alive || now_ns - t.sent_ns < to_ns(cfg_.command_refresh_s))) continue;
      if (changed) {
        t.seq = static_cast<std::uint8_t>(t.seq + 1);
        if (t.seq_ns < 0) t.seq_ns = now_ns;  // the oldest sequence not echoed yet
        t.sent_gen = c.gen;
      }
      codec::Frame cf;
      const double lo = cfg_.gate_min_m[us(g)], hi = cfg_.gate_max_m[us(g)];
      // As on Modbus: a gate in local gets neither enable nor halt (control word 0, or only the
      // no-target bit, which voids the target field).
      const std::uint16_t ctl = t.p.s.local && (c.control & ~codec::kCtlNoTarget) == codec::kCtlHalt
                                    ? static_cast<std::uint16_t>(c.control & codec::kCtlNoTarget)
                                    : c.control;
      if (codec::encode_command(cfg_.node[us(g)], c.target_m, ctl, t.seq, lo, hi > lo ? hi : 1e3, &cf) !=
          codec::DecodeError::kOk) {
        AtomicHealth::inc(gh_[us(g)].write_errors);  // never sent: the loop limits make this a bug
        continue;
      }
      AtomicHealth::inc(gh_[us(g)].writes);
      t.sent_ns = now_ns;
      if (!port_->send(cf)) {
        AtomicHealth::inc(gh_[us(g)].write_errors);
        tx_rejected_.fetch_add(1);
        t.sent_gen = 0;  // not sent: try again next cycle
        continue;
      }
      cmds_.done(g, c.gen);
    }
  }
  for (int g = 0; g < cfg_.n_gates; ++g) {
    tr_[us(g)].p.bus_ok = up;
    pub_[us(g)].publish(tr_[us(g)].p);
  }
}

void CanGates::run() {
  while (!stop_.load(std::memory_order_relaxed)) {
    const int fd = port_->fd();
    if (fd >= 0) {
      pollfd pfd{fd, POLLIN, 0};
      (void)::poll(&pfd, 1, 10);
    } else {
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    step(mono_ns());
  }
}

}  // namespace acequia::hal
