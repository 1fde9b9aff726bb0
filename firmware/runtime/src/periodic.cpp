#include "acequia/runtime/periodic.hpp"

namespace acequia::runtime {

PeriodicScheduler::Outcome PeriodicScheduler::account(std::int64_t wake_ns, std::int64_t end_ns) noexcept {
  Outcome o;
  const std::int64_t deadline = next_ns_;
  o.tick_s = static_cast<double>(end_ns - wake_ns) * 1e-9;
  // The first tick has no deadline it could have missed (it runs when the loop starts).
  o.wake_latency_s = started_ ? static_cast<double>(wake_ns - deadline) * 1e-9 : 0.0;
  started_ = true;
  if (end_ns < deadline - period_ns_) {
    // The clock went back (not CLOCK_MONOTONIC; a fake or a broken one): re-anchor at now.
    next_ns_ = end_ns + period_ns_;
    consecutive_ = 0;
    return o;
  }
  next_ns_ = deadline + period_ns_;
  o.overran = end_ns > next_ns_;
  if (o.overran) {
    // Missed periods are skipped, never run back to back.
    o.skipped = static_cast<std::uint64_t>((end_ns - next_ns_) / period_ns_ + 1);
    next_ns_ += static_cast<std::int64_t>(o.skipped) * period_ns_;
    const std::int64_t late = wake_ns - deadline, took = end_ns - wake_ns;
    o.late_wakeup = late >= period_ns_;
    o.late_tick = took > period_ns_;
    if (!o.late_wakeup && !o.late_tick) (late > took ? o.late_wakeup : o.late_tick) = true;  // part of each
    ++consecutive_;
  } else {
    consecutive_ = 0;
  }
  o.consecutive = consecutive_;
  o.escalate = escalate_after_ > 0 && consecutive_ >= escalate_after_;
  return o;
}

bool PeriodicScheduler::sleep_until_next(const std::atomic<bool>& stop) noexcept {
  while (!stop.load(std::memory_order_relaxed))
    if (sleep_(next_ns_)) return true;
  return false;
}

}  // namespace acequia::runtime
