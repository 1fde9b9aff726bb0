#include "acequia/config/site.hpp"

#include <fmt/format.h>
#include <openssl/evp.h>

#include <cmath>
#include <limits>

#include "acequia/config/toml_util.hpp"

namespace acequia::config {
namespace {
using control::kMaxElementsPerPool;
using control::kMaxGates;
using control::kMaxPools;
std::size_t us(long i) {
  return static_cast<std::size_t>(i);
}

control::Element read_element(const TomlReader& r, const toml::table& t, const std::string& where,
                              int n_gates, bool offtake) {
  if (offtake)
    r.allowed(t, {"b0", "b1", "a", "tau_s"}, where);
  else
    r.allowed(t, {"gate", "b0", "b1", "a", "tau_s"}, where);
  control::Element e;
  if (!offtake) {
    const long g = r.integer(t, "gate", where);
    if (g < 1 || g > n_gates)
      r.fail(join_key(where, "gate"), fmt::format("must be a gate number 1..{}, got {}", n_gates, g));
    e.gate = static_cast<int>(g - 1);
  } else {
    e.gate = -1;
  }
  e.b0 = r.number_or(t, "b0", where, 0.0);
  e.b1 = r.number(t, "b1", where);
  e.a = r.number_or(t, "a", where, 0.0);
  e.tau_s = r.number_or(t, "tau_s", where, 0.0);
  if (e.a < 0.0)
    r.fail(join_key(where, "a"), fmt::format("must be >= 0 (a stable pole or an integrator), got {}", e.a));
  if (e.tau_s < 0.0) r.fail(join_key(where, "tau_s"), fmt::format("must be >= 0, got {}", e.tau_s));
  if (e.tau_s > 3600.0) r.fail(join_key(where, "tau_s"), fmt::format("must be <= 3600 s, got {}", e.tau_s));
  if (e.b0 == 0.0 && e.b1 == 0.0) r.fail(where, "has zero gain (b0 = b1 = 0)");
  if (e.b0 != 0.0 && e.tau_s == 0.0)
    r.fail(join_key(where, "b0"), "needs a dead time: a feed-through with tau_s = 0 is not supported");
  return e;
}
}  // namespace

control::PlantModel load_site(const std::string& path) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"site", "gates", "pools"}, "");
  control::PlantModel m;
  const toml::table& site = r.table(root, "site", "");
  r.allowed(site, {"name", "description"}, "site");
  m.site_name = r.string(site, "name", "site");
  const toml::array& gates = r.array(root, "gates", "");
  const toml::array& pools = r.array(root, "pools", "");
  if (gates.empty() || gates.size() > us(kMaxGates))
    r.fail("gates", fmt::format("must list 1..{} gates, got {}", kMaxGates, gates.size()));
  if (pools.empty() || pools.size() > us(kMaxPools))
    r.fail("pools", fmt::format("must list 1..{} pools, got {}", kMaxPools, pools.size()));
  m.n_gates = static_cast<int>(gates.size());
  m.n_pools = static_cast<int>(pools.size());
  for (std::size_t g = 0; g < gates.size(); ++g) {
    const std::string w = fmt::format("gates[{}]", g);
    if (!gates.get(g)->is_table()) r.fail(w, "must be a table");
    const toml::table& t = *gates.get(g)->as_table();
    r.allowed(t, {"name", "opening_op_m", "min_opening_m", "max_opening_m", "max_rate_m_s"}, w);
    control::Gate& gt = m.gates[g];
    gt.name = r.string_or(t, "name", w, fmt::format("gate-{}", g + 1));
    gt.opening_op_m = r.number(t, "opening_op_m", w);
    gt.min_opening_m = r.number(t, "min_opening_m", w);
    gt.max_opening_m = r.number(t, "max_opening_m", w);
    gt.max_rate_m_s = r.number(t, "max_rate_m_s", w);
    if (gt.min_opening_m < 0.0)
      r.fail(join_key(w, "min_opening_m"), fmt::format("must be >= 0, got {}", gt.min_opening_m));
    if (!(gt.max_opening_m > gt.min_opening_m))
      r.fail(join_key(w, "max_opening_m"),
             fmt::format("must be > min_opening_m = {}, got {}", gt.min_opening_m, gt.max_opening_m));
    if (gt.opening_op_m < gt.min_opening_m || gt.opening_op_m > gt.max_opening_m)
      r.fail(join_key(w, "opening_op_m"), fmt::format("must lie within [{}, {}], got {}", gt.min_opening_m,
                                                      gt.max_opening_m, gt.opening_op_m));
    if (!(gt.max_rate_m_s > 0.0))
      r.fail(join_key(w, "max_rate_m_s"), fmt::format("must be > 0, got {}", gt.max_rate_m_s));
  }
  for (std::size_t p = 0; p < pools.size(); ++p) {
    const std::string w = fmt::format("pools[{}]", p);
    if (!pools.get(p)->is_table()) r.fail(w, "must be a table");
    const toml::table& t = *pools.get(p)->as_table();
    r.allowed(t, {"name", "level_op_m", "sensor_min_m", "sensor_max_m", "elements", "offtake"}, w);
    control::Pool& pl = m.pools[p];
    pl.name = r.string_or(t, "name", w, fmt::format("pool-{}", p + 1));
    pl.level_op_m = r.number(t, "level_op_m", w);
    pl.sensor_min_m = r.number(t, "sensor_min_m", w);
    pl.sensor_max_m = r.number(t, "sensor_max_m", w);
    if (!(pl.sensor_max_m > pl.sensor_min_m))
      r.fail(join_key(w, "sensor_max_m"),
             fmt::format("must be > sensor_min_m = {}, got {}", pl.sensor_min_m, pl.sensor_max_m));
    if (pl.level_op_m <= pl.sensor_min_m || pl.level_op_m >= pl.sensor_max_m)
      r.fail(join_key(w, "level_op_m"), fmt::format("must lie inside the sensor range ({}, {}), got {}",
                                                    pl.sensor_min_m, pl.sensor_max_m, pl.level_op_m));
    const toml::array& els = r.array(t, "elements", w);
    if (els.empty() || els.size() > us(kMaxElementsPerPool))
      r.fail(join_key(w, "elements"),
             fmt::format("must list 1..{} elements, got {}", kMaxElementsPerPool, els.size()));
    pl.n_elements = static_cast<int>(els.size());
    for (std::size_t i = 0; i < els.size(); ++i) {
      const std::string we = fmt::format("{}.elements[{}]", w, i);
      if (!els.get(i)->is_table()) r.fail(we, "must be a table");
      pl.elements[i] = read_element(r, *els.get(i)->as_table(), we, m.n_gates, false);
      for (std::size_t j = 0; j < i; ++j)
        if (pl.elements[j].gate == pl.elements[i].gate)
          r.fail(join_key(we, "gate"),
                 fmt::format("gate {} is already listed for this pool", pl.elements[i].gate + 1));
    }
    if (const toml::table* o = r.opt_table(t, "offtake", w)) {
      pl.has_offtake = true;
      pl.offtake = read_element(r, *o, join_key(w, "offtake"), m.n_gates, true);
    }
  }
  // Every gate must act on some level, or the controller cannot use it.
  for (int g = 0; g < m.n_gates; ++g) {
    bool used = false;
    for (int p = 0; p < m.n_pools; ++p)
      for (int i = 0; i < m.pools[us(p)].n_elements; ++i)
        used = used || m.pools[us(p)].elements[us(i)].gate == g;
    if (!used) r.fail(fmt::format("gates[{}]", g), "acts on no pool (no element names it)");
  }
  return m;
}

control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"design", "gpc", "observer", "pi"}, "");
  control::DesignSettings s;
  const int np = site.n_pools, ng = site.n_gates;
  const toml::table& d = r.table(root, "design", "");
  r.allowed(d, {"name", "description", "ts_s", "sensor_period_s"}, "design");
  s.name = r.string(d, "name", "design");
  s.ts_s = r.number_or(d, "ts_s", "design", 10.0);
  s.sensor_period_s = r.number_or(d, "sensor_period_s", "design", 1.0);
  if (!(s.ts_s > 0.0)) r.fail("design.ts_s", fmt::format("must be > 0, got {}", s.ts_s));
  if (!(s.sensor_period_s > 0.0) || s.sensor_period_s > s.ts_s)
    r.fail("design.sensor_period_s",
           fmt::format("must be in (0, ts_s = {}], got {}", s.ts_s, s.sensor_period_s));
  const double ratio = s.ts_s / s.sensor_period_s;
  if (std::abs(ratio - std::round(ratio)) > 1e-9)
    r.fail("design.sensor_period_s",
           fmt::format("must divide ts_s = {} exactly, got {}", s.ts_s, s.sensor_period_s));

  // Missing per-pool/per-gate arrays take the paper's values (def): N = 15, delta = 1111,
  // lambda = 4444, observer poles (s+0.8)^3. The paper's complete settings (N = 15/15/40,
  // (s+1)^3 on pool 3) are in deploy/sites/pac-upc/controller-paper.toml.
  auto per = [&](const toml::table& t, const char* key, const std::string& w, int n, auto check,
                 double def = std::numeric_limits<double>::quiet_NaN()) {
    if (!t.contains(key) && !std::isnan(def)) return std::vector<double>(static_cast<std::size_t>(n), def);
    const std::vector<double> v = r.numbers(t, key, w);
    if (static_cast<int>(v.size()) != n)
      r.fail(join_key(w, key), fmt::format("must have {} entries (one per {}), got {}", n,
                                           n == np ? "pool" : "gate", v.size()));
    for (std::size_t i = 0; i < v.size(); ++i) check(v[i], fmt::format("{}[{}]", join_key(w, key), i));
    return v;
  };
  auto positive = [&](double v, const std::string& k) {
    if (!(v > 0.0)) r.fail(k, fmt::format("must be > 0, got {}", v));
  };
  auto horizon = [&](double v, const std::string& k) {
    if (v != std::floor(v) || v < 1 || v > control::kMaxHorizon)
      r.fail(k, fmt::format("must be a whole number of samples in 1..{}, got {}", control::kMaxHorizon, v));
  };
  auto nonneg = [&](double v, const std::string& k) {
    if (v < 0.0) r.fail(k, fmt::format("must be >= 0, got {}", v));
  };

  static const toml::table kEmpty;
  const toml::table* gpc_p = r.opt_table(root, "gpc", "");
  const toml::table& gpc = gpc_p != nullptr ? *gpc_p : kEmpty;
  r.allowed(gpc, {"horizon", "control_horizon", "delta", "lambda"}, "gpc");
  auto hz = per(gpc, "horizon", "gpc", np, horizon, 15.0);
  auto chz = per(gpc, "control_horizon", "gpc", ng, horizon, 15.0);
  auto delta = per(gpc, "delta", "gpc", np, positive, 1111.0);
  auto lambda = per(gpc, "lambda", "gpc", ng, positive, 4444.0);
  for (int p = 0; p < np; ++p) {
    s.horizon[us(p)] = static_cast<int>(hz[us(p)]);
    s.delta[us(p)] = delta[us(p)];
  }
  for (int g = 0; g < ng; ++g) {
    s.control_horizon[us(g)] = static_cast<int>(chz[us(g)]);
    s.lambda[us(g)] = lambda[us(g)];
  }

  const toml::table* obs_p = r.opt_table(root, "observer", "");
  const toml::table& obs = obs_p != nullptr ? *obs_p : kEmpty;
  r.allowed(obs, {"poles_rad_s", "residual_pole_rad_s", "estimate_lpf_tau_s"}, "observer");
  const toml::array* poles_p = r.opt_array(obs, "poles_rad_s", "observer");
  if (poles_p == nullptr)
    for (int p = 0; p < np; ++p) s.obs_poles[us(p)] = {-0.8, -0.8, -0.8};
  if (poles_p != nullptr && static_cast<int>(poles_p->size()) != np)
    r.fail("observer.poles_rad_s",
           fmt::format("must have {} entries (three poles per pool), got {}", np, poles_p->size()));
  for (int p = 0; poles_p != nullptr && p < np; ++p) {
    const toml::array& poles = *poles_p;
    const std::string k = fmt::format("observer.poles_rad_s[{}]", p);
    const toml::node* n = poles.get(us(p));
    if (!n->is_array() || n->as_array()->size() != 3) r.fail(k, "must be an array of three poles (rad/s)");
    for (std::size_t i = 0; i < 3; ++i) {
      const double v = r.number_at(*n->as_array(), i, k);
      if (!(v < 0.0))
        r.fail(fmt::format("{}[{}]", k, i), fmt::format("must be < 0 (a stable real pole), got {}", v));
      s.obs_poles[us(p)][i] = v;
    }
  }
  if (obs.contains("residual_pole_rad_s")) {
    auto rp = per(obs, "residual_pole_rad_s", "observer", np, nonneg);
    for (int p = 0; p < np; ++p) s.residual_pole[us(p)] = rp[us(p)];
  }
  s.estimate_lpf_tau_s = r.number_or(obs, "estimate_lpf_tau_s", "observer", 60.0);
  if (s.estimate_lpf_tau_s < 0.0)
    r.fail("observer.estimate_lpf_tau_s",
           fmt::format("must be >= 0 (0: no filter), got {}", s.estimate_lpf_tau_s));

  const toml::table& pi = r.table(root, "pi", "");
  r.allowed(pi, {"gate", "itse_step_m", "sim_step_s", "robust_gain_scale", "robust_delay_scale"}, "pi");
  auto gate = per(pi, "gate", "pi", np, [&](double v, const std::string& k) {
    if (v != std::floor(v) || v < 1 || v > ng)
      r.fail(k, fmt::format("must be a gate number 1..{}, got {}", ng, v));
  });
  auto step = per(pi, "itse_step_m", "pi", np, [&](double v, const std::string& k) {
    if (v == 0.0 || std::abs(v) > 1.0) r.fail(k, fmt::format("must be non-zero and within +-1 m, got {}", v));
  });
  for (int p = 0; p < np; ++p) {
    s.pi_gate[us(p)] = static_cast<int>(gate[us(p)]) - 1;
    s.pi_step_m[us(p)] = step[us(p)];
  }
  s.pi_sim_step_s = r.number_or(pi, "sim_step_s", "pi", 1.0);
  s.pi_robust_gain_scale = r.number_or(pi, "robust_gain_scale", "pi", 1.0);
  s.pi_robust_delay_scale = r.number_or(pi, "robust_delay_scale", "pi", 1.0);
  if (s.pi_robust_gain_scale < 1.0 || s.pi_robust_gain_scale > 3.0)
    r.fail("pi.robust_gain_scale", fmt::format("must be in [1, 3], got {}", s.pi_robust_gain_scale));
  if (s.pi_robust_delay_scale < 1.0 || s.pi_robust_delay_scale > 3.0)
    r.fail("pi.robust_delay_scale", fmt::format("must be in [1, 3], got {}", s.pi_robust_delay_scale));
  if (!(s.pi_sim_step_s > 0.0) || s.pi_sim_step_s > s.ts_s)
    r.fail("pi.sim_step_s", fmt::format("must be in (0, ts_s], got {}", s.pi_sim_step_s));
  return s;
}

std::string model_hash(const control::PlantModel& m) {
  std::string c = fmt::format("acequia-model-v1;pools={};gates={};", m.n_pools, m.n_gates);
  for (int p = 0; p < m.n_pools; ++p) {
    const auto& pl = m.pools[us(p)];
    for (int i = 0; i < pl.n_elements; ++i) {
      const auto& e = pl.elements[us(i)];
      c += fmt::format("p{}e{}:g={},b0={:.17g},b1={:.17g},a={:.17g},tau={:.17g};", p, i, e.gate, e.b0, e.b1,
                       e.a, e.tau_s);
    }
  }
  for (int g = 0; g < m.n_gates; ++g) {
    const auto& gt = m.gates[us(g)];
    c += fmt::format("g{}:op={:.17g},min={:.17g},max={:.17g},rate={:.17g};", g, gt.opening_op_m,
                     gt.min_opening_m, gt.max_opening_m, gt.max_rate_m_s);
  }
  unsigned char md[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  EVP_Digest(c.data(), c.size(), md, &len, EVP_sha256(), nullptr);
  std::string hex = "sha256:";
  for (unsigned int i = 0; i < len; ++i) hex += fmt::format("{:02x}", md[i]);
  return hex;
}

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
    r.allowed(*pl, {"gain_scale", "delay_scale"}, "plant");
    s.gain_scale = r.number_or(*pl, "gain_scale", "plant", 1.0);
    s.delay_scale = r.number_or(*pl, "delay_scale", "plant", 1.0);
    if (!(s.gain_scale > 0.0)) r.fail("plant.gain_scale", fmt::format("must be > 0, got {}", s.gain_scale));
    if (!(s.delay_scale > 0.0))
      r.fail("plant.delay_scale", fmt::format("must be > 0, got {}", s.delay_scale));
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
        s.setpoints.push_back(
            SetpointEvent{ts, static_cast<int>(r.integer(t, "pool", w)) - 1, r.number(t, "value", w)});
        continue;
      }
      sim_hal::PlantEvent pe;
      if (!sim_hal::parse_event_kind(kind, &pe.kind))
        r.fail(join_key(w, "kind"),
               fmt::format("unknown event kind '{}' (setpoint_step, offtake, sensor_stuck, sensor_nan, "
                           "sensor_spike, sensor_stale, sensor_ok, gate_stall, gate_ok, gate_drift, "
                           "gate_fault, gate_local, gate_remote)",
                           kind));
      pe.t_s = ts;
      const bool gate_ev = sim_hal::is_gate_event(pe.kind);
      pe.index = static_cast<int>(r.integer(t, gate_ev ? "gate" : "pool", w)) - 1;
      pe.value = r.number_or(t, "value", w, 0.0);
      s.plant_events.push_back(pe);
    }
  }
  return s;
}

void check_scenario(const Scenario& s, const control::PlantModel& site) {
  auto bad = [&](const std::string& what) { throw ConfigError(fmt::format("{}: {}", s.path, what)); };
  for (const auto& e : s.setpoints)
    if (e.pool < 0 || e.pool >= site.n_pools)
      bad(fmt::format("setpoint_step at t_s = {}: pool {} does not exist (site has {})", e.t_s, e.pool + 1,
                      site.n_pools));
  for (const auto& e : s.plant_events) {
    const bool gate_ev = sim_hal::is_gate_event(e.kind);
    const int n = gate_ev ? site.n_gates : site.n_pools;
    if (e.index < 0 || e.index >= n)
      bad(fmt::format("{} at t_s = {}: {} {} does not exist (site has {})", sim_hal::event_kind_name(e.kind),
                      e.t_s, gate_ev ? "gate" : "pool", e.index + 1, n));
    if (e.kind == sim_hal::EventKind::kOfftake && !site.pools[us(e.index)].has_offtake)
      bad(fmt::format("offtake at t_s = {}: pool {} has no offtake in the site model", e.t_s, e.index + 1));
  }
}

}  // namespace acequia::config
