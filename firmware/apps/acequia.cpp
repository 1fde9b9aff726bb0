// acequia: the gate-controller firmware. `acequia check` validates a configuration; `acequia run`
// runs the control loop against the configured HAL, on absolute CLOCK_MONOTONIC deadlines (or in
// virtual time against the simulated canal).
#include <fmt/format.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include "acequia/control/index.hpp"
#include "acequia/guarded_main.hpp"

#include <unistd.h>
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

#include "acequia/config/atomic_file.hpp"
#include "acequia/config/gains_file.hpp"
#include "acequia/config/toml_util.hpp"
#include "acequia/control/closed_loop.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/control_server.hpp"
#include "acequia/runtime/field_setup.hpp"
#include "acequia/runtime/hal_factory.hpp"
#include "acequia/runtime/instance_lock.hpp"
#include "acequia/runtime/log.hpp"
#include "acequia/runtime/logger.hpp"
#include "acequia/runtime/loop_clock.hpp"
#include "acequia/runtime/notifier.hpp"
#include "acequia/runtime/periodic.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/scada.hpp"
#include "acequia/runtime/schedule.hpp"
#include "acequia/runtime/state_file.hpp"
#include "acequia/runtime/state_keeper.hpp"
#include "acequia/runtime/status_text.hpp"
#include "acequia/runtime/telemetry.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

using namespace acequia;

namespace {
std::atomic<bool> g_stop{false};
std::atomic<int> g_signal{0};
extern "C" void on_signal(int sig) {
  g_signal = sig;
  g_stop = true;
}
using acequia::us;

void print_summary(const runtime::Loaded& L) {
  const auto& c = L.cfg;
  fmt::print("config {}: valid\n", c.path);
  fmt::print("  site {} ({}): {} pools, {} gates\n", L.site.site_name, c.site_path, L.site.n_pools,
             L.site.n_gates);
  fmt::print("  gains {}: design '{}', {}, Ts = {} s, sensor period {} s, {} rows\n", c.gains_path,
             L.gains->design_name, L.gains->model_hash.substr(0, 19), L.gains->ts_s, L.gains->sensor_period_s,
             L.gains->n_rows);
  // The loader refused the gains unless every law stabilises the site's nominal model; the figures.
  control::ClosedLoopRadii cl;
  std::string why;
  if (control::closed_loop_radii(L.site, *L.gains, &cl, &why))
    fmt::print(
        "  nominal closed-loop spectral radius on the site's model (per control period, < 1: stable): GPC "
        "{:.6f}, GPC+GPI {:.6f} (observers {:.6f}), PI {:.6f}\n",
        cl.gpc, cl.gpc_gpi, cl.observers, cl.pi);
  std::string ref;
  for (int p = 0; p < L.site.n_pools; ++p)
    if (L.gains->reference_tau_s[us(p)] > 0.0)
      ref += fmt::format("{}pool {} {} s", ref.empty() ? "" : ", ", p + 1, L.gains->reference_tau_s[us(p)]);
  if (!ref.empty()) fmt::print("  GPC reference trajectory (a new setpoint approached along it): {}\n", ref);
  std::string dist;
  for (int p = 0; p < L.site.n_pools; ++p)
    if (L.gains->disturbance_tau_s[us(p)] > 0.0)
      dist += fmt::format("{}pool {} {} s (T filter {} s)", dist.empty() ? "" : ", ", p + 1,
                          L.gains->disturbance_tau_s[us(p)], L.gains->disturbance_filter_tau_s[us(p)]);
  if (!dist.empty())
    fmt::print("  plain GPC disturbance model (the residual's change continued, decaying): {}\n", dist);
  fmt::print("  hal {} (time scale {}){}{}\n", runtime::hal_kind_name(c.hal_kind), c.time_scale,
             c.loop.monitor_only ? ", MONITOR ONLY" : "",
             c.sim_scenario.empty() ? "" : fmt::format(", scenario {}", c.sim_scenario));
  if (const auto* b = runtime::hal_backend(c.hal_kind)) {
    for (const auto& l : b->describe(L)) fmt::print("  {}\n", l);
    for (const auto& w : b->warnings(L)) fmt::print("  WARNING: {}\n", w);
  }
  fmt::print("  loop: AUTO runs {}, initial mode {}, {} overruns in a row raise a fault\n",
             control::law_name(c.loop.auto_law), loop::mode_name(c.loop.initial_mode),
             c.loop.supervision.max_consecutive_overruns);
  for (int g = 0; g < L.site.n_gates; ++g) {
    const auto& gs = c.loop.supervision.gates[us(g)];
    fmt::print("  gate {} fault action: {}\n", g + 1,
               gs.action == loop::FaultAction::kHoldStop
                   ? std::string("hold position, stop motor")
                   : fmt::format("go to {:.3f} m at the rate limit", gs.preset_opening_m));
  }
  fmt::print("  real time: priority {}, memory lock {}, cpu {}\n", c.rt_priority,
             c.lock_memory ? "on" : "off", c.cpu);
  fmt::print("  state {}, logs {}, socket {}\n", c.state_dir, c.log_dir, c.socket_path);
  const auto& sc = c.scada;
  std::string allow;
  for (const auto& a : sc.allowlist) allow += (allow.empty() ? "" : ", ") + a;
  if (!sc.enabled)
    fmt::print("  scada: off\n");
  else
    fmt::print("  scada: Modbus TCP on {}:{}{} unit {}, up to {} clients, writes {}\n", sc.bind, sc.port,
               sc.bind == "0.0.0.0" ? " (EVERY interface)" : "", sc.unit_id, sc.max_clients,
               !sc.writes_enabled ? std::string("refused (writes_enabled = false)")
               : allow.empty()    ? std::string("refused (empty allowlist)")
                                  : "allowed to " + allow);
}
// Persisted state: used if whole and written for this configuration, whatever its age (a latched
// fault never expires, and the wall clock is never trusted to judge an age); the disturbance
// estimates only if the state is recent on this boot's own clock. The measurements already won
// (levels and openings come from the devices, never from the file). Applied before the first
// snapshot is published, so nothing ever shows (or saves) the defaults in between. Returns the
// loaded save's number (0: none).
std::uint64_t restore_state(const runtime::Loaded& L, loop::ControlLoop& lp, spdlog::logger& log) {
  runtime::PersistedState st;
  std::string why;
  const std::string sp = (std::filesystem::path(L.cfg.state_dir) / "state.toml").string();
  const auto r = runtime::read_state(sp, L.config_hash, &st, &why);
  if (r == runtime::StateLoad::kOk && (st.n_pools != L.site.n_pools || st.n_gates != L.site.n_gates)) {
    why = "written for another number of pools or gates";
  } else if (r == runtime::StateLoad::kOk) {
    const runtime::StateAge age = runtime::judge_age(st, runtime::stamp_now(0), L.cfg.state_max_age_s);
    std::string faults;
    for (int p = 0; p < st.n_pools; ++p)
      if (st.level_faults[us(p)] != 0)
        faults += fmt::format("{}pool {} {}", faults.empty() ? "" : ", ", p + 1,
                              runtime::level_faults_text(st.level_faults[us(p)]));
    for (int g = 0; g < st.n_gates; ++g)
      if (st.gate_faults[us(g)] != 0)
        faults += fmt::format("{}gate {} {}", faults.empty() ? "" : ", ", g + 1,
                              runtime::gate_faults_text(st.gate_faults[us(g)]));
    if (st.box_faults != 0) faults += fmt::format("{}box", faults.empty() ? "" : ", ");
    log.info("state {}: restored ({}; {}): setpoints, modes{}; latched faults: {}", sp, why, age.note,
             age.recent ? ", disturbance estimates" : "", faults.empty() ? "none" : faults);
    if (!age.recent)
      log.info(
          "state {}: the disturbance estimates are not used (the state is not known to be recent on this "
          "boot's clock); the observers start from zero",
          sp);
    for (int p = 0; p < st.n_pools; ++p) {
      loop::Command c;
      c.kind = loop::CommandKind::kSetpoint;
      c.index = static_cast<std::int16_t>(p);
      c.value = st.setpoint_m[us(p)];
      if (lp.apply_now(c) != loop::CommandError::kOk)
        log.warn("state {}: pool {} setpoint {} m not restored (outside what this site allows)", sp, p + 1,
                 c.value);
      if (st.ramp_m_s[us(p)] > 0.0 && st.target_m[us(p)] != st.setpoint_m[us(p)]) {
        c.value = st.target_m[us(p)];
        c.ramp_m_s = st.ramp_m_s[us(p)];
        (void)lp.apply_now(c);  // the ramp in progress goes on from where it was
      }
    }
    if (st.box_mode != L.cfg.loop.initial_mode) {
      loop::Command c;
      c.kind = loop::CommandKind::kBoxMode;
      c.mode = st.box_mode;
      (void)lp.apply_now(c);
    }
    for (int g = 0; g < st.n_gates; ++g) {
      loop::Command c;
      c.kind = st.gate_mode[us(g)] == loop::Mode::kManual ? loop::CommandKind::kManualOpening
                                                          : loop::CommandKind::kMode;
      c.index = static_cast<std::int16_t>(g);
      c.mode = st.gate_mode[us(g)];
      c.value = st.manual_m[us(g)];
      if (lp.apply_now(c) != loop::CommandError::kOk)
        log.warn("state {}: gate {} manual opening {} m not restored (outside the travel)", sp, g + 1,
                 c.value);
    }
    std::uint32_t la = 0, ga = 0;
    for (int p = 0; p < st.n_pools; ++p)
      if (st.level_acked[us(p)]) la |= 1U << p;
    for (int g = 0; g < st.n_gates; ++g)
      if (st.gate_acked[us(g)]) ga |= 1U << g;
    lp.restore_faults(st.level_faults.data(), st.gate_faults.data(), st.box_faults, la, ga);
    if (age.recent) lp.restore_disturbance(st.disturbance_rate_m_s.data());
    return st.seq;
  }
  if (r == runtime::StateLoad::kMissing) {
    log.info("state {}: none yet; starting from the configuration", sp);
    return 0;
  }
  // Unusable: kept aside for whoever wants to know why (the next save replaces state.toml).
  std::error_code ec;
  std::filesystem::copy_file(sp, sp + ".unused", std::filesystem::copy_options::overwrite_existing, ec);
  log.warn("state {}: not used ({}: {}); starting from the configuration (the file is kept as {}.unused)", sp,
           runtime::state_load_name(r), why, sp);
  return 0;
}

// A directory the controller must write (logs, state): it exists and takes a new file, or it can
// be created. Checked by `check` and before `run` starts anything. Empty: fine; else why not.
std::string unwritable_dir(const std::string& dir) {
  std::filesystem::path p(dir);
  std::error_code ec;
  while (!p.empty() && !std::filesystem::exists(p, ec)) p = p.parent_path();
  if (p.empty()) p = ".";
  if (!std::filesystem::is_directory(p, ec)) return fmt::format("{} is not a directory", p.string());
  std::string tmpl = (p / ".acequia-write-test-XXXXXX").string();
  const int fd = ::mkstemp(tmpl.data());
  if (fd < 0) return fmt::format("cannot create a file in {}: {}", p.string(), std::strerror(errno));
  ::close(fd);
  ::unlink(tmpl.c_str());
  return {};
}
}  // namespace

static int app_main(int argc, char** argv) {
  CLI::App app{
      "acequia: real-time controller for irrigation-canal gates (GPC + GPI observers).\n\n"
      "  acequia check --config /etc/acequia/acequia.toml     validate everything, print a summary, run "
      "nothing\n"
      "  acequia run   --config /etc/acequia/acequia.toml     run the control loop\n"
      "  acequia run   --config ... --monitor-only             read everything, command nothing "
      "(commissioning)\n"
      "  acequia safe-stop --config ...                      stop the gates from outside (after a crash)\n\n"
      "Exit status: 0 stopped cleanly (SIGTERM/SIGINT or --duration), 2 invalid configuration (nothing was\n"
      "commanded), 3 start-up failed (HAL or sensors), 1 other error."};
  app.set_version_flag("--version", std::string("acequia ") + ACEQUIA_VERSION_STRING);
  app.require_subcommand(1);
  std::string cfg_path;
  auto* check =
      app.add_subcommand("check", "validate the configuration, the site and the gains; print a summary");
  check->add_option("--config", cfg_path, "box configuration (TOML)")->required();
  auto* safe = app.add_subcommand(
      "safe-stop", "command every gate to stop from outside a dead controller (systemd ExecStopPost)");
  safe->add_option("--config", cfg_path, "box configuration (TOML)")->required();
  auto* canet =
      app.add_subcommand("can-network", "print the systemd-networkd .network file for the CAN interface");
  canet->add_option("--config", cfg_path, "box configuration (TOML)")->required();
  std::string new_gains;
  auto* inst = app.add_subcommand("install-gains",
                                  "validate a new gains file against the site, then replace the active one");
  inst->add_option("--config", cfg_path, "box configuration (TOML)")->required();
  inst->add_option("gains", new_gains, "the new gains file")->required();
  auto* run = app.add_subcommand("run", "run the control loop");
  run->add_option("--config", cfg_path, "box configuration (TOML)")->required();
  bool virtual_time = false, no_rt = false;
  double duration = 0.0, scale = 0.0;
  run->add_flag("--virtual", virtual_time,
                "virtual time: run as fast as possible against the simulated canal");
  run->add_option("--duration", duration, "stop after this many seconds of plant time (0: until SIGTERM)");
  run->add_option("--time-scale", scale,
                  "override hal.time_scale: k x real time (the simulated canal, or a simulated rig)");
  run->add_flag("--no-rt", no_rt, "skip mlockall and SCHED_FIFO (development)");
  bool monitor = false;
  run->add_flag("--monitor-only", monitor,
                "read and supervise everything, command nothing, show what would be commanded");
  auto* ref =
      app.add_subcommand("config-reference",
                         "print the configuration reference (every key, type, default, range, unit) as "
                         "Markdown: docs/CONFIG.md");
  CLI11_PARSE(app, argc, argv);
  if (ref->parsed()) {
    fmt::print("{}", runtime::config_reference_markdown());
    return 0;
  }

  runtime::Loaded L;
  try {
    L = runtime::load_box(cfg_path);
  } catch (const config::ConfigError& e) {
    fmt::print(stderr, "acequia: {}\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    fmt::print(stderr, "acequia: {}: {}\n", cfg_path, e.what());
    return 2;
  }
  if (check->parsed() || run->parsed()) {
    // What run must write, it can: a check that passes means run can keep its logs and state.
    for (const auto& [key, dir] :
         {std::pair<const char*, const std::string&>{"logging.directory", L.cfg.log_dir},
          {"state.directory", L.cfg.state_dir}}) {
      const std::string why = unwritable_dir(dir);
      if (!why.empty()) {
        fmt::print(stderr, "acequia: {}: {} = {}: {}\n", L.cfg.path, key, dir, why);
        return 2;
      }
    }
  }
  if (check->parsed()) {
    print_summary(L);
    return 0;
  }
  if (canet->parsed()) {
    fmt::print(
        "# Generated by: acequia can-network --config {}\n"
        "# Install as /etc/systemd/network/80-acequia-can.network (systemd-networkd brings the bus up).\n"
        "[Match]\nName={}\n\n[CAN]\nBitRate={}\nRestartSec={}ms\n",
        L.cfg.path, L.cfg.can_interface, L.cfg.can_bitrate, L.cfg.can_restart_ms);
    return 0;
  }
  if (inst->parsed()) {
    // Validate the new file exactly as start-up would, then replace atomically (old kept as .bak).
    try {
      const auto g = config::load_gains(new_gains, L.site, L.cfg.control_period_s);
      if (std::abs(g->sensor_period_s - L.cfg.sensor_period_s) > 1e-12)
        throw config::ConfigError(
            fmt::format("{}: dimensions.sensor_period_s is {} s, the configuration runs {} s", new_gains,
                        g->sensor_period_s, L.cfg.sensor_period_s));
      const std::string text = config::read_file(new_gains);
      // The previous gains first (whole, synced), then the new ones over the active file.
      config::write_file_atomic_or_throw(L.cfg.gains_path + ".bak", config::read_file(L.cfg.gains_path),
                                         0644);
      config::write_file_atomic_or_throw(L.cfg.gains_path, text, 0644);
      fmt::print(
          "installed {} as {} (design '{}'; the previous gains are in {}.bak); restart acequia to use them\n",
          new_gains, L.cfg.gains_path, g->design_name, L.cfg.gains_path);
      return 0;
    } catch (const config::ConfigError& e) {
      fmt::print(stderr, "acequia install-gains: refused, the active gains are unchanged: {}\n", e.what());
      return 2;
    }
  }
  if (safe->parsed()) {
    // Open the buses and command every actuator to halt where it stands (at the opening read; a
    // gate whose opening could not be read gets the halt with no new target -- Modbus: the control
    // word only; CAN: control bit 2, no target -- never an end of travel: hal::CommandBox::halt);
    // whatever happens, the actuators' own loss-of-signal stop follows once this controller's
    // heartbeat is gone.
    std::string err;
    runtime::HalHandle h = runtime::make_hal(L, runtime::HalOptions{}, &err);
    if (!h.hal) {
      fmt::print(stderr, "acequia safe-stop: {}\n", err);
      return 3;
    }
    if (!h.external_devices) {
      // With the simulated canal the plant lives inside the controller process: when that process
      // is gone there is nothing outside to stop.
      fmt::print(
          "acequia safe-stop: hal '{}' is simulated inside the controller process; nothing outside to stop\n",
          runtime::hal_kind_name(L.cfg.hal_kind));
      return 0;
    }
    if (L.cfg.loop.monitor_only) {
      fmt::print("acequia safe-stop: monitor-only configuration: this controller commands nothing\n");
      return 0;
    }
    if (!h.hal->on_configure(&err)) {
      fmt::print(stderr, "acequia safe-stop: {}; the actuators stop on loss of signal\n", err);
      return 3;
    }
    std::string missing, why;
    const bool all = h.hal->wait_for_gates(2.0, &missing);
    const bool sent = h.hal->on_deactivate(3.0, &why);
    h.hal->on_shutdown();
    if (!all || !sent) {
      fmt::print(
          stderr,
          "acequia safe-stop: halt commanded; {}: it may not have arrived (the actuators stop on loss of "
          "signal)\n",
          !all ? "no answer from " + missing + " (a gate whose opening was never read gets no new target)"
               : why);
      return 3;
    }
    fmt::print("acequia safe-stop: every gate commanded to halt\n");
    return 0;
  }
  if (scale > 0.0) L.cfg.time_scale = scale;
  if (monitor) L.cfg.loop.monitor_only = true;
  auto log = runtime::make_logger(L.cfg.log_level, runtime::running_under_journald());
  std::signal(SIGTERM, on_signal);
  std::signal(SIGINT, on_signal);
  // No signal from a client, a field device or a SCADA peer may end the process: a peer that
  // closes early makes a write fail with EPIPE (handled where it happens), never SIGPIPE.
  std::signal(SIGPIPE, SIG_IGN);
  // One controller per state directory (gates, state file and socket are this instance's alone).
  // And one per operator socket: a second controller on the same path (another state directory)
  // would take the socket from the one running the gates, and delete it when it stopped.
  runtime::InstanceLock instance, socket_lock;
  {
    std::string why;
    if (!instance.acquire(L.cfg.state_dir, &why) ||
        !socket_lock.acquire_file(L.cfg.socket_path + ".lock", "the operator socket " + L.cfg.socket_path,
                                  &why)) {
      log->critical("refusing to start: {}", why);
      return 3;
    }
  }

  // Before any thread exists (the HAL's I/O threads, the logger): one malloc arena, nothing handed
  // back, so what mlockall locks later is what the process uses.
  if (!virtual_time && !no_rt && L.cfg.lock_memory) runtime::prepare_process_memory();

  // The HAL, chosen once from the configuration (the loop cannot tell the kinds apart). The I/O
  // threads stop refreshing commands (and the CAN heartbeat) when the loop has not commanded for 5
  // periods: a hung loop leaves the actuators to their loss-of-signal stop.
  std::string err;
  runtime::HalOptions ho;
  ho.virtual_time = virtual_time;
  ho.listen_only = L.cfg.loop.monitor_only;
  ho.loop_timeout_s = std::max(0.5, 5.0 * L.gains->sensor_period_s / L.cfg.time_scale);
  runtime::HalHandle hh = runtime::make_hal(L, ho, &err);
  if (!hh.hal) {
    log->critical("{}", err);
    return virtual_time ? 2 : 3;
  }
  hal::Hal& hal = *hh.hal;
  runtime::ScaledLoopClock clock(runtime::mono_ns(), virtual_time ? 1.0 : L.cfg.time_scale);
  hal.set_clock(&clock);
  if (!hal.on_configure(&err)) {
    log->critical("HAL: {}; nothing was commanded", err);
    return 3;
  }
  log->info("hal: {}", hh.description);
  if (const auto* b = runtime::hal_backend(L.cfg.hal_kind))
    for (const auto& w : b->warnings(L)) log->warn("hal: {}", w);
  if (!hal.on_activate(10.0, &err)) {
    log->critical("start-up: {}; nothing was commanded", err);
    for (const auto& d : hal.diagnostics()) log->info("  {}: {}", d.device, d.detail);
    hal.on_shutdown();
    return 3;
  }
  // Loop time starts with the loop, not with the buses: tick k is at k sensor periods, so the
  // control periods (and schedule times) fall where they would in a virtual-time run.
  clock.restart(runtime::mono_ns());
  auto loop_now = [&]() -> std::int64_t { return virtual_time ? hh.stepped->time_ns() : clock.now_ns(); };

  auto lp = std::make_unique<loop::ControlLoop>();
  if (!lp->init(L.site, *L.gains, hal, L.cfg.loop, &err)) {
    log->critical("{}", err);
    return 3;
  }
  // Nothing moves at start-up: the controller starts from the measured levels and openings.
  if (!lp->start(loop_now(), &err)) {
    log->critical("start-up: {}", err);
    return 3;
  }
  const std::uint64_t loaded_seq = restore_state(L, *lp, *log);

  runtime::SnapshotBus bus;
  bus.publish(lp->snapshot());
  // The state keeper: everything acknowledged is on disk before it is acknowledged.
  runtime::StateKeeper keeper((std::filesystem::path(L.cfg.state_dir) / "state.toml").string(), L.config_hash,
                              bus, L.cfg.state_save_period_s, log, loaded_seq + 1);
  if (!keeper.start(&err)) {
    log->critical("state keeper: {}", err);
    return 3;
  }
  // SCADA (Modbus TCP), only when configured; the operator asked for it, so no bind: no run (exit 3,
  // before the loop or the logger ran: nothing commanded, the persisted state untouched).
  std::unique_ptr<runtime::ScadaServer> scada;
  if (L.cfg.scada.enabled) {
    scada = std::make_unique<runtime::ScadaServer>(L, *lp, bus, log, &keeper);
    if (!scada->start(&err)) {
      log->critical("scada: {}", err);
      return 3;
    }
  }
  auto telemetry = std::make_unique<runtime::TelemetryRing>();
  runtime::Logger logger(L, *lp, bus, *telemetry, log, &keeper);
  logger.watch_links([&hal] { return hal.diagnostics(); });
  logger.start();
  runtime::ControlServer server(L, *lp, bus, log, &keeper);
  server.set_status_extra([&hal, &logger] {
    std::vector<std::string> lines = logger.write_error_lines();
    for (const auto& d : hal.diagnostics()) lines.push_back("field: " + d.device + ": " + d.detail);
    return lines;
  });
  if (!server.start(&err)) log->warn("{}: the operator socket is off", err);
  runtime::Notifier notifier(bus);
  if (!L.schedule.empty()) log->info("schedule {}: {} setpoint changes", L.cfg.schedule, L.schedule.size());
  // Moved, not copied: the entries are held once (with mlockall, every byte allocated stays locked).
  runtime::ScheduleRunner schedule(
      std::move(L.schedule), *lp, [&] { return 1e-9 * static_cast<double>(loop_now()); }, log);
  lp->set_phase_clock(&runtime::mono_ns);

  const double period_real_s = L.gains->sensor_period_s / L.cfg.time_scale;
  // Every helper thread exists before the real-time set-up: threads inherit their creator's
  // scheduling policy and CPU affinity, and only the loop (this thread) is to run SCHED_FIFO.
  notifier.start_watchdog(period_real_s, L.cfg.loop.supervision.max_consecutive_overruns);
  schedule.start();
  if (!virtual_time && !no_rt) {
    const auto rep = runtime::rt_setup(L.cfg.lock_memory, L.cfg.rt_priority, L.cfg.cpu);
    for (const auto& w : rep.warnings) log->warn("real time: {}", w);
    log->info("real time: memory locked {}, SCHED_FIFO {}, affinity {}", rep.memory_locked, rep.fifo,
              rep.affinity);
  }
  log->info("running: site {}, gains '{}', {} ({}x real time), period {} s", L.site.site_name,
            L.gains->design_name, virtual_time ? "virtual time" : "real time",
            virtual_time ? 0.0 : L.cfg.time_scale, period_real_s);
  notifier.ready(fmt::format("running site {}", L.site.site_name));

  // ---- the loop ----
  const long max_ticks = duration > 0.0 ? std::lround(duration / L.gains->sensor_period_s) : -1;
  const char* fatal = nullptr;
  auto publish = [&] {
    bus.publish(lp->snapshot());
    if (L.cfg.telemetry.empty()) return;
    // Virtual time has no deadline: wait for the logger rather than drop a telemetry row. In real
    // time the push never waits; a row that does not fit is counted (and reported).
    while (virtual_time && telemetry->free_slots() == 0)
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    telemetry->push(runtime::telemetry_row(lp->snapshot()));
  };
  if (virtual_time) {
    const long fine_per_tick = std::lround(L.gains->sensor_period_s / hh.stepped->step_s());
    for (long k = 0; !g_stop.load(std::memory_order_relaxed) && (max_ticks < 0 || k < max_ticks); ++k) {
      lp->tick(hh.stepped->time_ns());
      publish();
      if ((fatal = hal.fatal_error()) != nullptr) break;
      for (long i = 0; i < fine_per_tick; ++i) hh.stepped->advance();
    }
  } else {
    runtime::PeriodicScheduler sched(
        static_cast<std::int64_t>(std::llround(period_real_s * 1e9)),
        static_cast<std::uint32_t>(L.cfg.loop.supervision.max_consecutive_overruns), &runtime::mono_ns,
        &runtime::sleep_until_ns);
    sched.start();
    for (long k = 0; !g_stop.load(std::memory_order_relaxed) && (max_ticks < 0 || k < max_ticks); ++k) {
      const std::int64_t wake = runtime::mono_ns();
      lp->tick(loop_now());
      lp->note_timing(sched.account(wake, runtime::mono_ns()));
      publish();
      if ((fatal = hal.fatal_error()) != nullptr) break;
      if (!sched.sleep_until_next(g_stop)) break;
    }
  }
  // ---- shutdown: stop motors, persist, tell systemd ----
  notifier.stopping();
  schedule.stop();
  lp->safe_stop();
  bus.publish(lp->snapshot());
  // The links are stopped on purpose from here on: that is not an outage to report.
  logger.stop_watching_links();
  if (fatal != nullptr) log->critical("the simulated plant stopped: {}; every gate stopped", fatal);
  if (!L.cfg.loop.monitor_only && !hal.on_deactivate(2.0, &err))
    log->warn("hal: {}; the actuators stop on loss of signal", err);
  for (const auto& d : hal.diagnostics()) log->info("hal: {}: {}", d.device, d.detail);
  hal.on_shutdown();
  server.stop();
  if (scada) scada->stop();
  logger.stop();
  keeper.stop();
  std::string saved;
  {
    std::string why;
    saved = keeper.save_now(&why) ? fmt::format("state saved (save #{})", keeper.stats().seq)
                                  : fmt::format("state NOT saved: {}", why);
  }
  {
    const auto& t = lp->snapshot().timing;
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
    log->info(
        "timing: {} ticks, tick max {:.1f} us, wake-up latency max {:.1f} us, overruns {}, skipped {}; peak "
        "RSS {} kB",
        lp->snapshot().tick, 1e6 * t.max_tick_s, 1e6 * t.max_wake_latency_s, t.overruns, t.skipped_periods,
        hwm_kb);
  }
  const auto werr = logger.write_errors();
  const std::string lost =
      werr.telemetry_lost + werr.actions_lost > 0
          ? fmt::format("; {} telemetry rows and {} action-log lines could not be written",
                        werr.telemetry_lost, werr.actions_lost)
          : std::string();
  if (saved.rfind("state saved", 0) == 0 && lost.empty())
    log->info("stopped{}: motors stopped, {}",
              g_signal != 0 ? fmt::format(" on signal {}", g_signal.load()) : "", saved);
  else
    log->warn("stopped{}: motors stopped, {}{}",
              g_signal != 0 ? fmt::format(" on signal {}", g_signal.load()) : "", saved, lost);
  return fatal != nullptr ? 3 : 0;
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequia", [&] { return app_main(argc, argv); });
}
