#include "acequia/runtime/notifier.hpp"

#include <systemd/sd-daemon.h>

#include <algorithm>
#include <chrono>

#include <thread>

namespace acequia::runtime {
namespace {
// A reader waits up to this long for a consistent copy of the loop's snapshot (Seqlock::read_waiting).
constexpr std::chrono::milliseconds kSnapshotWait{100};
}  // namespace

Notifier::~Notifier() {
  stop_ = true;
  if (th_.joinable()) th_.join();
}

void Notifier::ready(const std::string& status) {
  sd_notifyf(0, "READY=1\nSTATUS=%s", status.c_str());
}

void Notifier::start_watchdog(double sensor_period_real_s, int max_consecutive_overruns) {
  std::uint64_t usec = 0;
  if (sd_watchdog_enabled(0, &usec) <= 0) return;
  const auto interval = std::chrono::microseconds(usec / 2);
  const double stall_s = std::max(3.0 * sensor_period_real_s, 0.2);
  th_.start("acq-watchdog", hal::kServiceStackBytes, [this, interval, stall_s, max_consecutive_overruns] {
    std::uint64_t last_tick = 0;
    auto last_change = std::chrono::steady_clock::now();
    while (!stop_) {
      loop::Snapshot s;
      const auto now = std::chrono::steady_clock::now();
      bool keeping_time = true;
      if (bus_.read_waiting(&s, kSnapshotWait)) {
        if (s.tick != last_tick) {
          last_tick = s.tick;
          last_change = now;
        }
        keeping_time = static_cast<int>(s.timing.consecutive_overruns) < max_consecutive_overruns;
      }
      // Only a loop that is ticking and keeping its deadlines keeps the watchdog quiet.
      if (keeping_time && std::chrono::duration<double>(now - last_change).count() < stall_s)
        sd_notify(0, "WATCHDOG=1");
      std::this_thread::sleep_for(interval);
    }
  });
}

void Notifier::stopping() {
  sd_notify(0, "STOPPING=1");
  stop_ = true;
  if (th_.joinable()) th_.join();
}

}  // namespace acequia::runtime
