#include "acequia/formats/site.hpp"

#include <fmt/format.h>

#include <cmath>
#include <limits>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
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

void read_gate(const TomlReader& r, const toml::array& gates, std::size_t g, control::Gate& gt) {
  const std::string w = fmt::format("gates[{}]", g);
  if (!gates.get(g)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *gates.get(g)->as_table();
  r.allowed(t, {"name", "opening_op_m", "min_opening_m", "max_opening_m", "max_rate_m_s"}, w);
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

// The elements of pools[p] (`w`), on the site's n_gates gates.
void read_elements(const TomlReader& r, const toml::table& t, const std::string& w, int n_gates,
                   control::Pool& pl) {
  const toml::array& els = r.array(t, "elements", w);
  if (els.empty() || els.size() > us(kMaxElementsPerPool))
    r.fail(join_key(w, "elements"),
           fmt::format("must list 1..{} elements, got {}", kMaxElementsPerPool, els.size()));
  pl.n_elements = static_cast<int>(els.size());
  for (std::size_t i = 0; i < els.size(); ++i) {
    const std::string we = fmt::format("{}.elements[{}]", w, i);
    if (!els.get(i)->is_table()) r.fail(we, "must be a table");
    pl.elements[i] = read_element(r, *els.get(i)->as_table(), we, n_gates, false);
    // A gate may act on a pool through two elements with different poles: the second is a second time
    // scale of the same answer (the identifier's slow tail of a level that answers through another
    // pool). Two with one pole are one element.
    int seen = 0;
    for (std::size_t j = 0; j < i; ++j) {
      if (pl.elements[j].gate != pl.elements[i].gate) continue;
      if (++seen >= 2)
        r.fail(join_key(we, "gate"),
               fmt::format("gate {} is already listed twice for this pool (at most two elements per gate: "
                           "two time scales)",
                           pl.elements[i].gate + 1));
      else if (pl.elements[j].a == pl.elements[i].a)
        r.fail(join_key(we, "a"),
               fmt::format("gate {} is already listed for this pool with the same pole a = {}: two elements "
                           "of one gate must differ in their pole (a second time scale), or be one element",
                           pl.elements[i].gate + 1, pl.elements[i].a));
    }
  }
}

void read_pool(const TomlReader& r, const toml::array& pools, std::size_t p, int n_gates, control::Pool& pl) {
  const std::string w = fmt::format("pools[{}]", p);
  if (!pools.get(p)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *pools.get(p)->as_table();
  r.allowed(t,
            {"name", "level_op_m", "sensor_min_m", "sensor_max_m", "level_min_m", "level_max_m",
             "sensor_noise_std_m", "sensor_quantum_m", "elements", "offtake"},
            w);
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
  // The operating band: every setpoint lies in it (docs/OPERATIONS.md). Inside the sensor range, the
  // operating level inside it; by default the sensor range less 10 % of its span at each end (at most
  // half the room between the operating level and that end: the default always holds it).
  pl.level_min_m = r.number_or(t, "level_min_m", w, control::default_band_min_m(pl));
  pl.level_max_m = r.number_or(t, "level_max_m", w, control::default_band_max_m(pl));
  if (pl.level_min_m <= pl.sensor_min_m || pl.level_min_m >= pl.sensor_max_m)
    r.fail(join_key(w, "level_min_m"), fmt::format("must lie inside the sensor range ({}, {}), got {}",
                                                   pl.sensor_min_m, pl.sensor_max_m, pl.level_min_m));
  if (pl.level_max_m <= pl.level_min_m || pl.level_max_m >= pl.sensor_max_m)
    r.fail(join_key(w, "level_max_m"),
           fmt::format("must lie in (level_min_m = {}, sensor_max_m = {}), got {}", pl.level_min_m,
                       pl.sensor_max_m, pl.level_max_m));
  if (pl.level_op_m < pl.level_min_m || pl.level_op_m > pl.level_max_m)
    r.fail(join_key(w, "level_op_m"),
           fmt::format("must lie in the operating band [level_min_m = {}, level_max_m = {}], got {}",
                       pl.level_min_m, pl.level_max_m, pl.level_op_m));
  // The declared sensor: noise and quantum size the supervision allowances (docs/SAFETY.md).
  pl.sensor_noise_std_m = r.number_or(t, "sensor_noise_std_m", w, 0.0);
  pl.sensor_quantum_m = r.number_or(t, "sensor_quantum_m", w, 0.0);
  const double span = pl.sensor_max_m - pl.sensor_min_m;
  if (pl.sensor_noise_std_m < 0.0 || pl.sensor_noise_std_m > 0.05 * span)
    r.fail(join_key(w, "sensor_noise_std_m"),
           fmt::format("must be in [0, {}] m (5 % of the sensor range), got {}", 0.05 * span,
                       pl.sensor_noise_std_m));
  if (pl.sensor_quantum_m < 0.0 || pl.sensor_quantum_m > 0.05 * span)
    r.fail(join_key(w, "sensor_quantum_m"),
           fmt::format("must be in [0, {}] m (5 % of the sensor range), got {}", 0.05 * span,
                       pl.sensor_quantum_m));
  read_elements(r, t, w, n_gates, pl);
  if (const toml::table* o = r.opt_table(t, "offtake", w)) {
    pl.has_offtake = true;
    pl.offtake = read_element(r, *o, join_key(w, "offtake"), n_gates, true);
  }
}
}  // namespace

control::PlantModel load_site(const std::string& path) {
  return parse_site(path, read_file(path));
}

control::PlantModel parse_site(const std::string& path, std::string_view text) {
  TomlReader r(path, text);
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
  for (std::size_t g = 0; g < gates.size(); ++g) read_gate(r, gates, g, m.gates[g]);
  for (std::size_t p = 0; p < pools.size(); ++p) read_pool(r, pools, p, m.n_gates, m.pools[p]);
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
  return "sha256:" + sha256_hex(c);
}

}  // namespace acequia::formats
