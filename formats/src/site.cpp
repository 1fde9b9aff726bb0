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

// ---- the descriptor tables (docs/CONFIG.md is generated from them); rules between keys are code ----

struct SiteHeader {
  std::string name, description;
};
const Param<SiteHeader> kSiteHeader[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the site's name (messages; a gains file records the site it was designed for)",
     .string = [](SiteHeader& h) -> std::string& { return h.name; },
     .required = true},
    {.key = "description",
     .type = ParamType::kString,
     .doc = "free text (the identifier carries it into the site files it writes)",
     .string = [](SiteHeader& h) -> std::string& { return h.description; }},
};

using control::Gate;
const Param<Gate> kGate[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the gate's name (logs, operator interface)",
     .string = [](Gate& g) -> std::string& { return g.name; },
     .default_text = "\"gate-N\" (N: its place in the list, from 1)"},
    {.key = "opening_op_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "the operating opening (absolute): the elements act on deviations from it; within "
            "[min_opening_m, max_opening_m]",
     .real = [](Gate& g) -> double& { return g.opening_op_m; },
     .required = true},
    {.key = "min_opening_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "the travel's lower limit (absolute)",
     .real = [](Gate& g) -> double& { return g.min_opening_m; },
     .required = true},
    {.key = "max_opening_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "the travel's upper limit (absolute); more than min_opening_m",
     .real = [](Gate& g) -> double& { return g.max_opening_m; },
     .required = true},
    {.key = "max_rate_m_s",
     .type = ParamType::kReal,
     .unit = "m/s",
     .min = 0.0,
     .min_open = true,
     .doc = "the motor's travel rate",
     .real = [](Gate& g) -> double& { return g.max_rate_m_s; },
     .required = true},
};

using control::Pool;
const Param<Pool> kPool[] = {
    {.key = "elements",
     .type = ParamType::kReadByCode,
     .doc = "the pool's answer to its gates, one element per gate and time scale (`pools.elements`, below)",
     .default_text = "(required)",
     .type_text = "list of tables"},
    {.key = "offtake",
     .type = ParamType::kReadByCode,
     .doc = "the pool's answer to its offtake (`pools.offtake`, below; absent: none modelled)",
     .default_text = "(none)",
     .type_text = "table"},
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the pool's name (logs, operator interface)",
     .string = [](Pool& p) -> std::string& { return p.name; },
     .default_text = "\"pool-N\" (N: its place in the list, from 1)"},
    {.key = "level_op_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "the operating level (absolute): the elements act on deviations from it; inside the sensor "
            "range and the operating band",
     .real = [](Pool& p) -> double& { return p.level_op_m; },
     .required = true},
    {.key = "sensor_min_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "the level sensor's valid range (absolute): its lower end",
     .real = [](Pool& p) -> double& { return p.sensor_min_m; },
     .required = true},
    {.key = "sensor_max_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "... its upper end; more than sensor_min_m",
     .real = [](Pool& p) -> double& { return p.sensor_max_m; },
     .required = true},
    // The operating band: every setpoint lies in it (docs/OPERATIONS.md). Inside the sensor range, the
    // operating level inside it; by default the sensor range less 10 % of its span at each end (at most
    // half the room between the operating level and that end: the default always holds it).
    {.key = "level_min_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "the operating band's lower end: every setpoint (operator, SCADA, schedule, scenario) lies in "
            "the band; inside the sensor range",
     .real = [](Pool& p) -> double& { return p.level_min_m; },
     .fill_default = [](Pool& p) { p.level_min_m = control::default_band_min_m(p); },
     .default_text = "sensor_min_m + min(span / 10, (level_op_m - sensor_min_m) / 2)"},
    {.key = "level_max_m",
     .type = ParamType::kReal,
     .unit = "m",
     .doc = "... its upper end; in (level_min_m, sensor_max_m)",
     .real = [](Pool& p) -> double& { return p.level_max_m; },
     .fill_default = [](Pool& p) { p.level_max_m = control::default_band_max_m(p); },
     .default_text = "sensor_max_m - min(span / 10, (sensor_max_m - level_op_m) / 2)"},
    // The declared sensor: noise and quantum size the supervision allowances (docs/SAFETY.md).
    {.key = "sensor_noise_std_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "the installed sensor's white noise, standard deviation (0: not declared); sizes the "
            "supervision allowances (docs/SAFETY.md); at most 5 % of the sensor span",
     .real = [](Pool& p) -> double& { return p.sensor_noise_std_m; }},
    {.key = "sensor_quantum_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .doc = "the sensor reading's quantum (0: not declared); at most 5 % of the sensor span",
     .real = [](Pool& p) -> double& { return p.sensor_quantum_m; }},
};

// An element (b0 s + b1)/(s + a) e^(-tau_s s). The offtake's table is this one without its first
// entry, `gate`.
using control::Element;
const Param<Element> kElement[] = {
    {.key = "gate",
     .type = ParamType::kInt,
     .min = 1,
     .max = kMaxGates,
     .doc = "the gate it answers, numbered from 1 (at most the site's number of gates); elements only",
     .int32 = [](Element& e) -> int& { return e.gate; },
     .required = true},
    {.key = "b0",
     .type = ParamType::kReal,
     .unit = "m/m",
     .doc = "numerator, s coefficient: the level's immediate answer (a feed-through; needs tau_s > 0)",
     .real = [](Element& e) -> double& { return e.b0; }},
    {.key = "b1",
     .type = ParamType::kReal,
     .unit = "m/(m s)",
     .doc = "numerator, constant coefficient (b1 / a: the static gain; with a = 0, the integrator's)",
     .real = [](Element& e) -> double& { return e.b1; },
     .required = true},
    {.key = "a",
     .type = ParamType::kReal,
     .unit = "1/s",
     .min = 0.0,
     .doc = "the pole: a stable pole, or 0 for an integrator",
     .real = [](Element& e) -> double& { return e.a; }},
    {.key = "tau_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = 3600.0,
     .doc = "the dead time",
     .real = [](Element& e) -> double& { return e.tau_s; }},
};

control::Element read_element(const TomlReader& r, const toml::table& t, const std::string& where,
                              int n_gates, bool offtake) {
  control::Element e;
  read_params(r, &t, where, offtake ? params_of(kElement).subspan(1) : params_of(kElement), &e);
  if (!offtake) {
    if (e.gate < 1 || e.gate > n_gates)
      r.fail(join_key(where, "gate"), fmt::format("must be a gate number 1..{}, got {}", n_gates, e.gate));
    e.gate -= 1;
  } else {
    e.gate = -1;
  }
  if (e.b0 == 0.0 && e.b1 == 0.0) r.fail(where, "has zero gain (b0 = b1 = 0)");
  if (e.b0 != 0.0 && e.tau_s == 0.0)
    r.fail(join_key(where, "b0"), "needs a dead time: a feed-through with tau_s = 0 is not supported");
  return e;
}

void read_gate(const TomlReader& r, const toml::array& gates, std::size_t g, control::Gate& gt) {
  const std::string w = fmt::format("gates[{}]", g);
  if (!gates.get(g)->is_table()) r.fail(w, "must be a table");
  gt.name = fmt::format("gate-{}", g + 1);
  read_params(r, gates.get(g)->as_table(), w, params_of(kGate), &gt);
  if (!(gt.max_opening_m > gt.min_opening_m))
    r.fail(join_key(w, "max_opening_m"),
           fmt::format("must be > min_opening_m = {}, got {}", gt.min_opening_m, gt.max_opening_m));
  if (gt.opening_op_m < gt.min_opening_m || gt.opening_op_m > gt.max_opening_m)
    r.fail(join_key(w, "opening_op_m"), fmt::format("must lie within [{}, {}], got {}", gt.min_opening_m,
                                                    gt.max_opening_m, gt.opening_op_m));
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
  pl.name = fmt::format("pool-{}", p + 1);
  read_params(r, &t, w, params_of(kPool), &pl);
  if (!(pl.sensor_max_m > pl.sensor_min_m))
    r.fail(join_key(w, "sensor_max_m"),
           fmt::format("must be > sensor_min_m = {}, got {}", pl.sensor_min_m, pl.sensor_max_m));
  if (pl.level_op_m <= pl.sensor_min_m || pl.level_op_m >= pl.sensor_max_m)
    r.fail(join_key(w, "level_op_m"), fmt::format("must lie inside the sensor range ({}, {}), got {}",
                                                  pl.sensor_min_m, pl.sensor_max_m, pl.level_op_m));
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
  const double span = pl.sensor_max_m - pl.sensor_min_m;
  if (pl.sensor_noise_std_m > 0.05 * span)
    r.fail(join_key(w, "sensor_noise_std_m"),
           fmt::format("must be in [0, {}] m (5 % of the sensor range), got {}", 0.05 * span,
                       pl.sensor_noise_std_m));
  if (pl.sensor_quantum_m > 0.05 * span)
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
  SiteHeader header;
  read_params(r, &r.table(root, "site", ""), "site", params_of(kSiteHeader), &header);
  m.site_name = header.name;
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

std::vector<SectionDoc> site_reference() {
  std::vector<SectionDoc> out;
  out.push_back(describe_params<SiteHeader>(
      "site",
      fmt::format("The canal as the controller knows it -- its pools, its gates, their dynamics and limits "
                  "-- read and validated whole at start-up by the controller, the designer, the simulator "
                  "and the identifier. Besides `[site]` the file holds 1..{} `[[gates]]` and 1..{} "
                  "`[[pools]]`, nothing else; checked after the tables are read: every gate acts on some "
                  "pool (an element names it).",
                  kMaxGates, kMaxPools),
      params_of(kSiteHeader)));
  out.back().heading = "Site files (`site.toml`): `[site]`";
  out.push_back(describe_params<Gate>(
      "[gates]",
      "One entry per gate, in gate order (gates are numbered from 1). Openings are absolute; the travel "
      "limits and the rate enter the model hash the gains are designed for. Checked after the table is "
      "read: max_opening_m > min_opening_m, and opening_op_m within [min_opening_m, max_opening_m].",
      params_of(kGate)));
  out.back().heading = "Site files: `[[gates]]`";
  out.push_back(describe_params<Pool>(
      "[pools]",
      fmt::format("One entry per pool, in pool order, each with its `elements` (1..{}) and optionally its "
                  "`offtake` (below). Levels are absolute. Checked after the table is read: sensor_max_m > "
                  "sensor_min_m; level_op_m inside the sensor range (sensor_min_m, sensor_max_m); the "
                  "operating band inside the sensor range, level_min_m < level_max_m, with level_op_m in "
                  "[level_min_m, level_max_m]; sensor_noise_std_m and sensor_quantum_m at most 5 % of the "
                  "sensor span (sensor_max_m - sensor_min_m).",
                  kMaxElementsPerPool),
      params_of(kPool)));
  out.back().heading = "Site files: `[[pools]]`";
  out.push_back(describe_params<Element>(
      "pools.elements",
      "A pool's level answers its gates through the sum of its `elements = [{ gate = 1, ... }, ...]`, "
      "each (b0 s + b1)/(s + a) e^(-tau_s s), m of level per m of opening, on deviations from the operating "
      "point; `offtake = { ... }` is its answer to the pool's unmeasured offtake (per unit of offtake), the "
      "same keys without `gate`. Checked after the "
      "table is read: gate is one of the site's gates (1..the number of `[[gates]]`); a gate appears at "
      "most twice in one pool, its two elements with different poles a (two time scales of one answer); "
      "no element has zero gain (b0 = b1 = 0); a feed-through (b0 != 0) needs a dead time (tau_s > 0).",
      params_of(kElement)));
  out.back().heading = "Site files: `pools.elements` and `pools.offtake`";
  return out;
}

}  // namespace acequia::formats
