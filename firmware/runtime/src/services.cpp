#include "acequia/runtime/services.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <systemd/sd-daemon.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <sstream>

#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/state_file.hpp"

namespace acequia::runtime {
namespace {
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
const char* quality_name(hal::Quality q) {
  switch (q) {
    case hal::Quality::kGood:
      return "good";
    case hal::Quality::kUncertain:
      return "uncertain";
    case hal::Quality::kBad:
      return "BAD";
  }
  return "?";
}
std::string level_faults(std::uint16_t b) {
  std::string s;
  for (std::uint16_t bit = 1; bit != 0 && bit <= 0x20; bit = static_cast<std::uint16_t>(bit << 1))
    if (b & bit) {
      if (!s.empty()) s += ',';  // (appending in place: GCC 12 misreads the operator+ form, -Wrestrict)
      s += loop::level_fault_name(bit);
    }
  return s.empty() ? "-" : s;
}
std::string gate_faults(std::uint16_t b) {
  std::string s;
  for (std::uint16_t bit = 1; bit != 0 && bit <= 0x10; bit = static_cast<std::uint16_t>(bit << 1))
    if (b & bit) {
      if (!s.empty()) s += ',';  // (appending in place: GCC 12 misreads the operator+ form, -Wrestrict)
      s += loop::gate_fault_name(bit);
    }
  return s.empty() ? "-" : s;
}
}  // namespace

std::string format_status(const loop::Snapshot& s, const control::PlantModel& site) {
  std::string o =
      s.monitor_only ? "MONITOR ONLY: reading and supervising everything, commanding nothing\n" : "";
  o += fmt::format("tick {} mode {} box-faults {} commands {} events-dropped {}\n", s.tick,
                   loop::mode_name(s.box_mode), s.box_faults == 0 ? "-" : "overrun", s.commands,
                   s.events_dropped);
  o += fmt::format("timing: last {:.1f} us max {:.1f} us overruns {} skipped {} wake-latency max {:.1f} us\n",
                   1e6 * s.timing.last_tick_s, 1e6 * s.timing.max_tick_s, s.timing.overruns,
                   s.timing.skipped_periods, 1e6 * s.timing.max_wake_latency_s);
  o += fmt::format(
      "tick-time histogram: <10us {} <100us {} <1ms {} <10ms {} <100ms {} <1s {} <10s {} more {}\n",
      s.timing.hist[0], s.timing.hist[1], s.timing.hist[2], s.timing.hist[3], s.timing.hist[4],
      s.timing.hist[5], s.timing.hist[6], s.timing.hist[7]);
  o += fmt::format("phases max [us]: read {:.1f} supervise+estimate {:.1f} control {:.1f} write {:.1f}\n",
                   1e6 * s.timing.max_phase_s[0], 1e6 * s.timing.max_phase_s[1],
                   1e6 * s.timing.max_phase_s[2], 1e6 * s.timing.max_phase_s[3]);
  for (int p = 0; p < s.n_pools; ++p) {
    const auto& ps = s.pools[us(p)];
    o += fmt::format(
        "pool {} ({}): level {:.4f} m setpoint {:.4f} m (target {:.4f}) quality {} age {:.1f} s faults "
        "{}{}\n",
        p + 1, site.pools[us(p)].name, ps.level_m, ps.setpoint_m, ps.target_m, quality_name(ps.quality),
        ps.age_s, level_faults(ps.faults),
        ps.faults == 0 ? "" : (ps.valid ? " (cause gone: re-arm to clear)" : " (active)"),
        ps.acked ? " (acknowledged)" : "");
  }
  for (int g = 0; g < s.n_gates; ++g) {
    const auto& gs = s.gates[us(g)];
    o +=
        fmt::format("gate {} ({}): mode {} driven-by {} command {:.4f} m position {:.4f} m {} faults {}{}\n",
                    g + 1, site.gates[us(g)].name, loop::mode_name(gs.mode), loop::gate_label(gs, s.auto_law),
                    gs.command_m, gs.position_m, gs.enabled ? "enabled" : "stopped", gate_faults(gs.faults),
                    gs.acked ? " (acknowledged)" : "");
    if (s.monitor_only) o += fmt::format("  would command {:.4f} m\n", gs.would_command_m);
  }
  return o;
}

bool parse_mode(const std::string& name, loop::Mode* out) noexcept {
  for (auto m : {loop::Mode::kAuto, loop::Mode::kPi, loop::Mode::kManual, loop::Mode::kHold})
    if (name == loop::mode_name(m)) {
      *out = m;
      return true;
    }
  return false;
}

// ---------------------------------------------------------------------------------------------

Logger::Logger(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
               std::shared_ptr<spdlog::logger> log)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)) {}

Logger::~Logger() {
  stop();
}

void Logger::start() {
  std::filesystem::create_directories(box_.cfg.log_dir);
  const std::string ap = (std::filesystem::path(box_.cfg.log_dir) / box_.cfg.action_log).string();
  actions_ = std::fopen(ap.c_str(), "a");
  if (actions_ == nullptr)
    log_->warn("action log {}: {}; gate actions go to the main log only", ap, std::strerror(errno));
  last_save_ns_ = mono_ns();
  th_ = std::thread([this] { run(); });
}

void Logger::stop() {
  if (!th_.joinable()) return;
  stop_ = true;
  th_.join();
  drain();
  std::string err;
  if (!save_state_now(&err)) log_->error("state not saved: {}", err);
  if (actions_ != nullptr) std::fclose(actions_);
  if (tele_ != nullptr) std::fclose(tele_);
  actions_ = tele_ = nullptr;
}

bool Logger::save_state_now(std::string* err) {
  loop::Snapshot s;
  if (!bus_.read(&s)) {
    *err = "no snapshot yet";
    return false;
  }
  const auto st = state_from_snapshot(s, box_.config_hash, wall_unix_s());
  const std::string path = (std::filesystem::path(box_.cfg.state_dir) / "state.toml").string();
  return write_state(path, st, err);
}

void Logger::drain() {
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
        if (e.index >= 100)
          log_->warn("gate {}: fault latched: {} (opening {:.4f} m)", e.index - 99,
                     gate_faults(static_cast<std::uint16_t>(e.code)), e.a);
        else
          log_->warn("pool {}: level fault latched: {} (reading {})", e.index + 1,
                     level_faults(static_cast<std::uint16_t>(e.code)), e.a);
        break;
      case loop::EventKind::kFaultCleared:
        log_->info("{} re-armed", e.index < 0      ? std::string("box")
                                  : e.index >= 100 ? fmt::format("gate {}", e.index - 99)
                                                   : fmt::format("pool {}", e.index + 1));
        break;
      case loop::EventKind::kAlarmAcked:
        log_->info("alarms acknowledged");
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
        if (actions_ != nullptr) {
          static const char* kReason[] = {"control",      "manual", "hold", "fault-hold",
                                          "fault-preset", "local",  "stop"};
          std::fprintf(actions_, "%.1f gate=%d target_m=%.5f measured_m=%.5f reason=%s\n", t, e.index + 1,
                       e.a, e.b, kReason[e.code < 7 ? e.code : 0]);
        }
        break;
      case loop::EventKind::kOverrun:
        log_->warn("overrun: tick took {:.3f} s ({} in a row)", e.a, e.code);
        break;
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
  if (actions_ != nullptr) std::fflush(actions_);
}

void Logger::telemetry() {
  if (box_.cfg.telemetry.empty()) return;
  loop::Snapshot s;
  if (!bus_.read(&s) || s.tick == last_tick_) return;
  last_tick_ = s.tick;
  const std::filesystem::path p = std::filesystem::path(box_.cfg.log_dir) / box_.cfg.telemetry;
  if (tele_ != nullptr && tele_bytes_ > box_.cfg.telemetry_max_bytes) {
    // Size-bounded rotation: telemetry.csv -> .1 -> .2 ... (the oldest dropped).
    std::fclose(tele_);
    tele_ = nullptr;
    for (int i = box_.cfg.telemetry_files - 1; i >= 1; --i) {
      const auto from = i == 1 ? p : std::filesystem::path(p.string() + "." + std::to_string(i - 1));
      std::error_code ec;
      std::filesystem::rename(from, p.string() + "." + std::to_string(i), ec);
    }
  }
  if (tele_ == nullptr) {
    tele_ = std::fopen(p.c_str(), "a");
    if (tele_ == nullptr) return;
    tele_bytes_ = std::ftell(tele_);
    if (tele_bytes_ == 0) {
      std::string h = "tick,t_s,box_faults,tick_us";
      for (int i = 1; i <= s.n_pools; ++i) h += fmt::format(",h{0}_m,w{0}_m,q{0},f{0}", i);
      for (int i = 1; i <= s.n_gates; ++i) h += fmt::format(",u{0}_cmd_m,u{0}_pos_m,mode{0},gf{0}", i);
      h += "\n";
      tele_bytes_ += static_cast<long>(std::fwrite(h.data(), 1, h.size(), tele_));
    }
  }
  std::string row = fmt::format("{},{:.3f},{},{:.1f}", s.tick, static_cast<double>(s.stamp_ns) * 1e-9,
                                s.box_faults, 1e6 * s.timing.last_tick_s);
  for (int i = 0; i < s.n_pools; ++i)
    row += fmt::format(",{:.5f},{:.5f},{},{}", s.pools[us(i)].level_m, s.pools[us(i)].setpoint_m,
                       static_cast<int>(s.pools[us(i)].quality), s.pools[us(i)].faults);
  for (int i = 0; i < s.n_gates; ++i)
    row += fmt::format(",{:.5f},{:.5f},{},{}", s.gates[us(i)].command_m, s.gates[us(i)].position_m,
                       loop::gate_label(s.gates[us(i)], s.auto_law), s.gates[us(i)].faults);
  row += "\n";
  tele_bytes_ += static_cast<long>(std::fwrite(row.data(), 1, row.size(), tele_));
  std::fflush(tele_);
}

void Logger::run() {
  while (!stop_) {
    drain();
    telemetry();
    if (static_cast<double>(mono_ns() - last_save_ns_) * 1e-9 > box_.cfg.state_save_period_s) {
      last_save_ns_ = mono_ns();
      std::string err;
      if (!save_state_now(&err)) log_->warn("state not saved: {}", err);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

// ---------------------------------------------------------------------------------------------

ControlServer::ControlServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                             std::shared_ptr<spdlog::logger> log)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)) {}

ControlServer::~ControlServer() {
  stop();
}

bool ControlServer::start(std::string* err) {
  const std::string& path = box_.cfg.socket_path;
  std::filesystem::create_directories(std::filesystem::path(path).parent_path().empty()
                                          ? std::filesystem::path(".")
                                          : std::filesystem::path(path).parent_path());
  sockaddr_un addr{};
  if (path.size() >= sizeof(addr.sun_path)) {
    *err = fmt::format("control.socket path too long: {}", path);
    return false;
  }
  ::unlink(path.c_str());
  fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  const mode_t old = ::umask(0077);
  const int b = ::bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr));
  ::umask(old);
  if (fd_ < 0 || b != 0 || ::listen(fd_, 4) != 0) {
    *err = fmt::format("control socket {}: {}", path, std::strerror(errno));
    return false;
  }
  ::chmod(path.c_str(), static_cast<mode_t>(box_.cfg.socket_mode));
  th_ = std::thread([this] { run(); });
  return true;
}

void ControlServer::stop() {
  if (!th_.joinable()) return;
  stop_ = true;
  ::shutdown(fd_, SHUT_RDWR);
  th_.join();
  ::close(fd_);
  ::unlink(box_.cfg.socket_path.c_str());
}

void ControlServer::run() {
  while (!stop_) {
    const int c = ::accept4(fd_, nullptr, nullptr, SOCK_CLOEXEC);
    if (c < 0) {
      if (stop_) break;
      continue;
    }
    timeval tv{5, 0};
    ::setsockopt(c, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
    std::string line;
    char ch = 0;
    while (line.size() < 512 && ::read(c, &ch, 1) == 1 && ch != '\n') line += ch;
    const std::string reply = handle(line) + "\n";
    (void)!::write(c, reply.data(), reply.size());
    ::close(c);
  }
}

std::string ControlServer::handle(const std::string& line) {
  std::istringstream in(line);
  std::string verb;
  in >> verb;
  loop::Snapshot s;
  if (verb == "status") {
    if (!bus_.read(&s)) return "error: no snapshot yet";
    std::string o = format_status(s, box_.site);
    if (extra_)
      for (const auto& l : extra_()) o += "field: " + l + "\n";
    return o;
  }
  loop::Command c;
  auto number = [&](double* v) { return static_cast<bool>(in >> *v); };
  if (verb == "setpoint") {
    int pool = 0;
    double level = 0.0, ramp = 0.0;
    if (!(in >> pool) || !number(&level)) return "refused: usage: setpoint POOL LEVEL_M [RAMP_M_S]";
    if (!(in >> ramp)) ramp = 0.0;
    c.kind = loop::CommandKind::kSetpoint;
    c.index = static_cast<std::int16_t>(pool - 1);
    c.value = level;
    c.ramp_m_s = ramp;
  } else if (verb == "mode") {
    std::string which, mode;
    if (!(in >> which >> mode)) return "refused: usage: mode GATE|all auto|pi|manual|hold";
    if (!parse_mode(mode, &c.mode))
      return fmt::format("refused: unknown mode '{}' (auto, pi, manual, hold)", mode);
    if (which == "all") {
      c.kind = loop::CommandKind::kBoxMode;
    } else {
      c.kind = loop::CommandKind::kMode;
      try {
        c.index = static_cast<std::int16_t>(std::stoi(which) - 1);
      } catch (...) {
        return "refused: GATE must be a number or all";
      }
    }
  } else if (verb == "manual") {
    int gate = 0;
    double opening = 0.0;
    if (!(in >> gate) || !number(&opening)) return "refused: usage: manual GATE OPENING_M";
    c.kind = loop::CommandKind::kManualOpening;
    c.index = static_cast<std::int16_t>(gate - 1);
    c.value = opening;
  } else if (verb == "ack") {
    c.kind = loop::CommandKind::kAck;
  } else if (verb == "rearm") {
    c.kind = loop::CommandKind::kRearm;
  } else {
    return fmt::format("refused: unknown command '{}' (status, setpoint, mode, manual, ack, rearm)", verb);
  }
  if (const auto e = loop::validate_command(c, box_.site, box_.cfg.loop); e != loop::CommandError::kOk) {
    log_->warn("operator command refused: {}: {}", line, loop::command_error_name(e));
    return fmt::format("refused: {}", loop::command_error_name(e));
  }
  c.id = next_id_++;
  if (!lp_.submit(c)) return "refused: command queue full";
  // Wait for the loop to apply it (it does at its next tick).
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  while (std::chrono::steady_clock::now() < deadline) {
    if (bus_.read(&s) && s.last_command_id == c.id) {
      if (s.last_command_result == loop::CommandError::kOk) {
        log_->info("operator command accepted: {}", line);
        return "ok";
      }
      log_->warn("operator command refused: {}: {}", line, loop::command_error_name(s.last_command_result));
      return fmt::format("refused: {}", loop::command_error_name(s.last_command_result));
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return "error: the loop did not answer (is it running?)";
}

// ---------------------------------------------------------------------------------------------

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
  th_ = std::thread([this, interval, stall_s, max_consecutive_overruns] {
    std::uint64_t last_tick = 0;
    auto last_change = std::chrono::steady_clock::now();
    while (!stop_) {
      loop::Snapshot s;
      const auto now = std::chrono::steady_clock::now();
      bool keeping_time = true;
      if (bus_.read(&s)) {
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
