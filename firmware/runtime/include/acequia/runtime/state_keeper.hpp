#pragma once
// The state keeper: one thread (`acq-state`) that makes the loop's persisted state durable. It
// watches the snapshot's state generation (loop::Snapshot::state_gen, which advances when a command
// is applied, a fault latches or clears, a box fault latches) and saves the snapshot atomically
// (runtime::write_state: temp file, fsync, rename, fsync of the directory) as soon as it moves, and
// every `state.save_period_s` besides (for the openings and disturbance estimates, which move all
// the time). Front ends wait for durable_gen() to reach their command's generation before they
// answer "ok"; a save that fails is counted, logged at warning priority (rate-limited) and makes
// the waiting front ends answer an error instead. The loop never waits for it.
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>

#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/snapshot_bus.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

class StateKeeper {
 public:
  struct Stats {
    std::uint64_t saves = 0, failures = 0;
    std::uint64_t seq = 0;          // the last save's number
    std::uint64_t durable_gen = 0;  // the highest state generation on disk
    std::string last_error;         // of the last failed save (empty: none yet)
    bool failing = false;           // the last attempt failed
  };

  // path: the state file; first_seq: the number of the first save (the loaded file's + 1).
  StateKeeper(std::string path, std::string config_hash, const SnapshotBus& bus, double save_period_s,
              std::shared_ptr<spdlog::logger> log, std::uint64_t first_seq = 1);
  ~StateKeeper();
  StateKeeper(const StateKeeper&) = delete;
  StateKeeper& operator=(const StateKeeper&) = delete;
  bool start(std::string* err);
  // Stops the thread (the last save is the caller's: save_now()).
  void stop();
  // Saves the latest snapshot now, on the caller's thread (shutdown, after the thread stopped).
  bool save_now(std::string* err);
  // A front end waits for a generation: save as soon as possible (never blocks).
  void nudge() noexcept;

  [[nodiscard]] std::uint64_t durable_gen() const noexcept {
    return durable_gen_.load(std::memory_order_acquire);
  }
  // The highest generation whose save failed (a front end waiting for it answers an error).
  [[nodiscard]] std::uint64_t failed_gen() const noexcept {
    return failed_gen_.load(std::memory_order_acquire);
  }
  [[nodiscard]] Stats stats() const;
  [[nodiscard]] const std::string& path() const noexcept { return path_; }

 private:
  void run();
  bool save(const loop::Snapshot& s, std::string* err);
  std::string path_, hash_;
  const SnapshotBus& bus_;
  double period_s_;
  std::shared_ptr<spdlog::logger> log_;
  mutable std::mutex mu_;  // stats_, seq_, nudged_, last_save_ns_ (never held across a save)
  std::mutex save_mu_;     // one save at a time
  std::condition_variable cv_;
  bool nudged_ = false;
  Stats stats_;
  std::uint64_t seq_;
  std::atomic<std::uint64_t> durable_gen_{0}, failed_gen_{0};
  std::int64_t last_save_ns_ = 0, last_warn_ns_ = 0;
  std::uint64_t unwarned_failures_ = 0, recovered_failures_ = 0;
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
