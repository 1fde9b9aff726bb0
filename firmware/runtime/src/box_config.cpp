#include "acequia/runtime/box_config.hpp"
#include "acequia/control/index.hpp"

#include <arpa/inet.h>
#include <fmt/format.h>
#include <sys/un.h>

#include <array>
#include <cmath>

#include "acequia/formats/device_profile_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::runtime {
namespace {
using formats::ConfigError;
using formats::Param;
using formats::ParamType;
using formats::TomlReader;
using C = BoxConfig;
using P = Param<C>;
using acequia::us;

constexpr std::array<std::string_view, 5> kLogLevels = {"trace", "debug", "info", "warn", "error"};

// ---- the descriptor tables: one per section (docs/CONFIG.md is generated from them) ----

const P kSite[] = {
    {.key = "file",
     .type = ParamType::kPath,
     .doc = "the site file (pools, gates, dynamics, limits)",
     .string = [](C& c) -> std::string& { return c.site_path; },
     .required = true},
    {.key = "gains",
     .type = ParamType::kPath,
     .doc = "the gains file written by acequia-design for this site",
     .string = [](C& c) -> std::string& { return c.gains_path; },
     .required = true},
};

const P kHal[] = {
    {.key = "sensors",
     .type = ParamType::kReadByCode,
     .doc = "kind = \"field\": the level sensors ([hal.sensors], below)",
     .default_text = "(none)",
     .type_text = "table"},
    {.key = "gates",
     .type = ParamType::kReadByCode,
     .doc = "kind = \"field\": the gate actuators ([hal.gates], below)",
     .default_text = "(none)",
     .type_text = "table"},
    {.key = "kind",
     .type = ParamType::kChoice,
     .doc =
         "sim: the simulated canal inside this process; field: the Modbus/CAN devices of [hal.sensors] and "
         "[hal.gates]",
     .choices = "sim|field",
     .get_choice = [](const C& c) { return static_cast<int>(c.hal_kind); },
     .set_choice = [](C& c, int i) { c.hal_kind = static_cast<HalKind>(i); }},
    {.key = "scenario",
     .type = ParamType::kPath,
     .doc = "sim only: a scenario file (plant perturbation, sensor noise, offtakes, device faults)",
     .string = [](C& c) -> std::string& { return c.sim_scenario; }},
    {.key = "plant",
     .type = ParamType::kString,
     .doc = "sim only: the canal's physics, linear (the site's Eq. 10 model) or saint-venant (the hydraulic "
            "plant of the hydraulics file); empty: the scenario's, else linear",
     .string = [](C& c) -> std::string& { return c.sim_plant; }},
    {.key = "hydraulics",
     .type = ParamType::kPath,
     .doc = "sim, saint-venant only: the hydraulics file (empty: the scenario's, else hydraulics.toml beside "
            "the "
            "site file)",
     .string = [](C& c) -> std::string& { return c.sim_hydraulics; }},
    {.key = "time_scale",
     .type = ParamType::kReal,
     .min = 0.01,
     .max = 1000.0,
     .doc = "k x real time: the simulated canal, or a simulated bench rig (field devices run at 1)",
     .real = [](C& c) -> double& { return c.time_scale; }},
    {.key = "monitor_only",
     .type = ParamType::kBool,
     .doc = "commissioning: read and supervise everything, command nothing (CAN: listen only)",
     .boolean = [](C& c) -> bool& { return c.loop.monitor_only; }},
};

const P kLoop[] = {
    {.key = "sensor_period_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.01,
     .max = 60.0,
     .doc = "the loop's tick: levels read, supervised and observed this often (must equal the gains')",
     .real = [](C& c) -> double& { return c.sensor_period_s; }},
    {.key = "control_period_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = 3600.0,
     .min_open = true,
     .doc = "Ts: gates moved this often; a whole number of sensor periods (must equal the gains')",
     .real = [](C& c) -> double& { return c.control_period_s; }},
    {.key = "auto_law",
     .type = ParamType::kChoice,
     .doc = "what AUTO runs",
     .choices = "gpc-gpi|gpc",
     .get_choice = [](const C& c) { return static_cast<int>(c.loop.auto_law); },
     .set_choice = [](C& c, int i) { c.loop.auto_law = static_cast<control::Law>(i); }},
    {.key = "initial_mode",
     .type = ParamType::kChoice,
     .doc = "every gate's mode at start-up",
     .choices = "auto|pi|manual|hold",
     .get_choice = [](const C& c) { return static_cast<int>(c.loop.initial_mode); },
     .set_choice = [](C& c, int i) { c.loop.initial_mode = static_cast<loop::Mode>(i); }},
    {.key = "max_consecutive_overruns",
     .type = ParamType::kInt,
     .min = 1,
     .max = 1000,
     .doc = "this many overruns in a row latch a box fault and stop every gate",
     .int32 = [](C& c) -> int& { return c.loop.supervision.max_consecutive_overruns; }},
    {.key = "default_ramp_m_s",
     .type = ParamType::kReal,
     .unit = "m/s",
     .min = 0.0,
     .max = 1.0,
     .doc = "setpoint changes without a ramp of their own ramp at this rate (0: steps)",
     .real = [](C& c) -> double& { return c.loop.default_ramp_m_s; }},
    {.key = "max_ramp_m_s",
     .type = ParamType::kReal,
     .unit = "m/s",
     .min = 0.0,
     .max = 1.0,
     .min_open = true,
     .doc = "operators may not ask for faster setpoint ramps",
     .real = [](C& c) -> double& { return c.loop.max_ramp_m_s; }},
    {.key = "schedule",
     .type = ParamType::kPath,
     .doc = "a setpoint schedule (CSV t_s,pool,level_m[,ramp_m_s]; levels within each pool's operating "
            "band); at most 20000 entries and 1 MiB",
     .string = [](C& c) -> std::string& { return c.schedule; }},
};

const P kRealtime[] = {
    {.key = "lock_memory",
     .type = ParamType::kBool,
     .doc = "mlockall: the loop never waits for a page",
     .boolean = [](C& c) -> bool& { return c.lock_memory; }},
    {.key = "priority",
     .type = ParamType::kInt,
     .min = 0,
     .max = 99,
     .doc = "SCHED_FIFO priority of the loop thread (0: normal scheduling)",
     .int32 = [](C& c) -> int& { return c.rt_priority; }},
    {.key = "cpu",
     .type = ParamType::kInt,
     .min = -1,
     .max = 1023,
     .doc = "pin the loop to this CPU (-1: any)",
     .int32 = [](C& c) -> int& { return c.cpu; }},
};

// Supervision thresholds, the same for every pool and gate (the tables read pool 0 / gate 0, then
// copy). All are > 0 and at most what still detects the fault they are for (the doc says why); rules
// against the sensor period are below, after the table is read.
#define ACQ_LEVEL(k, field, unit_, max_, doc_)                                                          \
  P {                                                                                                   \
    .key = (k), .type = ParamType::kReal, .unit = (unit_), .min = 0.0, .max = (max_), .min_open = true, \
    .doc = (doc_), .real = [](C& c) -> double& { return c.loop.supervision.levels[0].field; }           \
  }
#define ACQ_GATE(k, field, unit_, max_, doc_)                                                           \
  P {                                                                                                   \
    .key = (k), .type = ParamType::kReal, .unit = (unit_), .min = 0.0, .max = (max_), .min_open = true, \
    .doc = (doc_), .real = [](C& c) -> double& { return c.loop.supervision.gates[0].field; }            \
  }
#define ACQ_LEVEL_FROM(k, field, unit_, min_, max_, doc_)                                               \
  P {                                                                                                   \
    .key = (k), .type = ParamType::kReal, .unit = (unit_), .min = (min_), .max = (max_), .doc = (doc_), \
    .real = [](C& c) -> double& { return c.loop.supervision.levels[0].field; }                          \
  }
const P kSupervision[] = {
    ACQ_LEVEL("level_max_rate_m_s", max_rate_m_s, "m/s", 0.1,
              "a level changing faster than this (plus the noise allowance) is rejected as a spike; at most "
              "0.1 m/s, faster than any canal level moves (above it no spike is ever rejected)"),
    ACQ_LEVEL("level_noise_m", noise_m, "m", 0.1,
              "allowance for measurement noise in the rate check; raised to what each pool's declared "
              "sensor needs (5 sqrt(2) sigma + quantum), refused if set below it; at most 0.1 m (a larger "
              "allowance lets 10 cm spikes through)"),
    ACQ_LEVEL("level_bad_after_s", bad_after_s, "s", 600.0,
              "rejected this long in a row: a latched level fault (a gate position unreadable this long: "
              "a latched gate fault); at most 10 min, the longest the loop may run on a pool it cannot see"),
    ACQ_LEVEL("level_stale_s", stale_s, "s", 600.0,
              "no new measurement this long: a latched stale fault; at least two sensor periods, at most "
              "10 min (beyond it a silent sensor goes unnoticed while its gate is controlled blind)"),
    ACQ_LEVEL("level_stuck_s", stuck_s, "s", 3600.0,
              "an identical reading this long ...; at least two sensor periods (two readings), at most an "
              "hour"),
    ACQ_LEVEL(
        "level_stuck_change_m", stuck_change_m, "m", 0.5,
        "... while the controller's model expected the level to move this far: a latched stuck-sensor "
        "fault; raised to what each pool's declared sensor needs (2 quantum + 3 sigma), refused if set "
        "below it; at most 0.5 m (a sensor stuck through a larger expected move is no longer detected)"),
    ACQ_LEVEL_FROM(
        "level_stuck_trend_window_s", stuck_trend_window_s, "s", 60.0, 21600.0,
        "the residual's trend is measured over this window; the expected change must also beat "
        "level_stuck_change_m x elapsed / window; at least 60 s (a trend needs a minute of history: "
        "shorter, there is none) and at most 6 h"),
    ACQ_GATE("gate_stall_s", stall_s, "s", 600.0,
             "a gate commanded away but not moving this long: stall; at least two sensor periods (two "
             "readings of its opening), at most 10 min"),
    ACQ_GATE("gate_stall_tol_m", stall_tol_m, "m", 0.1,
             "travel below this counts as not moving; at most 0.1 m"),
    ACQ_GATE("gate_uncommanded_m", uncommanded_m, "m", 0.2,
             "a gate this far from its target and moving away: uncommanded motion; at most 0.2 m"),
    ACQ_GATE("gate_overspeed_factor", overspeed_factor, "", 10.0,
             "measured speed above this times the rated speed ...; more than 1 (a gate at its rated speed "
             "would trip), at most 10"),
    ACQ_GATE("gate_overspeed_window_s", overspeed_window_s, "s", 120.0,
             "... judged over at least this long (tolerates stamp jitter): overspeed; at most 2 min"),
};
#undef ACQ_LEVEL
#undef ACQ_LEVEL_FROM
#undef ACQ_GATE

using G = loop::GateSupervision;
const Param<G> kGateEntry[] = {
    {.key = "fault_action",
     .type = ParamType::kChoice,
     .doc = "on a fault of this gate or its pool: hold (stop where it stands) or preset (go to "
            "preset_opening_m)",
     .choices = "hold|preset",
     .get_choice = [](const G& g) { return static_cast<int>(g.action); },
     .set_choice = [](G& g, int i) { g.action = static_cast<loop::FaultAction>(i); }},
    {.key = "preset_opening_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "preset only: the opening to go to at the rate limit (within the gate's travel)",
     .real = [](G& g) -> double& { return g.preset_opening_m; }},
};

const P kLogging[] = {
    {.key = "level",
     .type = ParamType::kChoice,
     .doc = "least severe message logged",
     .choices = "trace|debug|info|warn|error",
     .get_choice =
         [](const C& c) {
           for (std::size_t i = 0; i < kLogLevels.size(); ++i)
             if (kLogLevels[i] == c.log_level) return static_cast<int>(i);
           return -1;
         },
     .set_choice = [](C& c, int i) { c.log_level = std::string(kLogLevels[us(i)]); }},
    {.key = "directory",
     .type = ParamType::kPath,
     .doc = "where the action log and the telemetry go",
     .string = [](C& c) -> std::string& { return c.log_dir; }},
    {.key = "action_log",
     .type = ParamType::kString,
     .doc = "every gate command with its reason (relative to directory)",
     .string = [](C& c) -> std::string& { return c.action_log; }},
    {.key = "action_log_max_bytes",
     .type = ParamType::kInt,
     .unit = "bytes",
     .min = 4096,
     .max = 1e12,
     .doc = "the action log is rotated (actions.log.1, .2, ...) at this size",
     .int64 = [](C& c) -> long& { return c.action_log_max_bytes; }},
    {.key = "action_log_files",
     .type = ParamType::kInt,
     .min = 1,
     .max = 100,
     .doc = "rotated action logs kept (the oldest is dropped)",
     .int32 = [](C& c) -> int& { return c.action_log_files; }},
    {.key = "telemetry",
     .type = ParamType::kString,
     .doc = "telemetry CSV, one row per tick (relative to directory; empty: off)",
     .string = [](C& c) -> std::string& { return c.telemetry; }},
    {.key = "telemetry_max_bytes",
     .type = ParamType::kInt,
     .unit = "bytes",
     .min = 4096,
     .max = 1e12,
     .doc = "the telemetry file is rotated at this size",
     .int64 = [](C& c) -> long& { return c.telemetry_max_bytes; }},
    {.key = "telemetry_files",
     .type = ParamType::kInt,
     .min = 1,
     .max = 100,
     .doc = "rotated telemetry files kept",
     .int32 = [](C& c) -> int& { return c.telemetry_files; }},
};

const P kState[] = {
    {.key = "directory",
     .type = ParamType::kPath,
     .doc = "persisted state and the instance lock (one controller per state directory)",
     .string = [](C& c) -> std::string& { return c.state_dir; }},
    {.key = "max_age_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = 86400.0,
     .min_open = true,
     .doc = "the persisted disturbance estimates warm the observers only if saved this recently in the same "
            "boot (CLOCK_BOOTTIME; the wall clock is never trusted); setpoints, modes and latched faults are "
            "restored whatever the age",
     .real = [](C& c) -> double& { return c.state_max_age_s; }},
    {.key = "save_period_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.01,
     .max = 3600.0,
     .doc =
         "the state is also saved this often (openings, disturbance estimates); every acknowledged command, "
         "latched fault and re-arm is saved at once, before it is acknowledged",
     .real = [](C& c) -> double& { return c.state_save_period_s; }},
};

const P kControl[] = {
    {.key = "socket",
     .type = ParamType::kString,
     .doc = "the operator socket (acequiactl); relative to the state directory unless absolute",
     .string = [](C& c) -> std::string& { return c.socket_path; }},
    {.key = "socket_mode",
     .type = ParamType::kInt,
     .min = 0,
     .max = 0777,
     .doc = "its permissions; no access for others (e.g. 0o660)",
     .int32 = [](C& c) -> int& { return c.socket_mode; }},
    {.key = "max_clients",
     .type = ParamType::kInt,
     .min = 1,
     .max = 64,
     .doc = "operator clients served at once; the longest-idle one is dropped for a new one",
     .int32 = [](C& c) -> int& { return c.control_max_clients; }},
    {.key = "client_timeout_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.1,
     .max = 600.0,
     .doc = "a client must send its whole command line within this long",
     .real = [](C& c) -> double& { return c.control_client_timeout_s; }},
};

const P kCan[] = {
    {.key = "interface",
     .type = ParamType::kString,
     .doc = "the CAN interface of the gate actuators",
     .string = [](C& c) -> std::string& { return c.can_interface; }},
    {.key = "bitrate",
     .type = ParamType::kInt,
     .unit = "bit/s",
     .min = 10000,
     .max = 1000000,
     .doc = "for `acequia can-network` (systemd-networkd sets the bus up)",
     .int64 = [](C& c) -> long& { return c.can_bitrate; }},
    {.key = "restart_ms",
     .type = ParamType::kInt,
     .unit = "ms",
     .min = 0,
     .max = 60000,
     .doc = "automatic restart after a bus-off (0: never, the bus stays off)",
     .int64 = [](C& c) -> long& { return c.can_restart_ms; }},
};

using S = ScadaConfig;
const Param<S> kScada[] = {
    {.key = "enabled",
     .type = ParamType::kBool,
     .doc = "serve SCADA over Modbus TCP (docs/SCADA.md)",
     .boolean = [](S& s) -> bool& { return s.enabled; }},
    {.key = "bind",
     .type = ParamType::kString,
     .doc = "IPv4 address to listen on (0.0.0.0: every interface)",
     .string = [](S& s) -> std::string& { return s.bind; }},
    {.key = "port",
     .type = ParamType::kInt,
     .min = 1,
     .max = 65535,
     .doc = "TCP port (below 1024 needs CAP_NET_BIND_SERVICE)",
     .int32 = [](S& s) -> int& { return s.port; }},
    {.key = "unit_id",
     .type = ParamType::kInt,
     .min = 1,
     .max = 247,
     .doc = "this server's unit id; other units get exception 0x0B",
     .int32 = [](S& s) -> int& { return s.unit_id; }},
    {.key = "writes_enabled",
     .type = ParamType::kBool,
     .doc = "accept writes at all (then only allowlisted items)",
     .boolean = [](S& s) -> bool& { return s.writes_enabled; }},
    {.key = "allowlist",
     .type = ParamType::kStringList,
     .doc = "writable items: setpoint.N, mode.N, manual.N, mode.box, ack, rearm",
     .strings = [](S& s) -> std::vector<std::string>& { return s.allowlist; }},
    {.key = "max_clients",
     .type = ParamType::kInt,
     .min = 1,
     .max = 32,
     .doc = "connections served at once; at the limit only a connection of the newcomer's address or one "
            "idle for evict_idle_after_s makes room, else the newcomer is refused (docs/SCADA.md)",
     .int32 = [](S& s) -> int& { return s.max_clients; }},
    {.key = "max_clients_per_peer",
     .type = ParamType::kInt,
     .min = 1,
     .max = 32,
     .doc = "connections one IP address may hold; at the limit the address's own idlest one makes room",
     .int32 = [](S& s) -> int& { return s.max_clients_per_peer; }},
    {.key = "evict_idle_after_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 1.0,
     .max = 3600.0,
     .doc = "at max_clients, a connection without a complete request for this long (never used: since it "
            "connected) may make room; above the masters' poll period",
     .real = [](S& s) -> double& { return s.evict_idle_after_s; }},
    {.key = "idle_timeout_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 1.0,
     .max = 86400.0,
     .doc = "a client silent this long is disconnected",
     .real = [](S& s) -> double& { return s.idle_timeout_s; }},
};

const toml::table* opt(const TomlReader& r, const toml::table& t, const char* key) {
  return r.opt_table(t, key, "");
}

template <class T, std::size_t N>
std::span<const Param<T>> span_of(const Param<T> (&a)[N]) {
  return std::span<const Param<T>>(a, N);
}

void load_scada(const TomlReader& r, const toml::table* t, const control::PlantModel& site, ScadaConfig* s) {
  formats::read_params(r, t, "scada", span_of(kScada), s);
  in_addr a{};
  if (::inet_pton(AF_INET, s->bind.c_str(), &a) != 1)
    r.fail("scada.bind", fmt::format("must be an IPv4 address literal (e.g. 127.0.0.1), got '{}'", s->bind));
  for (std::size_t i = 0; i < s->allowlist.size(); ++i) {
    ScadaItem item;
    std::string why;
    if (!parse_scada_item(s->allowlist[i], site.n_pools, site.n_gates, &item, &why))
      r.fail(fmt::format("scada.allowlist[{}]", i), why);
  }
  if (s->max_clients_per_peer > s->max_clients)
    r.fail("scada.max_clients_per_peer",
           fmt::format("must not exceed max_clients = {}, got {}", s->max_clients, s->max_clients_per_peer));
}
}  // namespace

const char* hal_kind_name(HalKind k) noexcept {
  return k == HalKind::kField ? "field" : "sim";
}

void check_sensor_allowances(const BoxConfig& c, const control::PlantModel& site,
                             const loop::SensorSpec* actual, const char* whose) {
  const loop::LevelSupervision& ls = c.loop.supervision.levels[0];
  for (int p = 0; p < site.n_pools; ++p) {
    const loop::SensorSpec sensor = loop::declared_sensor(site.pools[us(p)], actual);
    const loop::LevelAllowances need = loop::required_allowances(sensor);
    const std::string who = fmt::format("pool {}'s sensor (noise {} m, quantum {} m, {})", p + 1,
                                        sensor.noise_std_m, sensor.quantum_m, whose);
    if (c.level_noise_given && ls.noise_m < need.noise_m)
      throw ConfigError(
          fmt::format("{}: supervision.level_noise_m is {} m, below the {:.4g} m that {} needs: a "
                      "healthy sensor's readings would be rejected as spikes",
                      c.path, ls.noise_m, need.noise_m, who));
    if (c.level_stuck_change_given && ls.stuck_change_m < need.stuck_change_m)
      throw ConfigError(
          fmt::format("{}: supervision.level_stuck_change_m is {} m, below the {:.4g} m that {} "
                      "needs: a healthy quantised sensor would latch as stuck",
                      c.path, ls.stuck_change_m, need.stuck_change_m, who));
  }
}

Loaded load_box(const std::string& path) {
  return parse_box(path, formats::read_file(path));
}

namespace {

// The parts of parse_box, in the order it reads them (an error names the first key that is wrong).
const toml::table* read_hal_section(TomlReader& r, const toml::table& root, BoxConfig& c,
                                    const std::string& base) {
  const toml::table* hal = opt(r, root, "hal");
  formats::read_params(r, hal, "hal", span_of(kHal), &c, base);
  if (c.hal_kind == HalKind::kSim && hal != nullptr && (hal->contains("sensors") || hal->contains("gates")))
    r.fail(hal->contains("sensors") ? "hal.sensors" : "hal.gates",
           "belongs to kind = \"field\" (this configuration runs the simulated canal)");
  if (c.hal_kind == HalKind::kField && !c.sim_scenario.empty())
    r.fail("hal.scenario", "is for the simulated canal (kind = \"sim\")");
  if (c.hal_kind == HalKind::kField && (!c.sim_plant.empty() || !c.sim_hydraulics.empty()))
    r.fail(c.sim_plant.empty() ? "hal.hydraulics" : "hal.plant",
           "is for the simulated canal (kind = \"sim\")");
  return hal;
}

void read_loop_sections(TomlReader& r, const toml::table& root, BoxConfig& c, const std::string& base) {
  formats::read_params(r, opt(r, root, "loop"), "loop", span_of(kLoop), &c, base);
  {
    const double ratio = c.control_period_s / c.sensor_period_s;
    if (std::abs(ratio - std::round(ratio)) > 1e-9 || ratio < 1.0)
      r.fail("loop.control_period_s",
             fmt::format("must be a whole multiple of loop.sensor_period_s = {} s, got {}", c.sensor_period_s,
                         c.control_period_s));
  }
  if (c.loop.default_ramp_m_s > c.loop.max_ramp_m_s)
    r.fail("loop.default_ramp_m_s", fmt::format("must be in [0, max_ramp_m_s = {}], got {}",
                                                c.loop.max_ramp_m_s, c.loop.default_ramp_m_s));
  formats::read_params(r, opt(r, root, "realtime"), "realtime", span_of(kRealtime), &c, base);
}

// The site and gains: parsed here so a mismatch is refused before anything runs. A file that
// cannot be read is reported with the key that named it.
void load_site_gains_schedule(TomlReader& r, const std::string& path, Loaded& L) {
  const BoxConfig& c = L.cfg;
  auto named = [&](const char* key, const std::string& file, auto&& load) {
    try {
      return load();
    } catch (const ConfigError& e) {
      const std::string what = e.what();
      if (what.rfind(file + ":", 0) == 0 && (what.find("cannot open") != std::string::npos ||
                                             what.find("not a regular file") != std::string::npos ||
                                             what.find(" bytes, more than the ") != std::string::npos))
        throw ConfigError(fmt::format("{}: {} names {}", path, key, what));
      throw;
    }
  };
  L.site = named("site.file", c.site_path, [&] { return formats::load_site(c.site_path); });
  L.gains = named("site.gains", c.gains_path,
                  [&] { return formats::load_gains(c.gains_path, L.site, c.control_period_s); });
  if (std::abs(L.gains->sensor_period_s - c.sensor_period_s) > 1e-12)
    r.fail("loop.sensor_period_s", fmt::format("is {} s, the gains file {} was designed for {} s",
                                               c.sensor_period_s, c.gains_path, L.gains->sensor_period_s));
  if (!c.schedule.empty())
    L.schedule = named("loop.schedule", c.schedule,
                       [&] { return load_schedule(c.schedule, L.site, c.loop.max_ramp_m_s); });
}

void read_supervision(TomlReader& r, const toml::table& root, BoxConfig& c, const control::PlantModel& site,
                      const std::string& base) {
  formats::read_params(r, opt(r, root, "supervision"), "supervision", span_of(kSupervision), &c, base);
  {
    const loop::LevelSupervision& ls = c.loop.supervision.levels[0];
    const loop::GateSupervision& gs = c.loop.supervision.gates[0];
    if (ls.stale_s < 2.0 * c.sensor_period_s)
      r.fail("supervision.level_stale_s", fmt::format("must be at least two sensor periods ({} s), got {}",
                                                      2.0 * c.sensor_period_s, ls.stale_s));
    // Judged on readings, one a sensor period: fewer than two of them judge nothing.
    if (ls.stuck_s < 2.0 * c.sensor_period_s)
      r.fail("supervision.level_stuck_s",
             fmt::format("must be at least two sensor periods ({} s: two identical readings), got {}",
                         2.0 * c.sensor_period_s, ls.stuck_s));
    if (gs.stall_s < 2.0 * c.sensor_period_s)
      r.fail("supervision.gate_stall_s",
             fmt::format("must be at least two sensor periods ({} s: two readings of the opening), got {}",
                         2.0 * c.sensor_period_s, gs.stall_s));
    if (gs.overspeed_factor <= 1.0)
      r.fail("supervision.gate_overspeed_factor",
             fmt::format("must be > 1 (a gate at its rated speed would trip), got {}", gs.overspeed_factor));
    for (int p = 1; p < control::kMaxPools; ++p) c.loop.supervision.levels[us(p)] = ls;
    for (int g = 1; g < control::kMaxGates; ++g) c.loop.supervision.gates[us(g)] = gs;
    // A value set below what each pool's declared sensor needs would latch faults on a healthy sensor
    // (the loop raises the defaults to it; a HAL backend with sensors of its own checks again).
    const toml::table* sup = opt(r, root, "supervision");
    c.level_noise_given = sup != nullptr && sup->contains("level_noise_m");
    c.level_stuck_change_given = sup != nullptr && sup->contains("level_stuck_change_m");
    check_sensor_allowances(c, site, nullptr, "declared in the site");
  }
}

void read_gate_entries(TomlReader& r, const toml::table& root, BoxConfig& c, const control::PlantModel& site,
                       const std::string& base) {
  if (const toml::array* gates = r.opt_array(root, "gates", "")) {
    if (static_cast<int>(gates->size()) != site.n_gates)
      r.fail("gates", fmt::format("must have one entry per gate of the site ({}), got {}", site.n_gates,
                                  gates->size()));
    for (std::size_t g = 0; g < gates->size(); ++g) {
      const std::string w = fmt::format("gates[{}]", g);
      if (!gates->get(g)->is_table()) r.fail(w, "must be a table");
      const toml::table& t = *gates->get(g)->as_table();
      auto& gc = c.loop.supervision.gates[g];
      formats::read_params(r, &t, w, span_of(kGateEntry), &gc, base);
      if (gc.action == loop::FaultAction::kPreset) {
        if (!t.contains("preset_opening_m"))
          r.fail(formats::join_key(w, "preset_opening_m"), "is missing (fault_action = \"preset\")");
        const auto& site_gate = site.gates[g];
        if (gc.preset_opening_m < site_gate.min_opening_m || gc.preset_opening_m > site_gate.max_opening_m)
          r.fail(formats::join_key(w, "preset_opening_m"),
                 fmt::format("must lie within the gate's travel [{}, {}], got {}", site_gate.min_opening_m,
                             site_gate.max_opening_m, gc.preset_opening_m));
      } else if (t.contains("preset_opening_m")) {
        r.fail(formats::join_key(w, "preset_opening_m"), "applies to fault_action = \"preset\" only");
      }
    }
  }
}

void read_storage_and_can(TomlReader& r, const toml::table& root, BoxConfig& c, const std::string& base) {
  formats::read_params(r, opt(r, root, "logging"), "logging", span_of(kLogging), &c, base);
  formats::read_params(r, opt(r, root, "state"), "state", span_of(kState), &c, base);
  if (!(c.state_max_age_s > c.state_save_period_s))
    r.fail(
        "state.max_age_s",
        fmt::format("must be more than state.save_period_s = {} s (a state saved less often than it may be "
                    "old is never used after a crash), got {}",
                    c.state_save_period_s, c.state_max_age_s));

  formats::read_params(r, opt(r, root, "can"), "can", span_of(kCan), &c, base);
  if (c.can_interface.empty() || c.can_interface.size() > 15 ||
      c.can_interface.find_first_not_of("abcdefghijklmnopqrstuvwxyz0123456789_-") != std::string::npos)
    r.fail("can.interface", fmt::format("must be a Linux interface name (up to 15 of a-z 0-9 _ -), got '{}'",
                                        c.can_interface));
}

void read_control_socket(TomlReader& r, const toml::table& root, BoxConfig& c, const std::string& base) {
  formats::read_params(r, opt(r, root, "control"), "control", span_of(kControl), &c, base);
  c.socket_path = formats::resolve(c.state_dir, c.socket_path);
  if ((c.socket_mode & 0007) != 0)
    r.fail("control.socket_mode",
           fmt::format("must give no access to others (e.g. 0660), got {:o}", c.socket_mode));
  if (c.socket_path.size() >= sizeof(sockaddr_un::sun_path))
    r.fail("control.socket",
           fmt::format("resolves to {} ({} characters); a Unix socket path has at most {}", c.socket_path,
                       c.socket_path.size(), sizeof(sockaddr_un::sun_path) - 1));
}

}  // namespace

Loaded parse_box(const std::string& path, std::string_view text) {
  TomlReader r(path, text);
  const toml::table& root = r.root();
  r.allowed(root,
            {"site", "hal", "loop", "realtime", "supervision", "gates", "logging", "state", "control", "can",
             "scada"},
            "");
  Loaded L;
  BoxConfig& c = L.cfg;
  c.path = path;
  const std::string base = formats::dir_of(path);
  formats::read_params(r, &r.table(root, "site", ""), "site", span_of(kSite), &c, base);
  const toml::table* hal = read_hal_section(r, root, c, base);
  read_loop_sections(r, root, c, base);
  load_site_gains_schedule(r, path, L);
  read_supervision(r, root, c, L.site, base);
  read_gate_entries(r, root, c, L.site, base);
  read_storage_and_can(r, root, c, base);
  // The field HAL (after [can]: CAN gates use its interface).
  if (c.hal_kind == HalKind::kField) {
    c.field = parse_field(r, hal != nullptr ? *hal : toml::table{}, c.can_interface);
    check_field(r, c.field, L.site, c.sensor_period_s, c.time_scale);
  }
  read_control_socket(r, root, c, base);
  load_scada(r, opt(r, root, "scada"), L.site, &c.scada);

  // Persisted state belongs to the canal and the controller (site and gains), not to paths,
  // log levels or time scales: only those two files enter its hash.
  L.config_hash = formats::sha256_hex(formats::read_file(c.site_path) + formats::read_file(c.gains_path));
  return L;
}

std::string config_reference_markdown() {
  using formats::describe_params;
  std::vector<formats::SectionDoc> s;
  s.push_back(describe_params<C>("site",
                                 "The canal and the controller's gains. Paths are relative to the "
                                 "configuration file.",
                                 span_of(kSite)));
  s.push_back(describe_params<C>(
      "hal",
      "Which hardware abstraction layer the loop runs on. The field devices are in [hal.sensors] and "
      "[hal.gates].",
      span_of(kHal)));
  for (auto& f : field_reference_sections()) s.push_back(std::move(f));
  s.push_back(describe_params<C>("loop", "The control loop's timing and modes.", span_of(kLoop)));
  s.push_back(describe_params<C>("realtime", "Real-time set-up of the loop thread.", span_of(kRealtime)));
  s.push_back(describe_params<C>(
      "supervision", "Fault detection thresholds, the same for every pool and gate (docs/SAFETY.md).",
      span_of(kSupervision)));
  s.push_back(describe_params<G>(
      "[gates]", "Optional, one entry per gate of the site, in gate order: what the gate does on a fault.",
      span_of(kGateEntry)));
  s.push_back(describe_params<C>("logging", "Logs and telemetry.", span_of(kLogging)));
  s.push_back(
      describe_params<C>("state", "Persisted state (setpoints, modes, latched faults).", span_of(kState)));
  s.push_back(describe_params<C>("control", "The local operator socket (acequiactl).", span_of(kControl)));
  s.push_back(describe_params<C>("can", "The CAN interface of the gate actuators.", span_of(kCan)));
  s.push_back(describe_params<S>("scada", "The SCADA Modbus TCP server (docs/SCADA.md). Off by default.",
                                 span_of(kScada)));
  for (auto& d : formats::gains_reference()) s.push_back(std::move(d));
  for (auto& d : formats::site_reference()) s.push_back(std::move(d));
  for (auto& d : formats::device_profile_reference()) {
    d.heading = "Device profile files (`deploy/devices/*.toml`): `[" + d.name + "]`";
    s.push_back(std::move(d));
  }
  return formats::params_markdown(
      "Configuration reference",
      "Generated by `scripts/config_reference.sh` from the descriptor tables the parsers themselves use; "
      "each program documents the files it reads: `acequia config-reference` the box configuration, "
      "site, gains and device profile files (`firmware/runtime/src/box_config.cpp`, "
      "`firmware/runtime/src/field_setup.cpp`, `formats/src/site.cpp`, `formats/src/gains_file.cpp`, "
      "`formats/src/device_profile_file.cpp`), `acequia-design --config-reference` the controller design "
      "file (`formats/src/design_file.cpp`), `acequia-sim --config-reference` the scenario and hydraulics "
      "files (`formats/src/scenario.cpp`, `formats/src/hydraulics_file.cpp`); a test fails when this page "
      "is stale. Every key is optional unless marked required; unknown keys are refused. Check a box "
      "configuration with `acequia check --config FILE`; the other files are checked by the programs "
      "that read them.",
      s);
}

}  // namespace acequia::runtime
