#pragma once
// The hand-over of gate commands from the loop to a bus I/O thread, shared by the Modbus and CAN
// backends. The loop (the one writer) puts commands; each is checked once more (defence in depth:
// the loop's limiter already guarantees it), generation-counted so the I/O thread knows what is
// new and the shutdown path knows what has gone out, and the time of the loop's last command is
// kept so an I/O thread does not keep a hung loop's last command alive.
#include <time.h>
#include "acequia/control/index.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <thread>

#include "acequia/hal/clock.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/hal.hpp"
#include "acequia/hal/seqlock.hpp"

namespace acequia::hal {

struct BusCommand {
  double target_m = 0.0;      // NaN with codec::kCtlNoTarget
  std::uint16_t control = 0;  // codec::kCtlEnable or codec::kCtlHalt (| kCtlNoTarget), | kCtlFaultReset
  std::uint64_t gen = 0;      // 0: never commanded (nothing is sent before the loop commands)
};

class CommandBox {
 public:
  void set_travel(int n, const std::array<double, kMaxGates>& lo, const std::array<double, kMaxGates>& hi) {
    n_ = n;
    lo_ = lo;
    hi_ = hi;
  }
  // How far outside the travel a measured position may read (the backends' plausibility check).
  static constexpr double kReadingTolerance_m = 0.01;
  // Loop side, RT-safe. An enabled target that is not finite or outside the travel is never
  // handed on: the gate is halted instead (returns false), where it stands -- at the last target
  // handed on, or with no target at all (kCtlNoTarget) -- never at a target made up here (an end
  // of travel). A halt's target (the loop's measured position) is clamped into the travel, so a
  // position read just outside it (by up to kReadingTolerance_m) cannot keep the halt from being
  // encoded; one further out is no position and is treated as none.
  bool put(int i, const GateCommand& c) noexcept {
    const double lo = lo_[us(i)], hi = hi_[us(i)];
    const bool limits = hi > lo;
    const bool finite = std::isfinite(c.target_m);
    const bool inside = finite && (!limits || (c.target_m >= lo && c.target_m <= hi));
    const bool readable =
        finite &&
        (!limits || (c.target_m >= lo - kReadingTolerance_m && c.target_m <= hi + kReadingTolerance_m));
    const std::uint16_t reset = c.fault_reset ? codec::kCtlFaultReset : std::uint16_t{0};
    if (c.enable && inside) {
      hand_over(i, c.target_m, static_cast<std::uint16_t>(codec::kCtlEnable | reset));
    } else if (!c.enable && readable) {
      hand_over(i, limits ? std::clamp(c.target_m, lo, hi) : c.target_m,
                static_cast<std::uint16_t>(codec::kCtlHalt | reset));
    } else {
      halt_in_place(i, std::nan(""), reset);
    }
    return inside;
  }
  // Loop side, RT-safe: the loop is alive at `now_ns` (monotonic).
  void seen(std::int64_t now_ns) noexcept { loop_seen_ns_.store(now_ns, std::memory_order_relaxed); }
  // Loop or shutdown side, RT-safe: halt where it stands. The target is the last one handed on;
  // never commanded, the gate's measured `position_m`; if that is not known either (NaN: the
  // gate was never read, as in `acequia safe-stop` for a gate that does not answer), no target
  // at all (kCtlNoTarget: Modbus writes the control word only, CAN marks the target field void),
  // never an end of travel.
  void halt(int i, double position_m) noexcept { halt_in_place(i, position_m, 0); }
  // I/O side: the latest command of gate i (false, or gen 0: none yet).
  bool take(int i, BusCommand* c) const noexcept { return box_[us(i)].read(c) && c->gen != 0; }
  // I/O side: command `gen` of gate i has been written / sent.
  void done(int i, std::uint64_t gen) noexcept { done_[us(i)].store(gen, std::memory_order_release); }
  [[nodiscard]] std::uint64_t done_gen(int i) const noexcept {
    return done_[us(i)].load(std::memory_order_acquire);
  }
  // I/O side: has the loop commanded within `timeout_s` (always true before its first command
  // and with timeout 0)?
  [[nodiscard]] bool loop_alive(double timeout_s) const noexcept {
    const std::int64_t seen = loop_seen_ns_.load(std::memory_order_relaxed);
    return timeout_s <= 0.0 || seen == 0 || mono_ns() - seen <= to_ns(timeout_s);
  }
  // Non-RT (shutdown, safe-stop): waits until every command handed over is done; stops early
  // when `give_up()` says the bus cannot carry it. True if all are done.
  template <typename GiveUp>
  bool wait_done(double timeout_s, GiveUp give_up) const {
    const std::int64_t end = mono_ns() + to_ns(timeout_s);
    for (;;) {
      bool all = true;
      for (int g = 0; g < n_; ++g) all = all && done_gen(g) >= handed_[us(g)].load(std::memory_order_acquire);
      if (all) return true;
      if (give_up() || mono_ns() > end) return false;
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
  }

 private:
  void halt_in_place(int i, double position_m, std::uint16_t reset) noexcept {
    const BusCommand& last = last_[us(i)];
    const bool had_target =
        last.gen != 0 && (last.control & codec::kCtlNoTarget) == 0 && std::isfinite(last.target_m);
    double target = had_target ? last.target_m : position_m;
    if (!std::isfinite(target)) {
      hand_over(i, std::nan(""), static_cast<std::uint16_t>(codec::kCtlHalt | codec::kCtlNoTarget | reset));
      return;
    }
    if (hi_[us(i)] > lo_[us(i)]) target = std::clamp(target, lo_[us(i)], hi_[us(i)]);
    hand_over(i, target, static_cast<std::uint16_t>(codec::kCtlHalt | reset));
  }
  void hand_over(int i, double target, std::uint16_t ctl) noexcept {
    BusCommand& last = last_[us(i)];
    const bool same_target = (ctl & codec::kCtlNoTarget) != 0 || last.target_m == target;
    if (last.gen != 0 && last.control == ctl && same_target) return;  // nothing new
    last.target_m = target;
    last.control = ctl;
    ++last.gen;
    box_[us(i)].publish(last);
    handed_[us(i)].store(last.gen, std::memory_order_release);
  }
  int n_ = 0;
  std::array<double, kMaxGates> lo_{}, hi_{};
  std::array<BusCommand, kMaxGates> last_{};  // loop side
  std::array<Seqlock<BusCommand>, kMaxGates> box_{};
  std::array<std::atomic<std::uint64_t>, kMaxGates> handed_{}, done_{};
  std::atomic<std::int64_t> loop_seen_ns_{0};
};

}  // namespace acequia::hal
