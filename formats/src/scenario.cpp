#include "acequia/formats/scenario.hpp"

#include <fmt/format.h>

#include <cmath>

#include "acequia/control/discretize.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
namespace {
using formats::join_key;
using formats::TomlReader;
std::size_t us(long i) {
  return static_cast<std::size_t>(i);
}

// ---- the descriptor tables, one per section (docs/CONFIG.md is generated from them) ----

using S = Scenario;
const Param<S> kScenarioKeys[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the scenario's name (the output, the plot's title)",
     .string = [](S& s) -> std::string& { return s.name; },
     .required = true},
    {.key = "description",
     .type = ParamType::kString,
     .doc = "what it tests, one line",
     .string = [](S& s) -> std::string& { return s.description; }},
    {.key = "duration_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = 7 * 86400.0,
     .min_open = true,
     .doc = "virtual time simulated (at most a week)",
     .real = [](S& s) -> double& { return s.duration_s; },
     .required = true},
    {.key = "site",
     .type = ParamType::kPath,
     .doc = "the site file the scenario is written for (empty: the runner's --site)",
     .string = [](S& s) -> std::string& { return s.site_path; }},
};

const Param<S> kPlant[] = {
    {.key = "kind",
     .type = ParamType::kChoice,
     .doc = "the canal's physics: linear (the site's Eq. 10 model) or saint-venant (the hydraulics file's "
            "Saint-Venant plant); the runner's --plant wins",
     .choices = "linear|saint-venant",  // sim_hal::PlantKind, in enum order
     .get_choice = [](const S& s) { return static_cast<int>(s.plant_kind); },
     .set_choice = [](S& s, int i) { s.plant_kind = static_cast<sim_hal::PlantKind>(i); }},
    {.key = "hydraulics",
     .type = ParamType::kPath,
     .doc = "saint-venant only: the hydraulics file (empty: hydraulics.toml beside the site file)",
     .string = [](S& s) -> std::string& { return s.hydraulics_path; }},
    {.key = "flow_scale",
     .type = ParamType::kReal,
     .min = 0.0,
     .max = 3.0,
     .min_open = true,
     .doc = "saint-venant only: the operating flow as a multiple of the nominal one",
     .real = [](S& s) -> double& { return s.flow_scale; }},
    {.key = "gain_scale",
     .type = ParamType::kReal,
     .min = 0.1,
     .max = 10.0,
     .doc = "linear only: the true plant's gains as a multiple of the site's (a model mismatch)",
     .real = [](S& s) -> double& { return s.gain_scale; }},
    {.key = "delay_scale",
     .type = ParamType::kReal,
     .min = 0.1,
     .max = 10.0,
     .doc = "linear only: the true plant's dead times as a multiple of the site's (a model mismatch)",
     .real = [](S& s) -> double& { return s.delay_scale; }},
};

// [sensors]: the simulated HAL's settings; the seed is read as an integer and kept unsigned.
struct Sensors {
  sim_hal::SimSettings sim;
  long seed = static_cast<long>(sim_hal::SimSettings{}.seed);
};
const Param<Sensors> kSensors[] = {
    {.key = "noise_std_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "standard deviation of the level sensors' white noise (at most 5 % of each pool's sensor "
            "range)",
     .real = [](Sensors& s) -> double& { return s.sim.noise_std_m; }},
    {.key = "quantum_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "the level sensors' resolution (0: none; at most 5 % of each pool's sensor range)",
     .real = [](Sensors& s) -> double& { return s.sim.quantum_m; }},
    {.key = "seed",
     .type = ParamType::kInt,
     .doc = "the noise generator's seed (the same seed, the same run)",
     .int64 = [](Sensors& s) -> long& { return s.seed; }},
    {.key = "fine_step_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = 1.0,
     .min_open = true,
     .doc = "the simulated canal's step: divides the loop's sensor period, fine enough for the plant's dead "
            "times",
     .real = [](Sensors& s) -> double& { return s.sim.fine_step_s; }},
};

// One [[events]] entry: the union of every kind's keys (which kind uses which is checked below).
struct EventEntry {
  double t_s = 0.0;
  std::string kind;
  long pool = 0, gate = 0;
  double value = 0.0;
};
using E = EventEntry;
const Param<E> kEvent[] = {
    {.key = "t_s",
     .type = ParamType::kReal,
     .unit = "s",
     .doc = "when, within [0, scenario.duration_s]",
     .real = [](E& e) -> double& { return e.t_s; },
     .required = true},
    {.key = "kind",
     .type = ParamType::kString,
     .doc = "setpoint_step, gate_opening, gate_auto (operator commands); offtake, sensor_stuck, sensor_nan, "
            "sensor_spike, sensor_stale, sensor_ok, hal_hang (a pool's); gate_stall, gate_ok, gate_drift, "
            "gate_fault, gate_local, gate_remote (a gate's)",
     .string = [](E& e) -> std::string& { return e.kind; },
     .required = true},
    {.key = "pool",
     .type = ParamType::kInt,
     .doc = "the pool (1-based) of setpoint_step and the pool events",
     .int64 = [](E& e) -> long& { return e.pool; },
     .default_text = "(pool events: required)"},
    {.key = "gate",
     .type = ParamType::kInt,
     .doc = "the gate (1-based) of gate_opening, gate_auto and the gate events",
     .int64 = [](E& e) -> long& { return e.gate; },
     .default_text = "(gate events: required)"},
    {.key = "value",
     .type = ParamType::kReal,
     .doc = "setpoint_step: m from the operating level; gate_opening: the opening, m; offtake: its input in "
            "the site's units; sensor_spike: m; gate_drift: m/s; gate_fault: 0 or 1 (whether the cause "
            "persists); hal_hang: s of wall time",
     .real = [](E& e) -> double& { return e.value; },
     .default_text = "0"},
};

// ---- the rules between keys, after each table is read ----

// A pool or gate number (1-based in the file) as a 0-based index, never truncated: anything outside
// 1..capacity is refused here (the site's own count is checked by check_scenario).
int index_of(const TomlReader& r, const toml::table& t, const E& e, const char* key, const std::string& w) {
  if (!t.contains(key)) r.fail(join_key(w, key), "is missing (an integer is required)");
  const long v = std::string_view(key) == "pool" ? e.pool : e.gate;
  if (v < 1 || v > control::kMaxPools || v > control::kMaxGates)
    r.fail(join_key(w, key), fmt::format("must be a {} number 1..{}, got {}", key, control::kMaxPools, v));
  return static_cast<int>(v - 1);
}

// The value of a kind that needs one.
double value_of(const TomlReader& r, const toml::table& t, const E& e, const std::string& w) {
  if (!t.contains("value")) r.fail(join_key(w, "value"), "is missing (a number is required)");
  return e.value;
}

// A device fault or an offtake (the kinds of sim_hal::EventKind).
void read_plant_event(const TomlReader& r, const toml::table& t, const E& e, std::size_t i,
                      const std::string& w, Scenario* s) {
  sim_hal::PlantEvent pe;
  if (!sim_hal::parse_event_kind(e.kind, &pe.kind))
    r.fail(join_key(w, "kind"),
           fmt::format("unknown event kind '{}' (setpoint_step, gate_opening, gate_auto, offtake, "
                       "sensor_stuck, sensor_nan, sensor_spike, sensor_stale, sensor_ok, gate_stall, "
                       "gate_ok, gate_drift, gate_fault, gate_local, gate_remote, hal_hang)",
                       e.kind));
  pe.t_s = e.t_s;
  const bool gate_ev = sim_hal::is_gate_event(pe.kind);
  pe.index = index_of(r, t, e, gate_ev ? "gate" : "pool", w);
  pe.value = e.value;
  // The value of each kind (those of the site's numbers are checked by check_scenario).
  switch (pe.kind) {
    case sim_hal::EventKind::kGateFault:
      if (pe.value != 0.0 && pe.value != 1.0)
        r.fail(
            join_key(w, "value"),
            fmt::format("must be 0 (a reset clears the fault) or 1 (the cause persists), got {}", pe.value));
      break;
    case sim_hal::EventKind::kHalHang:
      if (!(pe.value >= 0.0 && pe.value <= 60.0))
        r.fail(join_key(w, "value"), fmt::format("must be in [0, 60] s of wall time, got {}", pe.value));
      break;
    case sim_hal::EventKind::kGateDrift:
      if (!(std::abs(pe.value) <= 0.1))
        r.fail(join_key(w, "value"),
               fmt::format("must be within +-0.1 m/s (a slipping gate), got {}", pe.value));
      break;
    case sim_hal::EventKind::kOfftake:
    case sim_hal::EventKind::kSensorSpike:
      break;
    default:
      if (t.contains("value")) r.fail(join_key(w, "value"), fmt::format("is not used by {}", e.kind));
  }
  s->plant_events.push_back(pe);
  s->plant_event_at.push_back(i);
}

// events[i]: its kind decides which keys it needs.
void read_event(const TomlReader& r, const toml::array& ev, std::size_t i, Scenario* s) {
  const std::string w = fmt::format("events[{}]", i);
  if (!ev.get(i)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *ev.get(i)->as_table();
  E e;
  read_params(r, &t, w, params_of(kEvent), &e);
  if (e.t_s < 0.0 || e.t_s > s->duration_s)
    r.fail(join_key(w, "t_s"),
           fmt::format("must be within [0, duration_s = {}], got {}", s->duration_s, e.t_s));
  if (e.kind == "setpoint_step") {
    const int pool = index_of(r, t, e, "pool", w);
    s->setpoints.push_back(SetpointEvent{e.t_s, pool, value_of(r, t, e, w)});
    s->setpoint_at.push_back(i);
  } else if (e.kind == "gate_opening" || e.kind == "gate_auto") {
    GateCommandEvent gc;
    gc.t_s = e.t_s;
    gc.gate = index_of(r, t, e, "gate", w);
    if (e.kind == "gate_opening") {
      gc.kind = GateCommandEvent::Kind::kOpening;
      gc.opening_m = value_of(r, t, e, w);
    } else {
      gc.kind = GateCommandEvent::Kind::kAuto;
      if (t.contains("value")) r.fail(join_key(w, "value"), "is not used by gate_auto");
    }
    s->gate_commands.push_back(gc);
    s->gate_command_at.push_back(i);
  } else {
    read_plant_event(r, t, e, i, w, s);
  }
}
}  // namespace

Scenario load_scenario(const std::string& path) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"scenario", "plant", "sensors", "events"}, "");
  Scenario s;
  s.path = path;
  const std::string base = dir_of(path);
  read_params(r, &r.table(root, "scenario", ""), "scenario", params_of(kScenarioKeys), &s, base);
  read_params(r, r.opt_table(root, "plant", ""), "plant", params_of(kPlant), &s, base);
  Sensors se;
  read_params(r, r.opt_table(root, "sensors", ""), "sensors", params_of(kSensors), &se);
  s.sim = se.sim;
  s.sim.seed = static_cast<std::uint64_t>(se.seed);
  if (const toml::array* ev = r.opt_array(root, "events", ""))
    for (std::size_t i = 0; i < ev->size(); ++i) read_event(r, *ev, i, &s);
  return s;
}

std::vector<SectionDoc> scenario_reference() {
  auto section = [](SectionDoc d, const char* what) {
    d.heading = fmt::format("Scenario files (`scenarios/*.toml`, acequia-sim and acequia-sitl): {}", what);
    return d;
  };
  std::vector<SectionDoc> out;
  out.push_back(section(describe_params<S>("scenario",
                                           "What happens to the simulated canal (required). The file has "
                                           "[scenario], [plant], [sensors] and [[events]]; paths are "
                                           "relative to the scenario file.",
                                           params_of(kScenarioKeys)),
                        "`[scenario]`"));
  out.push_back(section(
      describe_params<S>("plant",
                         "Which plant, and how it differs from the site model the controller was designed "
                         "on (optional). The runner's --plant, --hydraulics and --flow-scale win over it.",
                         params_of(kPlant)),
      "`[plant]`"));
  out.push_back(section(
      describe_params<Sensors>(
          "sensors",
          "The simulated level sensors and the canal's step (optional). Checked against the site: "
          "noise_std_m and quantum_m at most 5 % of every pool's sensor range (what a site may declare of "
          "its own sensors), fine_step_s a divisor of the loop's sensor period and fine enough for the "
          "plant's dead times.",
          params_of(kSensors)),
      "`[sensors]`"));
  out.push_back(section(
      describe_params<E>(
          "events",
          "One entry per event, any order. kind decides the keys: setpoint_step needs pool and value (a "
          "step from the pool's operating level to a setpoint within its operating band); gate_opening "
          "needs gate and value (MANUAL at that opening, within the gate's travel); gate_auto needs gate "
          "and takes no value (back to the run's controller); the pool events need pool, the gate events "
          "gate, and value only where it means something: offtake (its input, moving the level at most "
          "0.1 m/s), sensor_spike (within the sensor range), gate_drift (within +-0.1 m/s), gate_fault (0 "
          "or 1), hal_hang (in [0, 60] s); the other kinds refuse it. t_s is within [0, "
          "scenario.duration_s]; pool and gate numbers are 1..8 in the file and must exist in the site.",
          params_of(kEvent)),
      "`[[events]]`"));
  return out;
}

void check_scenario(const Scenario& s, const control::PlantModel& site) {
  auto bad = [&](const std::string& what) { throw ConfigError(fmt::format("{}: {}", s.path, what)); };
  // The key of the i-th event of a list: events[N].value when the scenario came from a file.
  auto value_key = [](const std::vector<std::size_t>& at, std::size_t i, const char* kind, double t_s) {
    return i < at.size() ? fmt::format("events[{}].value", at[i])
                         : fmt::format("{} at t_s = {}: value", kind, t_s);
  };
  // The simulated sensor: no worse than a site may declare its own (5 % of the sensor range).
  for (int p = 0; p < site.n_pools; ++p) {
    const control::Pool& pl = site.pools[us(p)];
    const double most = (pl.sensor_max_m - pl.sensor_min_m) / 20.0;  // 5 %
    if (!(s.sim.noise_std_m <= most))
      bad(fmt::format(
          "sensors.noise_std_m must be in [0, {}] m (5 % of pool {}'s sensor range, as the site's own "
          "sensors), got {}",
          most, p + 1, s.sim.noise_std_m));
    if (!(s.sim.quantum_m <= most))
      bad(fmt::format(
          "sensors.quantum_m must be in [0, {}] m (5 % of pool {}'s sensor range, as the site's own "
          "sensors), got {}",
          most, p + 1, s.sim.quantum_m));
  }
  for (std::size_t i = 0; i < s.setpoints.size(); ++i) {
    const SetpointEvent& e = s.setpoints[i];
    if (e.pool < 0 || e.pool >= site.n_pools)
      bad(fmt::format("setpoint_step at t_s = {}: pool {} does not exist (site has {})", e.t_s, e.pool + 1,
                      site.n_pools));
    // A step from the operating level: the setpoint it gives lies in the pool's operating band.
    const control::Pool& pl = site.pools[us(e.pool)];
    const double lo = pl.band_min_m() - pl.level_op_m, hi = pl.band_max_m() - pl.level_op_m;
    if (!(e.step_m >= lo && e.step_m <= hi))
      bad(fmt::format(
          "{} must be in [{:.6g}, {:.6g}] m (a step from pool {}'s operating level {} m to a setpoint "
          "within its operating band [{}, {}] m), got {}",
          value_key(s.setpoint_at, i, "setpoint_step", e.t_s), lo, hi, e.pool + 1, pl.level_op_m,
          pl.band_min_m(), pl.band_max_m(), e.step_m));
  }
  for (std::size_t i = 0; i < s.gate_commands.size(); ++i) {
    const GateCommandEvent& e = s.gate_commands[i];
    const char* what = e.kind == GateCommandEvent::Kind::kOpening ? "gate_opening" : "gate_auto";
    if (e.gate < 0 || e.gate >= site.n_gates)
      bad(fmt::format("{} at t_s = {}: gate {} does not exist (site has {})", what, e.t_s, e.gate + 1,
                      site.n_gates));
    const control::Gate& g = site.gates[us(e.gate)];
    if (e.kind == GateCommandEvent::Kind::kOpening &&
        !(e.opening_m >= g.min_opening_m && e.opening_m <= g.max_opening_m))
      bad(fmt::format("{}: gate_opening at t_s = {}: {} m is outside gate {}'s travel [{}, {}] m",
                      value_key(s.gate_command_at, i, "gate_opening", e.t_s), e.t_s, e.opening_m, e.gate + 1,
                      g.min_opening_m, g.max_opening_m));
  }
  for (std::size_t i = 0; i < s.plant_events.size(); ++i) {
    const sim_hal::PlantEvent& e = s.plant_events[i];
    const bool gate_ev = sim_hal::is_gate_event(e.kind);
    const int n = gate_ev ? site.n_gates : site.n_pools;
    if (e.index < 0 || e.index >= n)
      bad(fmt::format("{} at t_s = {}: {} {} does not exist (site has {})", sim_hal::event_kind_name(e.kind),
                      e.t_s, gate_ev ? "gate" : "pool", e.index + 1, n));
    const std::string key = value_key(s.plant_event_at, i, sim_hal::event_kind_name(e.kind), e.t_s);
    if (e.kind == sim_hal::EventKind::kOfftake) {
      const control::Pool& pl = site.pools[us(e.index)];
      if (!pl.has_offtake)
        bad(fmt::format("offtake at t_s = {}: pool {} has no offtake in the site model", e.t_s, e.index + 1));
      // In the site's units: the offtake lowers an uncontrolled level at b1 x value m/s. No offtake
      // (nor a return flow) moves a canal level faster than 0.1 m/s, the most supervision.
      // level_max_rate_m_s may be (a drain that empties a pool in seconds is within it: the test of
      // the hydraulic plant running dry, cli_sim_plant_refusal, is 0.064 m/s).
      // (An offtake element of a jump only, b1 = 0: the jump b0 x value within the sensor range.)
      const double most = pl.offtake.b1 != 0.0
                              ? 0.1 / std::abs(pl.offtake.b1)
                              : (pl.sensor_max_m - pl.sensor_min_m) / std::abs(pl.offtake.b0);
      if (!(std::abs(e.value) <= most))
        bad(fmt::format(
            "{} must be within +-{:.6g} (pool {}'s offtake element moves its level at b1 x value = {} "
            "m/s; at most 0.1 m/s), got {}",
            key, most, e.index + 1, pl.offtake.b1 * e.value, e.value));
    }
    if (e.kind == sim_hal::EventKind::kSensorSpike) {
      const control::Pool& pl = site.pools[us(e.index)];
      const double span = pl.sensor_max_m - pl.sensor_min_m;
      if (!(std::abs(e.value) <= span))
        bad(fmt::format("{} must be within +-{} m (pool {}'s sensor range), got {}", key, span, e.index + 1,
                        e.value));
    }
  }
}

formats::PlantSpec Scenario::plant_spec(const std::string& site) const {
  formats::PlantSpec p;
  p.kind = plant_kind;
  p.hydraulics_path = hydraulics_path;
  if (p.hydraulics_path.empty() && !site.empty()) p.hydraulics_path = formats::default_hydraulics_path(site);
  p.flow_scale = flow_scale;
  p.gain_scale = gain_scale;
  p.delay_scale = delay_scale;
  return p;
}

std::string check_scenario_timing(const Scenario& s, const control::PlantModel& site,
                                  double sensor_period_s) {
  const double h = s.sim.fine_step_s;
  std::string why;
  const control::PlantModel plant = control::perturbed(site, s.gain_scale, s.delay_scale);
  if (!control::check_period(plant, h, control::kMaxHistoryFine, "sensors.fine_step_s", &why)) return why;
  const double ratio = sensor_period_s / h;
  const long per_sensor = std::lround(ratio);
  if (per_sensor < 1 || std::abs(ratio - static_cast<double>(per_sensor)) > 1e-9)
    return fmt::format("sensors.fine_step_s = {} must divide the sensor period {} s", h, sensor_period_s);
  return {};
}

}  // namespace acequia::formats
