#include "acequia/app/application.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <thread>

#include "acequia/loop/virtual_time.hpp"
#include "acequia/runtime/control_server.hpp"
#include "acequia/runtime/log.hpp"
#include "acequia/runtime/logger.hpp"
#include "acequia/runtime/notifier.hpp"
#include "acequia/runtime/periodic.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/scada.hpp"
#include "acequia/runtime/schedule.hpp"
#include "acequia/runtime/state_keeper.hpp"

namespace acequia::app {
namespace {
std::atomic<bool> g_stop{false};
std::atomic<int> g_signal{0};
extern "C" void on_signal(int sig) {
  g_signal = sig;
  g_stop = true;
}
}  // namespace

Application::Application(runtime::Loaded& box, runtime::HalBackends backends) : box_(box), backends_(backends) {}

Application::~Application() = default;

// One controller per state directory (gates, state file and socket are this instance's alone), and
// one per operator socket: a second controller on the same path (another state directory) would take
// the socket from the one running the gates, and delete it when it stopped.
bool Application::acquire_locks() {
  std::string why;
  const auto& c = box_.cfg;
  if (!instance_lock_.acquire(c.state_dir, &why) ||
      !socket_lock_.acquire_file(c.socket_path + ".lock", "the operator socket " + c.socket_path, &why)) {
    log_->critical("refusing to start: {}", why);
    return false;
  }
  return true;
}

// The HAL, chosen once from the configuration (the loop cannot tell the kinds apart), configured and
// activated through its lifecycle. The I/O threads stop refreshing commands (and the CAN heartbeat)
// when the loop has not commanded for 5 periods: a hung loop leaves the actuators to their
// loss-of-signal stop.
bool Application::open_hal(const RunOptions& o) {
  std::string err;
  runtime::HalOptions ho;
  ho.virtual_time = o.virtual_time;
  ho.listen_only = box_.cfg.loop.monitor_only;
  ho.loop_timeout_s = std::max(0.5, 5.0 * box_.gains->sensor_period_s / box_.cfg.time_scale);
  hal_handle_ = runtime::make_hal(box_, ho, backends_, &err);
  if (!hal_handle_.hal) {
    log_->critical("{}", err);
    return false;
  }
  hal_ = std::make_unique<hal::Lifecycle>(*hal_handle_.hal);
  clock_ = std::make_unique<runtime::ScaledLoopClock>(runtime::mono_ns(), o.virtual_time ? 1.0 : box_.cfg.time_scale);
  hal_handle_.hal->set_clock(clock_.get());
  if (!hal_->configure(&err)) {
    log_->critical("HAL: {}; nothing was commanded", err);
    return false;
  }
  log_->info("hal: {}", hal_handle_.description);
  if (const auto* b = runtime::find_backend(backends_, box_.cfg.hal_kind))
    for (const auto& w : b->warnings(box_)) log_->warn("hal: {}", w);
  if (!hal_->activate(10.0, &err)) {
    log_->critical("start-up: {}; nothing was commanded", err);
    for (const auto& d : hal_handle_.hal->diagnostics()) log_->info("  {}: {}", d.device, d.detail);
    return false;
  }
  // Loop time starts with the loop, not with the buses: tick k is at k sensor periods, so the
  // control periods (and schedule times) fall where they would in a virtual-time run.
  clock_->restart(runtime::mono_ns());
  return true;
}

// Nothing moves at start-up: the controller starts from the measured levels and openings, then the
// persisted state (setpoints, modes, latched faults) before anything is published or saved.
bool Application::start_loop() {
  std::string err;
  loop_ = std::make_unique<loop::ControlLoop>();
  if (!loop_->init(box_.site, *box_.gains, *hal_handle_.hal, box_.cfg.loop, &err)) {
    log_->critical("{}", err);
    return false;
  }
  const std::int64_t now = opt_.virtual_time ? hal_handle_.stepped->time_ns() : clock_->now_ns();
  if (!loop_->start(now, &err)) {
    log_->critical("start-up: {}", err);
    return false;
  }
  loaded_seq_ = restore_state(box_, *loop_, *log_);
  bus_ = std::make_unique<runtime::SnapshotBus>();
  bus_->publish(loop_->snapshot());
  return true;
}

// The state keeper first (everything acknowledged is on disk before it is acknowledged), then SCADA
// (only when configured: the operator asked for it, so no bind, no run), the logger, the operator
// socket, the notifier and the schedule.
bool Application::start_services() {
  std::string err;
  const auto& c = box_.cfg;
  keeper_ = std::make_unique<runtime::StateKeeper>((std::filesystem::path(c.state_dir) / "state.toml").string(),
                                                   box_.config_hash, *bus_, c.state_save_period_s, log_,
                                                   loaded_seq_ + 1);
  if (!keeper_->start(&err)) {
    log_->critical("state keeper: {}", err);
    return false;
  }
  if (c.scada.enabled) {
    scada_ = std::make_unique<runtime::ScadaServer>(box_, *loop_, *bus_, log_, keeper_.get());
    if (!scada_->start(&err)) {
      log_->critical("scada: {}", err);
      return false;
    }
  }
  hal::Hal& hal = *hal_handle_.hal;
  telemetry_ = std::make_unique<runtime::TelemetryRing>();
  logger_ = std::make_unique<runtime::Logger>(box_, *loop_, *bus_, *telemetry_, log_, keeper_.get());
  logger_->watch_links([&hal] { return hal.diagnostics(); });
  logger_->start();
  server_ = std::make_unique<runtime::ControlServer>(box_, *loop_, *bus_, log_, keeper_.get());
  server_->set_status_extra([&hal, this] {
    std::vector<std::string> lines = logger_->write_error_lines();
    for (const auto& d : hal.diagnostics()) lines.push_back("field: " + d.device + ": " + d.detail);
    return lines;
  });
  if (!server_->start(&err)) log_->warn("{}: the operator socket is off", err);
  notifier_ = std::make_unique<runtime::Notifier>(*bus_);
  if (!box_.schedule.empty())
    log_->info("schedule {}: {} setpoint changes", c.schedule, box_.schedule.size());
  // Moved, not copied: the entries are held once (with mlockall, every byte allocated stays locked).
  schedule_ = std::make_unique<runtime::ScheduleRunner>(
      std::move(box_.schedule), *loop_,
      [this] {
        return 1e-9 * static_cast<double>(opt_.virtual_time ? hal_handle_.stepped->time_ns() : clock_->now_ns());
      },
      log_);
  loop_->set_phase_clock(&runtime::mono_ns);
  return true;
}

void Application::publish() {
  bus_->publish(loop_->snapshot());
  if (box_.cfg.telemetry.empty()) return;
  // Virtual time has no deadline: wait for the logger rather than drop a telemetry row. In real
  // time the push never waits; a row that does not fit is counted (and reported).
  while (opt_.virtual_time && telemetry_->free_slots() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  telemetry_->push(runtime::telemetry_row(loop_->snapshot()));
}

// Absolute CLOCK_MONOTONIC deadlines; a late tick is accounted (overruns escalate to a box fault).
const char* Application::run_real_time(long max_ticks) {
  const double period_real_s = box_.gains->sensor_period_s / box_.cfg.time_scale;
  runtime::PeriodicScheduler sched(static_cast<std::int64_t>(std::llround(period_real_s * 1e9)),
                                   static_cast<std::uint32_t>(box_.cfg.loop.supervision.max_consecutive_overruns),
                                   &runtime::mono_ns, &runtime::sleep_until_ns);
  sched.start();
  hal::Hal& hal = *hal_handle_.hal;
  for (long k = 0; !g_stop.load(std::memory_order_relaxed) && (max_ticks < 0 || k < max_ticks); ++k) {
    const std::int64_t wake = runtime::mono_ns();
    loop_->tick(clock_->now_ns());
    loop_->note_timing(sched.account(wake, runtime::mono_ns()));
    publish();
    if (const char* fatal = hal.fatal_error()) return fatal;
    if (!sched.sleep_until_next(g_stop)) break;
  }
  return nullptr;
}

// The one virtual-time loop (loop::run_virtual_time), the scenario runner's too.
const char* Application::run_virtual(long max_ticks) {
  hal::Stepped& plant = *hal_handle_.stepped;
  const long per_tick = std::lround(box_.gains->sensor_period_s / plant.step_s());
  loop::VirtualTimeHooks hooks;
  hooks.before_tick = [](long) { return !g_stop.load(std::memory_order_relaxed); };
  hooks.after_tick = [this](long) {
    publish();
    return true;
  };
  const long last = max_ticks < 0 ? -1 : max_ticks * per_tick - 1;
  return loop::run_virtual_time(*loop_, *hal_handle_.hal, plant, last, per_tick, hooks).fatal;
}

int Application::run(const RunOptions& o) {
  opt_ = o;
  log_ = runtime::make_logger(box_.cfg.log_level, runtime::running_under_journald());
  std::signal(SIGTERM, on_signal);
  std::signal(SIGINT, on_signal);
  // No signal from a client, a field device or a SCADA peer may end the process: a peer that closes
  // early makes a write fail with EPIPE (handled where it happens), never SIGPIPE.
  std::signal(SIGPIPE, SIG_IGN);
  if (!acquire_locks()) return kExitStartup;
  // Before any thread exists (the HAL's I/O threads, the logger): one malloc arena, nothing handed
  // back, so what mlockall locks later is what the process uses.
  if (!o.virtual_time && !o.no_rt && box_.cfg.lock_memory) runtime::prepare_process_memory();
  if (!open_hal(o)) return o.virtual_time && !hal_handle_.hal ? kExitConfig : kExitStartup;
  if (!start_loop() || !start_services()) return kExitStartup;
  const double period_real_s = box_.gains->sensor_period_s / box_.cfg.time_scale;
  // Every helper thread exists before the real-time set-up: threads inherit their creator's
  // scheduling policy and CPU affinity, and only the loop (this thread) is to run SCHED_FIFO.
  notifier_->start_watchdog(period_real_s, box_.cfg.loop.supervision.max_consecutive_overruns);
  schedule_->start();
  if (!o.virtual_time && !o.no_rt) {
    const auto rep = runtime::rt_setup(box_.cfg.lock_memory, box_.cfg.rt_priority, box_.cfg.cpu);
    for (const auto& w : rep.warnings) log_->warn("real time: {}", w);
    log_->info("real time: memory locked {}, SCHED_FIFO {}, affinity {}", rep.memory_locked, rep.fifo,
               rep.affinity);
  }
  log_->info("running: site {}, gains '{}', {} ({}x real time), period {} s", box_.site.site_name,
             box_.gains->design_name, o.virtual_time ? "virtual time" : "real time",
             o.virtual_time ? 0.0 : box_.cfg.time_scale, period_real_s);
  notifier_->ready(fmt::format("running site {}", box_.site.site_name));
  const long max_ticks = o.duration_s > 0.0 ? std::lround(o.duration_s / box_.gains->sensor_period_s) : -1;
  const char* fatal = o.virtual_time ? run_virtual(max_ticks) : run_real_time(max_ticks);
  return shut_down(fatal);
}

// Motors stopped, links stopped (not an outage), services stopped, the state saved once more, and
// the last line says what was saved and what could not be written.
int Application::shut_down(const char* fatal) {
  notifier_->stopping();
  schedule_->stop();
  loop_->safe_stop();
  bus_->publish(loop_->snapshot());
  logger_->stop_watching_links();
  if (fatal != nullptr) log_->critical("the simulated plant stopped: {}; every gate stopped", fatal);
  std::string err;
  if (!box_.cfg.loop.monitor_only && !hal_->deactivate(2.0, &err))
    log_->warn("hal: {}; the actuators stop on loss of signal", err);
  for (const auto& d : hal_handle_.hal->diagnostics()) log_->info("hal: {}: {}", d.device, d.detail);
  hal_->shutdown();
  server_->stop();
  if (scada_) scada_->stop();
  logger_->stop();
  keeper_->stop();
  std::string why;
  const std::string saved = keeper_->save_now(&why) ? fmt::format("state saved (save #{})", keeper_->stats().seq)
                                                    : fmt::format("state NOT saved: {}", why);
  log_timing();
  const auto werr = logger_->write_errors();
  const std::string lost = werr.telemetry_lost + werr.actions_lost > 0
                               ? fmt::format("; {} telemetry rows and {} action-log lines could not be written",
                                             werr.telemetry_lost, werr.actions_lost)
                               : std::string();
  const std::string on_signal_text = g_signal != 0 ? fmt::format(" on signal {}", g_signal.load()) : "";
  if (saved.rfind("state saved", 0) == 0 && lost.empty())
    log_->info("stopped{}: motors stopped, {}", on_signal_text, saved);
  else
    log_->warn("stopped{}: motors stopped, {}{}", on_signal_text, saved, lost);
  return fatal != nullptr ? kExitStartup : kExitOk;
}

void Application::log_timing() {
  const auto& t = loop_->snapshot().timing;
  long hwm_kb = 0;
  if (std::FILE* f = std::fopen("/proc/self/status", "r")) {
    char line[256];
    while (std::fgets(line, sizeof line, f) != nullptr)
      if (std::strncmp(line, "VmHWM:", 6) == 0) {
        hwm_kb = std::strtol(line + 6, nullptr, 10);
        break;
      }
    std::fclose(f);
  }
  log_->info(
      "timing: {} ticks, tick max {:.1f} us, wake-up latency max {:.1f} us, overruns {}, skipped {}; peak RSS {} kB",
      loop_->snapshot().tick, 1e6 * t.max_tick_s, 1e6 * t.max_wake_latency_s, t.overruns, t.skipped_periods,
      hwm_kb);
}

// Open the buses and command every actuator to halt where it stands (at the opening read; a gate
// whose opening could not be read gets the halt with no new target -- Modbus: the control word
// only; CAN: control bit 2, no target -- never an end of travel: hal::CommandBox::halt); whatever
// happens, the actuators' own loss-of-signal stop follows once this controller's heartbeat is gone.
int Application::safe_stop() {
  std::string err;
  hal_handle_ = runtime::make_hal(box_, runtime::HalOptions{}, backends_, &err);
  if (!hal_handle_.hal) {
    fmt::print(stderr, "acequia safe-stop: {}\n", err);
    return kExitStartup;
  }
  if (!hal_handle_.external_devices) {
    // With the simulated canal the plant lives inside the controller process: when that process is
    // gone there is nothing outside to stop.
    fmt::print("acequia safe-stop: hal '{}' is simulated inside the controller process; nothing outside to stop\n",
               runtime::hal_kind_name(box_.cfg.hal_kind));
    return kExitOk;
  }
  if (box_.cfg.loop.monitor_only) {
    fmt::print("acequia safe-stop: monitor-only configuration: this controller commands nothing\n");
    return kExitOk;
  }
  hal_ = std::make_unique<hal::Lifecycle>(*hal_handle_.hal);
  if (!hal_->configure(&err)) {
    fmt::print(stderr, "acequia safe-stop: {}; the actuators stop on loss of signal\n", err);
    return kExitStartup;
  }
  std::string missing, why;
  const bool all = hal_->wait_for_gates(2.0, &missing);
  const bool sent = hal_->deactivate(3.0, &why);
  hal_->shutdown();
  if (!all || !sent) {
    fmt::print(stderr,
               "acequia safe-stop: halt commanded; {}: it may not have arrived (the actuators stop on loss of "
               "signal)\n",
               !all ? "no answer from " + missing + " (a gate whose opening was never read gets no new target)"
                    : why);
    return kExitStartup;
  }
  fmt::print("acequia safe-stop: every gate commanded to halt\n");
  return kExitOk;
}

}  // namespace acequia::app
