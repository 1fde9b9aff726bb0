#pragma once
// Periodic scheduling on absolute CLOCK_MONOTONIC deadlines (PX4's ScheduledWorkItem is the model),
// as a tested object rather than arithmetic inline in main():
//  - deadlines are absolute (start + k x period), so a late tick never shifts the ones after it;
//  - a tick that ends past the next deadline is an overrun, and the periods it missed are skipped,
//    never run back to back to catch up;
//  - each overrun says what was late: the wake-up (the loop was not scheduled in time) or the
//    tick itself (its work took longer than the period), or both;
//  - consecutive overruns are counted, and from `escalate_after` in a row the outcome says so (the
//    loop latches a box fault and stops every gate);
//  - the clock is injected: a clock that jumps forward (a suspended machine) skips the periods it
//    jumped over; one that reads earlier than the last deadline minus a period (it cannot on
//    CLOCK_MONOTONIC, but a fake can) re-anchors the schedule at now instead of sleeping for ever.
// RT-safe: no allocation, no lock; sleep_until_next() is the only call that waits.
#include <atomic>
#include <cstdint>

#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

class PeriodicScheduler {
 public:
  using Clock = std::int64_t (*)() noexcept;
  using Sleep = bool (*)(std::int64_t deadline_ns) noexcept;  // false: interrupted by a signal

  using Outcome = loop::TickTiming;

  PeriodicScheduler(std::int64_t period_ns, std::uint32_t escalate_after, Clock clock, Sleep sleep) noexcept
      : period_ns_(period_ns), escalate_after_(escalate_after), clock_(clock), sleep_(sleep) {}

  // The first deadline is now: the first tick runs at once.
  void start() noexcept {
    next_ns_ = clock_();
    started_ = false;
  }
  // The deadline of the tick about to run (for its wake latency).
  [[nodiscard]] std::int64_t deadline_ns() const noexcept { return next_ns_; }
  [[nodiscard]] std::int64_t period_ns() const noexcept { return period_ns_; }
  // After a tick that started at wake_ns and ended at end_ns: its outcome; the next deadline is set.
  Outcome account(std::int64_t wake_ns, std::int64_t end_ns) noexcept;
  // Sleeps until the next deadline; returns false if `stop` became true (a signal woke it).
  bool sleep_until_next(const std::atomic<bool>& stop) noexcept;

 private:
  std::int64_t period_ns_;
  std::uint32_t escalate_after_;
  Clock clock_;
  Sleep sleep_;
  std::int64_t next_ns_ = 0;
  std::uint32_t consecutive_ = 0;
  bool started_ = false;
};

}  // namespace acequia::runtime
