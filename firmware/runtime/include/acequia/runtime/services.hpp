#pragma once
// The non-real-time side of the firmware, each on its own thread: the logger (loop events to spdlog
// and the action log, snapshots to the rotating telemetry CSV, periodic state saves), the operator
// socket, and the systemd watchdog. They talk to the loop only through lock-free structures: the
// loop's event ring (SPSC), its command ring (SPSC) and a seqlock snapshot; none can block it.
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <functional>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"
#include "acequia/runtime/box_config.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

using SnapshotBus = loop::Seqlock<loop::Snapshot>;

class Logger {
 public:
  Logger(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
         std::shared_ptr<spdlog::logger> log);
  ~Logger();
  void start();
  void stop();  // drains what is left, saves the state once more
  bool save_state_now(std::string* err);

 private:
  void run();
  void drain();
  void telemetry();
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  std::shared_ptr<spdlog::logger> log_;
  std::FILE* actions_ = nullptr;
  std::FILE* tele_ = nullptr;
  long tele_bytes_ = 0;
  std::uint64_t last_tick_ = ~0ULL;
  std::int64_t last_save_ns_ = 0;
  std::atomic<bool> stop_{false};
  std::thread th_;
};

class ControlServer {
 public:
  ControlServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                std::shared_ptr<spdlog::logger> log);
  ~ControlServer();
  bool start(std::string* err);
  void stop();
  // Extra lines for `status` (the field HAL's per-device health); called on the server's thread.
  void set_status_extra(std::function<std::vector<std::string>()> f) { extra_ = std::move(f); }

 private:
  std::function<std::vector<std::string>()> extra_;
  void run();
  std::string handle(const std::string& line);
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  std::shared_ptr<spdlog::logger> log_;
  int fd_ = -1;
  std::uint32_t next_id_ = 1;
  std::atomic<bool> stop_{false};
  std::thread th_;
};

// READY / WATCHDOG / STOPPING to systemd; WATCHDOG only while the loop is healthy: it ticked within
// the last three periods and is not in a run of consecutive overruns.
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
  std::thread th_;
};

std::string format_status(const loop::Snapshot& s, const control::PlantModel& site);

bool parse_mode(const std::string& name, loop::Mode* out) noexcept;  // auto, pi, manual, hold

}  // namespace acequia::runtime
