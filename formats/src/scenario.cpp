#include "acequia/formats/scenario.hpp"

#include <fmt/format.h>

#include <cmath>

#include "acequia/formats/toml_util.hpp"
#include "acequia/control/discretize.hpp"

namespace acequia::formats {
namespace {
using formats::ConfigError;
using formats::dir_of;
using formats::join_key;
using formats::resolve;
using formats::TomlReader;
std::size_t us(long i) {
  return static_cast<std::size_t>(i);
}
// A pool or gate number (1-based in the file) as a 0-based index, never truncated: anything outside
// 1..capacity is refused here (the site's own count is checked by check_scenario).
int index_of(const TomlReader& r, const toml::table& t, const char* key, const std::string& where) {
  const long v = r.integer(t, key, where);
  if (v < 1 || v > control::kMaxPools || v > control::kMaxGates)
    r.fail(join_key(where, key),
           fmt::format("must be a {} number 1..{}, got {}", key, control::kMaxPools, v));
  return static_cast<int>(v - 1);
}
}  // namespace

Scenario load_scenario(const std::string& path) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"scenario", "plant", "sensors", "events"}, "");
  Scenario s;
  s.path = path;
  const toml::table& sc = r.table(root, "scenario", "");
  r.allowed(sc, {"name", "description", "duration_s", "site"}, "scenario");
  s.name = r.string(sc, "name", "scenario");
  s.description = r.string_or(sc, "description", "scenario", "");
  s.duration_s = r.number(sc, "duration_s", "scenario");
  if (!(s.duration_s > 0.0) || s.duration_s > 7 * 86400.0)
    r.fail("scenario.duration_s", fmt::format("must be in (0, 604800] s, got {}", s.duration_s));
  const std::string site = r.string_or(sc, "site", "scenario", "");
  if (!site.empty()) s.site_path = resolve(dir_of(path), site);
  if (const toml::table* pl = r.opt_table(root, "plant", "")) {
    r.allowed(*pl, {"kind", "hydraulics", "flow_scale", "gain_scale", "delay_scale"}, "plant");
    const std::string kind = r.string_or(*pl, "kind", "plant", "linear");
    if (!sim_hal::parse_plant_kind(kind, &s.plant_kind))
      r.fail("plant.kind", fmt::format("must be one of {}, got '{}'", sim_hal::plant_kind_names(), kind));
    const std::string hyd = r.string_or(*pl, "hydraulics", "plant", "");
    if (!hyd.empty()) s.hydraulics_path = resolve(dir_of(path), hyd);
    s.flow_scale = r.number_or(*pl, "flow_scale", "plant", 1.0);
    if (!(s.flow_scale > 0.0 && s.flow_scale <= 3.0))
      r.fail("plant.flow_scale", fmt::format("must be in (0, 3], got {}", s.flow_scale));
    s.gain_scale = r.number_or(*pl, "gain_scale", "plant", 1.0);
    s.delay_scale = r.number_or(*pl, "delay_scale", "plant", 1.0);
    // A model mismatch (the robustness cases scale by 1.3 and 1.2): a tenth to ten times the site's.
    if (!(s.gain_scale >= 0.1 && s.gain_scale <= 10.0))
      r.fail("plant.gain_scale",
             fmt::format("must be in [0.1, 10] (a mismatch of the site's gains), got {}", s.gain_scale));
    if (!(s.delay_scale >= 0.1 && s.delay_scale <= 10.0))
      r.fail(
          "plant.delay_scale",
          fmt::format("must be in [0.1, 10] (a mismatch of the site's dead times), got {}", s.delay_scale));
  }
  if (const toml::table* se = r.opt_table(root, "sensors", "")) {
    r.allowed(*se, {"noise_std_m", "quantum_m", "seed", "fine_step_s"}, "sensors");
    s.sim.noise_std_m = r.number_or(*se, "noise_std_m", "sensors", 0.0);
    s.sim.quantum_m = r.number_or(*se, "quantum_m", "sensors", 0.0);
    s.sim.seed = static_cast<std::uint64_t>(r.integer_or(*se, "seed", "sensors", 1));
    s.sim.fine_step_s = r.number_or(*se, "fine_step_s", "sensors", 0.1);
    if (s.sim.noise_std_m < 0.0)
      r.fail("sensors.noise_std_m", fmt::format("must be >= 0, got {}", s.sim.noise_std_m));
    if (s.sim.quantum_m < 0.0)
      r.fail("sensors.quantum_m", fmt::format("must be >= 0, got {}", s.sim.quantum_m));
    if (!(s.sim.fine_step_s > 0.0) || s.sim.fine_step_s > 1.0)
      r.fail("sensors.fine_step_s", fmt::format("must be in (0, 1] s, got {}", s.sim.fine_step_s));
  }
  if (const toml::array* ev = r.opt_array(root, "events", "")) {
    for (std::size_t i = 0; i < ev->size(); ++i) {
      const std::string w = fmt::format("events[{}]", i);
      if (!ev->get(i)->is_table()) r.fail(w, "must be a table");
      const toml::table& t = *ev->get(i)->as_table();
      r.allowed(t, {"t_s", "kind", "pool", "gate", "value"}, w);
      const double ts = r.number(t, "t_s", w);
      if (ts < 0.0 || ts > s.duration_s)
        r.fail(join_key(w, "t_s"),
               fmt::format("must be within [0, duration_s = {}], got {}", s.duration_s, ts));
      const std::string kind = r.string(t, "kind", w);
      if (kind == "setpoint_step") {
        s.setpoints.push_back(SetpointEvent{ts, index_of(r, t, "pool", w), r.number(t, "value", w)});
        s.setpoint_at.push_back(i);
        continue;
      }
      if (kind == "gate_opening" || kind == "gate_auto") {
        GateCommandEvent gc;
        gc.t_s = ts;
        gc.gate = index_of(r, t, "gate", w);
        if (kind == "gate_opening") {
          gc.kind = GateCommandEvent::Kind::kOpening;
          gc.opening_m = r.number(t, "value", w);
        } else {
          gc.kind = GateCommandEvent::Kind::kAuto;
          if (t.contains("value")) r.fail(join_key(w, "value"), "is not used by gate_auto");
        }
        s.gate_commands.push_back(gc);
        s.gate_command_at.push_back(i);
        continue;
      }
      sim_hal::PlantEvent pe;
      if (!sim_hal::parse_event_kind(kind, &pe.kind))
        r.fail(join_key(w, "kind"),
               fmt::format("unknown event kind '{}' (setpoint_step, gate_opening, gate_auto, offtake, "
                           "sensor_stuck, sensor_nan, sensor_spike, sensor_stale, sensor_ok, gate_stall, "
                           "gate_ok, gate_drift, gate_fault, gate_local, gate_remote, hal_hang)",
                           kind));
      pe.t_s = ts;
      const bool gate_ev = sim_hal::is_gate_event(pe.kind);
      pe.index = index_of(r, t, gate_ev ? "gate" : "pool", w);
      pe.value = r.number_or(t, "value", w, 0.0);
      // The value of each kind (those of the site's numbers are checked by check_scenario).
      switch (pe.kind) {
        case sim_hal::EventKind::kGateFault:
          if (pe.value != 0.0 && pe.value != 1.0)
            r.fail(join_key(w, "value"),
                   fmt::format("must be 0 (a reset clears the fault) or 1 (the cause persists), got {}",
                               pe.value));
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
          if (t.contains("value")) r.fail(join_key(w, "value"), fmt::format("is not used by {}", kind));
      }
      s.plant_events.push_back(pe);
      s.plant_event_at.push_back(i);
    }
  }
  return s;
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
