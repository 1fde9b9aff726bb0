#pragma once
// The logger thread: drains the loop's event ring into the log (real priorities, structured
// fields) and the rotating action log, writes every telemetry row the loop handed over (rotating
// CSV; rows that did not fit the ring are counted and reported). A write that fails (a full disk)
// is never silent: the rows and lines lost are counted, shown by `status` and in the telemetry's
// write_errors column, and logged at warning priority (at most every 10 s while it goes on). It
// talks to the loop only through lock-free rings and the seqlock snapshot. (The persisted state is
// the state keeper's: runtime::StateKeeper.)
#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "acequia/hal/hal.hpp"
#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/rotating_file.hpp"
#include "acequia/runtime/snapshot_bus.hpp"
#include "acequia/runtime/state_keeper.hpp"
#include "acequia/runtime/telemetry.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

// What to log about the field links, from one look at the HAL's diagnostics (the logger looks once
// a second). A link seen down is logged down, and back with how long; a link that was lost and
// came back between two looks (its outage counter moved, it is up again) is logged too, down and
// back, with the outage's length when the backend knows it, so a short outage is never silent.
class LinkWatch {
 public:
  struct Line {
    bool error = false;  // error priority (down), else warning (back)
    std::string device, text;
  };
  std::vector<Line> look(const std::vector<hal::DeviceDiagnostic>& diag, std::int64_t now_ns);

 private:
  std::map<std::string, std::int64_t> down_since_;  // links seen down, since when (mono ns)
  std::map<std::string, std::uint64_t> outages_;    // each link's outage counter at the last look
};

class Logger {
 public:
  // keeper (optional): its failed saves are counted into the telemetry's write_errors column.
  Logger(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus, TelemetryRing& telemetry,
         std::shared_ptr<spdlog::logger> log, const StateKeeper* keeper = nullptr);
  ~Logger();
  void start();
  void stop();  // drains what is left
  // What could not be written, for `status` and the shutdown message.
  struct WriteErrors {
    std::uint64_t telemetry_lost = 0, telemetry_failed_writes = 0, actions_lost = 0,
                  actions_failed_writes = 0;
    std::string telemetry_error, actions_error;  // the last error of each (empty: none)
  };
  [[nodiscard]] WriteErrors write_errors() const;
  // One line per file that lost something ("storage: ..."); empty when nothing was lost.
  [[nodiscard]] std::vector<std::string> write_error_lines() const;
  // The HAL's per-device diagnostics, polled once a second on this thread: a link that goes down
  // or comes back is logged (with how long it was down).
  void watch_links(std::function<std::vector<hal::DeviceDiagnostic>()> f) { diag_ = std::move(f); }
  // Shutdown: the links are about to be stopped on purpose; that is not an outage to log.
  void stop_watching_links() noexcept { links_off_ = true; }
  // Telemetry rows written, and rows the loop could not hand over (ring full).
  [[nodiscard]] std::uint64_t telemetry_rows() const noexcept { return rows_.load(); }
  [[nodiscard]] std::uint64_t write_error_count() const noexcept { return write_error_count_.load(); }
  [[nodiscard]] std::uint64_t telemetry_dropped() const noexcept { return tele_ring_.dropped(); }

 private:
  void run();
  void drain_events();
  void drain_telemetry();
  void check_links();
  void note_write_errors();
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  TelemetryRing& tele_ring_;
  std::shared_ptr<spdlog::logger> log_;
  const StateKeeper* keeper_ = nullptr;
  std::unique_ptr<RotatingFile> actions_, tele_;
  bool header_written_ = false;
  std::atomic<std::uint64_t> rows_{0}, write_error_count_{0};
  mutable std::mutex errors_mu_;
  WriteErrors errors_;
  std::uint64_t warned_lost_ = 0;
  std::int64_t last_write_warn_ns_ = 0;
  std::uint64_t reported_dropped_ = 0;
  std::int64_t last_drop_report_ns_ = 0, last_link_check_ns_ = 0;
  std::function<std::vector<hal::DeviceDiagnostic>()> diag_;
  LinkWatch links_;
  std::atomic<bool> stop_{false}, links_off_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
