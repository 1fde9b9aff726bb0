#include "acequia/runtime/logger.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <filesystem>

#include "acequia/runtime/log.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/status_text.hpp"

namespace acequia::runtime {

Logger::Logger(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus, TelemetryRing& telemetry,
               std::shared_ptr<spdlog::logger> log, const StateKeeper* keeper)
    : box_(box), lp_(lp), bus_(bus), tele_ring_(telemetry), log_(std::move(log)), keeper_(keeper) {}

Logger::~Logger() {
  stop();
}

void Logger::start() {
  const auto& c = box_.cfg;
  std::error_code ec;
  std::filesystem::create_directories(c.log_dir, ec);
  const std::string ap = (std::filesystem::path(c.log_dir) / c.action_log).string();
  actions_ = std::make_unique<RotatingFile>(ap, c.action_log_max_bytes, c.action_log_files);
  std::string err;
  // A file that cannot be opened now is tried again at every write; what it loses is counted.
  if (!actions_->open(&err))
    log_->warn("action log {}: {}; its lines are lost (counted) until it opens", ap, err);
  if (!c.telemetry.empty()) {
    std::string h = "tick,t_s,box_faults,tick_us";
    for (int i = 1; i <= box_.site.n_pools; ++i) h += fmt::format(",h{0}_m,w{0}_m,q{0},f{0}", i);
    for (int i = 1; i <= box_.site.n_gates; ++i) h += fmt::format(",u{0}_cmd_m,u{0}_pos_m,mode{0},gf{0}", i);
    h += ",write_errors\n";
    const std::string tp = (std::filesystem::path(c.log_dir) / c.telemetry).string();
    tele_ = std::make_unique<RotatingFile>(tp, c.telemetry_max_bytes, c.telemetry_files, h);
    if (!tele_->open(&err))
      log_->warn("telemetry {}: {}; its rows are lost (counted) until it opens", tp, err);
  }
  th_.start("acq-logger", hal::kServiceStackBytes, [this] { run(); });
}

void Logger::stop() {
  if (!th_.joinable()) return;
  stop_ = true;
  th_.join();
  drain_events();
  drain_telemetry();
  if (tele_ring_.dropped() > 0)
    log_->warn("telemetry: {} rows written, {} rows dropped in all (the logger fell behind the loop)",
               rows_.load(), tele_ring_.dropped());
  if (actions_) actions_->close();
  if (tele_) tele_->close();
  note_write_errors();
  const WriteErrors w = write_errors();
  if (w.telemetry_lost + w.actions_lost > 0)
    log_->warn("write errors in all: {} telemetry rows and {} action-log lines could not be written ({}{}{})",
               w.telemetry_lost, w.actions_lost, w.telemetry_error,
               !w.telemetry_error.empty() && !w.actions_error.empty() ? "; " : "", w.actions_error);
}

Logger::WriteErrors Logger::write_errors() const {
  std::lock_guard<std::mutex> g(errors_mu_);
  return errors_;
}

std::vector<std::string> Logger::write_error_lines() const {
  const WriteErrors w = write_errors();
  std::vector<std::string> out;
  if (w.telemetry_lost > 0)
    out.push_back(fmt::format("storage: telemetry {}: {} rows lost in {} failed writes (last: {})",
                              tele_ ? tele_->path() : std::string("?"), w.telemetry_lost,
                              w.telemetry_failed_writes, w.telemetry_error));
  if (w.actions_lost > 0)
    out.push_back(fmt::format("storage: action log {}: {} lines lost in {} failed writes (last: {})",
                              actions_ ? actions_->path() : std::string("?"), w.actions_lost,
                              w.actions_failed_writes, w.actions_error));
  return out;
}

// After each write: copy the files' loss counters for status, warn (at most every 10 s) while
// something is being lost.
void Logger::note_write_errors() {
  WriteErrors w;
  if (tele_) {
    w.telemetry_lost = tele_->lost_records();
    w.telemetry_failed_writes = tele_->failed_writes();
    if (w.telemetry_lost > 0) w.telemetry_error = tele_->last_error();
  }
  if (actions_) {
    w.actions_lost = actions_->lost_records();
    w.actions_failed_writes = actions_->failed_writes();
    if (w.actions_lost > 0) w.actions_error = actions_->last_error();
  }
  const std::uint64_t lost = w.telemetry_lost + w.actions_lost;
  {
    std::lock_guard<std::mutex> g(errors_mu_);
    errors_ = w;
  }
  write_error_count_.store(lost + (keeper_ != nullptr ? keeper_->stats().failures : 0));
  const std::int64_t now = mono_ns();
  if (lost > warned_lost_ && (last_write_warn_ns_ == 0 || now - last_write_warn_ns_ > 10'000'000'000LL)) {
    log_->warn(
        "write error: {} telemetry rows and {} action-log lines lost so far ({} since the last report): "
        "{}{}{}",
        w.telemetry_lost, w.actions_lost, lost - warned_lost_, w.telemetry_error,
        !w.telemetry_error.empty() && !w.actions_error.empty() ? "; " : "", w.actions_error);
    warned_lost_ = lost;
    last_write_warn_ns_ = now;
  }
}

void Logger::drain_events() {
  loop::Event e;
  while (lp_.events().pop(&e)) {
    const double t = static_cast<double>(e.t_ns) * 1e-9;
    switch (e.kind) {
      case loop::EventKind::kStarted:
        log_->info("loop started");
        break;
      case loop::EventKind::kStopped:
        log_->info("loop stopped, motors stopped");
        break;
      case loop::EventKind::kFaultLatched:
        if (e.index >= 100) {
          const std::string f = gate_faults_text(static_cast<std::uint16_t>(e.code));
          LogFields lf{{"ACEQUIA_GATE", std::to_string(e.index - 99)}, {"ACEQUIA_FAULT", f}};
          log_->warn("gate {}: fault latched: {} (opening {:.4f} m)", e.index - 99, f, e.a);
        } else {
          const std::string f = level_faults_text(static_cast<std::uint16_t>(e.code));
          LogFields lf{{"ACEQUIA_POOL", std::to_string(e.index + 1)}, {"ACEQUIA_FAULT", f}};
          log_->warn("pool {}: level fault latched: {} (reading {})", e.index + 1, f, e.a);
        }
        break;
      case loop::EventKind::kFaultCleared:
        log_->info("{} re-armed", e.index < 0      ? std::string("box")
                                  : e.index >= 100 ? fmt::format("gate {}", e.index - 99)
                                                   : fmt::format("pool {}", e.index + 1));
        break;
      case loop::EventKind::kAlarmAcked:
        log_->info("alarms acknowledged");
        break;
      case loop::EventKind::kFaultResetSent:
        for (int g = 0; g < 16; ++g)
          if ((e.code >> g) & 1U) log_->info("gate {}: fault reset sent to the drive (re-arm)", g + 1);
        break;
      case loop::EventKind::kModeChanged:
        log_->info("{}: mode {}{}",
                   e.index < 0 ? std::string("all gates") : fmt::format("gate {}", e.index + 1),
                   loop::mode_name(static_cast<loop::Mode>(e.code)),
                   e.a != 0.0 ? fmt::format(" opening {:.4f} m", e.a) : "");
        break;
      case loop::EventKind::kSetpointChanged:
        log_->info("pool {}: setpoint {:.4f} m{}", e.index + 1, e.a,
                   e.b > 0 ? fmt::format(" (ramp {} m/s)", e.b) : "");
        break;
      case loop::EventKind::kGateCommand:
        if (actions_) {
          static const char* kReason[] = {"control",      "manual", "hold", "fault-hold",
                                          "fault-preset", "local",  "stop"};
          actions_->append(fmt::format("{:.1f} gate={} target_m={:.5f} measured_m={:.5f} reason={}\n", t,
                                       e.index + 1, e.a, e.b, kReason[e.code < 7 ? e.code : 0]));
        }
        break;
      case loop::EventKind::kOverrun: {
        // index: 1 the wake-up was late (the loop was not scheduled in time), 2 the tick's own work.
        const double period = box_.cfg.sensor_period_s / box_.cfg.time_scale;
        const char* what = (e.index & 3) == 3   ? "the wake-up and the tick were both late"
                           : (e.index & 1) != 0 ? "the wake-up was late (the loop was not scheduled in time)"
                                                : "the tick's own work took longer than the period";
        log_->warn(
            "overrun ({} in a row): {}: woke {:.3f} s after its deadline, the tick took {:.3f} s, period "
            "{:.3f} s",
            e.code, what, e.b, e.a, period);
        break;
      }
      case loop::EventKind::kCommandRefused:
        log_->warn("command refused: {} (index {}, value {})",
                   loop::command_error_name(static_cast<loop::CommandError>(e.code)), e.index, e.a);
        break;
      case loop::EventKind::kSampleRejected:
        break;
      case loop::EventKind::kBoxFault:
        log_->error("box fault latched: consecutive overruns; every gate stopped");
        break;
    }
  }
  if (actions_) actions_->flush();
  note_write_errors();
}

void Logger::drain_telemetry() {
  TelemetryRow r;
  bool any = false;
  while (tele_ring_.pop(&r)) {
    if (!tele_) continue;
    std::string row = fmt::format("{},{:.3f},{},{:.1f}", r.tick, r.t_s, r.box_faults, r.tick_us);
    for (int i = 0; i < r.n_pools; ++i) {
      const auto& p = r.pools[static_cast<std::size_t>(i)];
      row += fmt::format(",{:.5f},{:.5f},{},{}", p.level_m, p.setpoint_m, p.quality, p.faults);
    }
    for (int i = 0; i < r.n_gates; ++i) {
      const auto& g = r.gates[static_cast<std::size_t>(i)];
      row += fmt::format(",{:.5f},{:.5f},{},{}", g.command_m, g.position_m, g.label, g.faults);
    }
    row += fmt::format(",{}\n", write_error_count_.load());
    tele_->append(row);
    rows_.fetch_add(1, std::memory_order_relaxed);
    any = true;
  }
  if (any && tele_) {
    tele_->flush();
    note_write_errors();
  }
  const std::uint64_t dropped = tele_ring_.dropped();
  if (dropped > reported_dropped_ && mono_ns() - last_drop_report_ns_ > 10'000'000'000LL) {
    log_->warn(
        "telemetry: {} rows dropped since the last report ({} in all): the logger fell behind the loop",
        dropped - reported_dropped_, dropped);
    reported_dropped_ = dropped;
    last_drop_report_ns_ = mono_ns();
  }
}

std::vector<LinkWatch::Line> LinkWatch::look(const std::vector<hal::DeviceDiagnostic>& diag,
                                             std::int64_t now_ns) {
  std::vector<Line> out;
  for (const auto& d : diag) {
    if (!d.link) continue;
    const bool up = d.quality == hal::Quality::kGood;
    const auto seen = outages_.find(d.device);
    const std::uint64_t missed = seen == outages_.end() ? 0 : d.outages - std::min(d.outages, seen->second);
    outages_[d.device] = d.outages;
    auto it = down_since_.find(d.device);
    if (!up && it == down_since_.end()) {
      out.push_back({true, d.device, fmt::format("field {} is DOWN: {}", d.device, d.detail)});
      down_since_[d.device] = now_ns;
    } else if (up && it != down_since_.end()) {
      out.push_back({false, d.device,
                     fmt::format("field {} is back after {:.1f} s: {}", d.device,
                                 1e-9 * static_cast<double>(now_ns - it->second), d.detail)});
      down_since_.erase(it);
    } else if (up && missed > 0) {
      out.push_back({true, d.device,
                     fmt::format("field {} is DOWN: lost {} time{} since the last look a second ago, "
                                 "reconnected already",
                                 d.device, missed, missed == 1 ? "" : "s")});
      out.push_back(
          {false, d.device,
           d.last_outage_s >= 0.0
               ? fmt::format("field {} is back after {:.1f} s: {}", d.device, d.last_outage_s, d.detail)
               : fmt::format("field {} is back (after less than a second): {}", d.device, d.detail)});
    }
  }
  return out;
}

void Logger::check_links() {
  if (!diag_ || links_off_ || mono_ns() - last_link_check_ns_ < 1'000'000'000LL) return;
  last_link_check_ns_ = mono_ns();
  for (const auto& l : links_.look(diag_(), mono_ns())) {
    LogFields lf{{"ACEQUIA_LINK", l.device}};
    if (l.error)
      log_->error("{}", l.text);
    else
      log_->warn("{}", l.text);
  }
}

void Logger::run() {
  while (!stop_) {
    drain_events();
    drain_telemetry();
    check_links();
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

}  // namespace acequia::runtime
