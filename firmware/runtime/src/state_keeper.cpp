#include "acequia/runtime/state_keeper.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include <chrono>

#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/state_file.hpp"

namespace acequia::runtime {
namespace {
// A reader waits up to this long for a consistent copy of the loop's snapshot (Seqlock::read_waiting).
constexpr std::chrono::milliseconds kSnapshotWait{100};
}  // namespace
namespace {
// How often the keeper looks at the snapshot when nobody nudges it: a fault latched by the loop is
// on disk within about this (plus the disk's sync).
constexpr auto kLookPeriod = std::chrono::milliseconds(5);
// After a failed save, the next attempt waits this long (a full disk is not hammered 200 times a
// second), unless a front end is waiting.
constexpr std::int64_t kRetryNs = 200'000'000;
constexpr std::int64_t kWarnEveryNs = 10'000'000'000;
}  // namespace

StateKeeper::StateKeeper(std::string path, std::string config_hash, const SnapshotBus& bus,
                         double save_period_s, std::shared_ptr<spdlog::logger> log, std::uint64_t first_seq)
    : path_(std::move(path)),
      hash_(std::move(config_hash)),
      bus_(bus),
      period_s_(save_period_s),
      log_(std::move(log)),
      seq_(first_seq) {}

StateKeeper::~StateKeeper() {
  stop();
}

bool StateKeeper::start(std::string* err) {
  last_save_ns_ = mono_ns();
  return th_.start(
      "acq-state", hal::kServiceStackBytes, [this] { run(); }, err);
}

void StateKeeper::stop() {
  if (!th_.joinable()) return;
  {
    std::lock_guard<std::mutex> g(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  th_.join();
}

void StateKeeper::nudge() noexcept {
  {
    std::lock_guard<std::mutex> g(mu_);
    nudged_ = true;
  }
  cv_.notify_one();
}

StateKeeper::Stats StateKeeper::stats() const {
  std::lock_guard<std::mutex> g(mu_);
  Stats s = stats_;
  s.durable_gen = durable_gen();
  return s;
}

bool StateKeeper::save(const loop::Snapshot& s, std::string* err) {
  // One save at a time (save_mu_); mu_ only for the counters, never across the disk's sync, so a
  // front end's nudge() or stats() never waits for a slow disk.
  std::lock_guard<std::mutex> one(save_mu_);
  std::uint64_t seq = 0;
  {
    std::lock_guard<std::mutex> g(mu_);
    seq = seq_;
  }
  const PersistedState st = state_from_snapshot(s, hash_, stamp_now(seq));
  const bool ok = write_state(path_, st, err);
  const std::int64_t now = mono_ns();
  std::lock_guard<std::mutex> g(mu_);
  if (ok) {
    ++stats_.saves;
    stats_.seq = seq;
    seq_ = seq + 1;
    stats_.failing = false;
    last_save_ns_ = now;
    if (s.state_gen > durable_gen_.load(std::memory_order_relaxed))
      durable_gen_.store(s.state_gen, std::memory_order_release);
    if (unwarned_failures_ > 0 || stats_.failures > recovered_failures_) {
      log_->warn("state {}: saved again (save #{}) after {} failed attempt{} in all", path_, seq,
                 stats_.failures, stats_.failures == 1 ? "" : "s");
      unwarned_failures_ = 0;
      recovered_failures_ = stats_.failures;
    }
    return true;
  }
  ++stats_.failures;
  stats_.last_error = *err;
  stats_.failing = true;
  if (s.state_gen > failed_gen_.load(std::memory_order_relaxed))
    failed_gen_.store(s.state_gen, std::memory_order_release);
  ++unwarned_failures_;
  if (last_warn_ns_ == 0 || now - last_warn_ns_ > kWarnEveryNs) {
    log_->warn(
        "state NOT saved ({} failure{} in all): {}; what changed since save #{} would not survive a "
        "restart",
        stats_.failures, stats_.failures == 1 ? "" : "s", *err, stats_.seq);
    last_warn_ns_ = now;
    unwarned_failures_ = 0;
  }
  return false;
}

bool StateKeeper::save_now(std::string* err) {
  loop::Snapshot s;
  if (!bus_.read_waiting(&s, kSnapshotWait)) {
    *err = bus_.published() ? "the loop's state could not be read in time" : "no snapshot yet";
    return false;
  }
  return save(s, err);
}

void StateKeeper::run() {
  loop::Snapshot s;
  std::int64_t retry_at_ns = 0;
  while (!stop_) {
    bool nudged = false, failing = false;
    std::int64_t last_save = 0;
    {
      std::unique_lock<std::mutex> lk(mu_);
      cv_.wait_for(lk, kLookPeriod, [this] { return stop_.load() || nudged_; });
      if (stop_) break;
      nudged = nudged_;
      nudged_ = false;
      failing = stats_.failing;
      last_save = last_save_ns_;
    }
    if (!bus_.read_waiting(&s, kSnapshotWait)) continue;
    const std::int64_t now = mono_ns();
    const bool changed = s.state_gen > durable_gen_.load(std::memory_order_relaxed);
    const bool periodic = static_cast<double>(now - last_save) * 1e-9 >= period_s_;
    if (!changed && !periodic) continue;
    if (failing && now < retry_at_ns && !nudged) continue;
    std::string err;
    if (!save(s, &err)) {
      retry_at_ns = now + kRetryNs;
      if (!changed) {
        std::lock_guard<std::mutex> g(mu_);
        last_save_ns_ = now;  // a failed periodic save is tried again at the next period
      }
    }
  }
}

}  // namespace acequia::runtime
