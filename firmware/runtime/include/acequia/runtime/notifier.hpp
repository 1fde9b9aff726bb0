#pragma once
// systemd notification (sd_notify): READY, STOPPING, and WATCHDOG only while the loop is healthy:
// it ticked within the last three periods and is not in a run of consecutive overruns.
#include <atomic>
#include <string>

#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/snapshot_bus.hpp"

namespace acequia::runtime {

class Notifier {
 public:
  explicit Notifier(const SnapshotBus& bus) : bus_(bus) {}
  ~Notifier();
  void ready(const std::string& status);
  void start_watchdog(double sensor_period_real_s, int max_consecutive_overruns);
  void stopping();

 private:
  const SnapshotBus& bus_;
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
