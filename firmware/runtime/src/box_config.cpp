#include "acequia/runtime/box_config.hpp"

#include <arpa/inet.h>
#include <fmt/format.h>

#include <cmath>

#include "acequia/config/gains_file.hpp"
#include "acequia/config/toml_util.hpp"

namespace acequia::runtime {
namespace {
using config::ConfigError;
using config::TomlReader;
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
const toml::table& opt(const TomlReader& r, const toml::table& t, const char* key) {
  static const toml::table kEmpty;
  const toml::table* p = r.opt_table(t, key, "");
  return p != nullptr ? *p : kEmpty;
}
// [scada]: the Modbus TCP server for SCADA (docs/SCADA.md).
void load_scada(const TomlReader& r, const toml::table& t, const control::PlantModel& site, ScadaConfig* s) {
  r.allowed(
      t,
      {"enabled", "bind", "port", "unit_id", "writes_enabled", "allowlist", "max_clients", "idle_timeout_s"},
      "scada");
  s->enabled = r.boolean_or(t, "enabled", "scada", false);
  s->bind = r.string_or(t, "bind", "scada", "127.0.0.1");
  in_addr a{};
  if (::inet_pton(AF_INET, s->bind.c_str(), &a) != 1)
    r.fail("scada.bind", fmt::format("must be an IPv4 address literal (e.g. 127.0.0.1), got '{}'", s->bind));
  const long port = r.integer_or(t, "port", "scada", 502);
  if (port < 1 || port > 65535) r.fail("scada.port", fmt::format("must be in 1..65535, got {}", port));
  s->port = static_cast<int>(port);
  const long unit = r.integer_or(t, "unit_id", "scada", 1);
  if (unit < 1 || unit > 247) r.fail("scada.unit_id", fmt::format("must be in 1..247, got {}", unit));
  s->unit_id = static_cast<int>(unit);
  s->writes_enabled = r.boolean_or(t, "writes_enabled", "scada", false);
  if (const toml::array* al = r.opt_array(t, "allowlist", "scada")) {
    for (std::size_t i = 0; i < al->size(); ++i) {
      const std::string w = fmt::format("scada.allowlist[{}]", i);
      const auto* v = al->get(i)->as_string();
      if (v == nullptr) r.fail(w, "must be a string");
      ScadaItem item;
      std::string why;
      if (!parse_scada_item(v->get(), site.n_pools, site.n_gates, &item, &why)) r.fail(w, why);
      s->allowlist.push_back(v->get());
    }
  }
  const long mc = r.integer_or(t, "max_clients", "scada", 4);
  if (mc < 1 || mc > 32) r.fail("scada.max_clients", fmt::format("must be in 1..32, got {}", mc));
  s->max_clients = static_cast<int>(mc);
  s->idle_timeout_s = r.number_or(t, "idle_timeout_s", "scada", 60.0);
  if (!(s->idle_timeout_s >= 1.0 && s->idle_timeout_s <= 86400.0))
    r.fail("scada.idle_timeout_s", fmt::format("must be in [1, 86400] s, got {}", s->idle_timeout_s));
}
}  // namespace

Loaded load_box(const std::string& path) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root,
            {"site", "hal", "loop", "realtime", "supervision", "gates", "logging", "state", "control", "can",
             "scada"},
            "");
  Loaded L;
  BoxConfig& c = L.cfg;
  c.path = path;
  const std::string base = config::dir_of(path);
  const toml::table& site = r.table(root, "site", "");
  r.allowed(site, {"file", "gains"}, "site");
  c.site_path = config::resolve(base, r.string(site, "file", "site"));
  c.gains_path = config::resolve(base, r.string(site, "gains", "site"));

  const toml::table& hal = opt(r, root, "hal");
  r.allowed(hal, {"kind", "scenario", "time_scale", "monitor_only", "sensors", "gates"}, "hal");
  c.loop.monitor_only = r.boolean_or(hal, "monitor_only", "hal", false);
  c.hal_kind = r.string_or(hal, "kind", "hal", "sim");
  if (c.hal_kind != "sim" && c.hal_kind != "field")
    r.fail(
        "hal.kind",
        fmt::format("must be sim (the simulated canal) or field (Modbus/CAN devices), got '{}'", c.hal_kind));
  if (c.hal_kind == "sim" && (hal.contains("sensors") || hal.contains("gates")))
    r.fail("hal.sensors", "belongs to kind = \"field\" (this configuration runs the simulated canal)");
  const std::string sc = r.string_or(hal, "scenario", "hal", "");
  if (!sc.empty()) c.sim_scenario = config::resolve(base, sc);
  c.time_scale = r.number_or(hal, "time_scale", "hal", 1.0);
  if (!(c.time_scale >= 0.01 && c.time_scale <= 1000.0))
    r.fail("hal.time_scale", fmt::format("must be in [0.01, 1000], got {}", c.time_scale));

  const toml::table& lp = opt(r, root, "loop");
  r.allowed(lp,
            {"sensor_period_s", "control_period_s", "auto_law", "initial_mode", "max_consecutive_overruns",
             "default_ramp_m_s", "max_ramp_m_s", "schedule"},
            "loop");
  c.sensor_period_s = r.number_or(lp, "sensor_period_s", "loop", 1.0);
  c.control_period_s = r.number_or(lp, "control_period_s", "loop", 10.0);
  if (!(c.sensor_period_s >= 0.01 && c.sensor_period_s <= 60.0))
    r.fail("loop.sensor_period_s", fmt::format("must be in [0.01, 60] s, got {}", c.sensor_period_s));
  const std::string law = r.string_or(lp, "auto_law", "loop", "gpc-gpi");
  if (!control::parse_law(law, &c.loop.auto_law) || c.loop.auto_law == control::Law::kPi ||
      c.loop.auto_law == control::Law::kHold)
    r.fail("loop.auto_law", fmt::format("must be gpc-gpi or gpc, got '{}'", law));
  const std::string mode = r.string_or(lp, "initial_mode", "loop", "auto");
  bool mode_ok = false;
  for (auto m : {loop::Mode::kAuto, loop::Mode::kPi, loop::Mode::kManual, loop::Mode::kHold})
    if (mode == loop::mode_name(m)) {
      c.loop.initial_mode = m;
      mode_ok = true;
    }
  if (!mode_ok) r.fail("loop.initial_mode", fmt::format("must be auto, pi, manual or hold, got '{}'", mode));
  const long n_over = r.integer_or(lp, "max_consecutive_overruns", "loop", 3);
  if (n_over < 1 || n_over > 1000)
    r.fail("loop.max_consecutive_overruns", fmt::format("must be in 1..1000, got {}", n_over));
  c.loop.supervision.max_consecutive_overruns = static_cast<int>(n_over);
  c.loop.default_ramp_m_s = r.number_or(lp, "default_ramp_m_s", "loop", 0.0);
  c.loop.max_ramp_m_s = r.number_or(lp, "max_ramp_m_s", "loop", 0.01);
  if (c.loop.max_ramp_m_s <= 0.0 || c.loop.max_ramp_m_s > 1.0)
    r.fail("loop.max_ramp_m_s", fmt::format("must be in (0, 1] m/s, got {}", c.loop.max_ramp_m_s));
  if (c.loop.default_ramp_m_s < 0.0 || c.loop.default_ramp_m_s > c.loop.max_ramp_m_s)
    r.fail("loop.default_ramp_m_s", fmt::format("must be in [0, max_ramp_m_s = {}], got {}",
                                                c.loop.max_ramp_m_s, c.loop.default_ramp_m_s));

  const std::string sched = r.string_or(lp, "schedule", "loop", "");
  if (!sched.empty()) c.schedule = config::resolve(base, sched);

  const toml::table& rt = opt(r, root, "realtime");
  r.allowed(rt, {"lock_memory", "priority", "cpu"}, "realtime");
  c.lock_memory = r.boolean_or(rt, "lock_memory", "realtime", true);
  c.rt_priority = static_cast<int>(r.integer_or(rt, "priority", "realtime", 80));
  if (c.rt_priority < 0 || c.rt_priority > 99)
    r.fail("realtime.priority", fmt::format("must be in 0..99, got {}", c.rt_priority));
  c.cpu = static_cast<int>(r.integer_or(rt, "cpu", "realtime", -1));
  if (c.cpu < -1 || c.cpu > 1023)
    r.fail("realtime.cpu", fmt::format("must be -1 (any) or a CPU number, got {}", c.cpu));

  // The site and gains: parsed here so a mismatch is refused before anything runs.
  L.site = config::load_site(c.site_path);
  L.gains = config::load_gains(c.gains_path, L.site, c.control_period_s);
  if (std::abs(L.gains->sensor_period_s - c.sensor_period_s) > 1e-12)
    r.fail("loop.sensor_period_s", fmt::format("is {} s, the gains file {} was designed for {} s",
                                               c.sensor_period_s, c.gains_path, L.gains->sensor_period_s));
  if (!c.schedule.empty()) L.schedule = load_schedule(c.schedule, L.site, c.loop.max_ramp_m_s);
  if (!c.sim_scenario.empty()) {
    L.scenario = std::make_unique<sim::Scenario>(sim::load_scenario(c.sim_scenario));
    sim::check_scenario(*L.scenario, L.site);
  }

  const toml::table& sv = opt(r, root, "supervision");
  r.allowed(sv,
            {"level_max_rate_m_s", "level_noise_m", "level_bad_after_s", "level_stale_s", "level_stuck_s",
             "stuck_gate_travel_m", "gate_stall_s", "gate_stall_tol_m", "gate_uncommanded_m",
             "gate_overspeed_factor", "gate_overspeed_window_s"},
            "supervision");
  auto pos = [&](const char* key, double def) {
    const double v = r.number_or(sv, key, "supervision", def);
    if (!(v > 0.0)) r.fail(std::string("supervision.") + key, fmt::format("must be > 0, got {}", v));
    return v;
  };
  loop::LevelSupervision ls;
  ls.max_rate_m_s = pos("level_max_rate_m_s", ls.max_rate_m_s);
  ls.noise_m = pos("level_noise_m", ls.noise_m);
  ls.bad_after_s = pos("level_bad_after_s", ls.bad_after_s);
  ls.stale_s = pos("level_stale_s", ls.stale_s);
  ls.stuck_s = pos("level_stuck_s", ls.stuck_s);
  ls.stuck_gate_travel_m = pos("stuck_gate_travel_m", ls.stuck_gate_travel_m);
  if (ls.stale_s < 2.0 * c.sensor_period_s)
    r.fail("supervision.level_stale_s", fmt::format("must be at least two sensor periods ({} s), got {}",
                                                    2.0 * c.sensor_period_s, ls.stale_s));
  loop::GateSupervision gs;
  gs.stall_s = pos("gate_stall_s", gs.stall_s);
  gs.stall_tol_m = pos("gate_stall_tol_m", gs.stall_tol_m);
  gs.uncommanded_m = pos("gate_uncommanded_m", gs.uncommanded_m);
  gs.overspeed_factor = pos("gate_overspeed_factor", gs.overspeed_factor);
  if (gs.overspeed_factor <= 1.0)
    r.fail("supervision.gate_overspeed_factor",
           fmt::format("must be > 1 (a gate at its rated speed would trip), got {}", gs.overspeed_factor));
  gs.overspeed_window_s = pos("gate_overspeed_window_s", gs.overspeed_window_s);
  for (int p = 0; p < control::kMaxPools; ++p) c.loop.supervision.levels[us(p)] = ls;
  for (int g = 0; g < control::kMaxGates; ++g) c.loop.supervision.gates[us(g)] = gs;

  if (const toml::array* gates = r.opt_array(root, "gates", "")) {
    if (static_cast<int>(gates->size()) != L.site.n_gates)
      r.fail("gates", fmt::format("must have one entry per gate of the site ({}), got {}", L.site.n_gates,
                                  gates->size()));
    for (std::size_t g = 0; g < gates->size(); ++g) {
      const std::string w = fmt::format("gates[{}]", g);
      if (!gates->get(g)->is_table()) r.fail(w, "must be a table");
      const toml::table& t = *gates->get(g)->as_table();
      r.allowed(t, {"fault_action", "preset_opening_m"}, w);
      auto& gc = c.loop.supervision.gates[g];
      const std::string a = r.string_or(t, "fault_action", w, "hold");
      if (a == "hold") {
        gc.action = loop::FaultAction::kHoldStop;
      } else if (a == "preset") {
        gc.action = loop::FaultAction::kPreset;
        gc.preset_opening_m = r.number(t, "preset_opening_m", w);
        const auto& site_gate = L.site.gates[g];
        if (gc.preset_opening_m < site_gate.min_opening_m || gc.preset_opening_m > site_gate.max_opening_m)
          r.fail(config::join_key(w, "preset_opening_m"),
                 fmt::format("must lie within the gate's travel [{}, {}], got {}", site_gate.min_opening_m,
                             site_gate.max_opening_m, gc.preset_opening_m));
      } else {
        r.fail(config::join_key(w, "fault_action"), fmt::format("must be hold or preset, got '{}'", a));
      }
    }
  }

  const toml::table& lg = opt(r, root, "logging");
  r.allowed(lg, {"level", "directory", "action_log", "telemetry", "telemetry_max_bytes", "telemetry_files"},
            "logging");
  c.log_level = r.string_or(lg, "level", "logging", "info");
  if (c.log_level != "trace" && c.log_level != "debug" && c.log_level != "info" && c.log_level != "warn" &&
      c.log_level != "error")
    r.fail("logging.level", fmt::format("must be trace, debug, info, warn or error, got '{}'", c.log_level));
  c.log_dir = config::resolve(base, r.string_or(lg, "directory", "logging", "."));
  c.action_log = r.string_or(lg, "action_log", "logging", "actions.log");
  c.telemetry = r.string_or(lg, "telemetry", "logging", "telemetry.csv");
  c.telemetry_max_bytes = r.integer_or(lg, "telemetry_max_bytes", "logging", 16L << 20);
  if (c.telemetry_max_bytes < 4096)
    r.fail("logging.telemetry_max_bytes", fmt::format("must be >= 4096, got {}", c.telemetry_max_bytes));
  c.telemetry_files = static_cast<int>(r.integer_or(lg, "telemetry_files", "logging", 4));
  if (c.telemetry_files < 1 || c.telemetry_files > 100)
    r.fail("logging.telemetry_files", fmt::format("must be in 1..100, got {}", c.telemetry_files));

  const toml::table& st = opt(r, root, "state");
  r.allowed(st, {"directory", "max_age_s", "save_period_s"}, "state");
  c.state_dir = config::resolve(base, r.string_or(st, "directory", "state", "."));
  c.state_max_age_s = r.number_or(st, "max_age_s", "state", 3600.0);
  c.state_save_period_s = r.number_or(st, "save_period_s", "state", 60.0);
  if (!(c.state_max_age_s > 0.0))
    r.fail("state.max_age_s", fmt::format("must be > 0, got {}", c.state_max_age_s));
  if (!(c.state_save_period_s >= 1.0))
    r.fail("state.save_period_s", fmt::format("must be >= 1 s, got {}", c.state_save_period_s));

  const toml::table& can = opt(r, root, "can");
  r.allowed(can, {"interface", "bitrate", "restart_ms"}, "can");
  c.can_interface = r.string_or(can, "interface", "can", "can0");
  if (c.can_interface.empty() || c.can_interface.size() > 15 ||
      c.can_interface.find_first_not_of("abcdefghijklmnopqrstuvwxyz0123456789_-") != std::string::npos)
    r.fail("can.interface", fmt::format("must be a Linux interface name (up to 15 of a-z 0-9 _ -), got '{}'",
                                        c.can_interface));
  c.can_bitrate = r.integer_or(can, "bitrate", "can", 250000);
  if (c.can_bitrate < 10000 || c.can_bitrate > 1000000)
    r.fail("can.bitrate", fmt::format("must be in 10000..1000000 bit/s, got {}", c.can_bitrate));
  c.can_restart_ms = r.integer_or(can, "restart_ms", "can", 100);
  if (c.can_restart_ms < 0 || c.can_restart_ms > 60000)
    r.fail("can.restart_ms", fmt::format("must be in 0..60000 ms, got {}", c.can_restart_ms));
  // The field HAL (after [can]: CAN gates use its interface).
  if (c.hal_kind == "field") {
    if (!c.sim_scenario.empty()) r.fail("hal.scenario", "is for the simulated canal (kind = \"sim\")");
    c.field = parse_field(r, hal, c.can_interface);
    check_field(r, c.field, L.site, c.sensor_period_s, c.time_scale);
  }

  const toml::table& ct = opt(r, root, "control");
  r.allowed(ct, {"socket", "socket_mode"}, "control");
  const std::string sock = r.string_or(ct, "socket", "control", "acequia.sock");
  c.socket_path = config::resolve(c.state_dir, sock);
  c.socket_mode = static_cast<int>(r.integer_or(ct, "socket_mode", "control", 0660));
  if (c.socket_mode < 0 || c.socket_mode > 0777 || (c.socket_mode & 0007) != 0)
    r.fail("control.socket_mode",
           fmt::format("must give no access to others (e.g. 0660), got {:o}", c.socket_mode));

  load_scada(r, opt(r, root, "scada"), L.site, &c.scada);

  // Persisted state belongs to the canal and the controller (site and gains), not to paths,
  // log levels or time scales: only those two files enter its hash.
  L.config_hash = config::sha256_hex(config::read_file(c.site_path) + config::read_file(c.gains_path));
  return L;
}

}  // namespace acequia::runtime
