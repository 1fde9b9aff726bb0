#include "acequia/formats/hydraulics_file.hpp"

#include <fmt/format.h>

#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
using namespace sim_hal;
namespace {
using formats::join_key;
using formats::TomlReader;

// Range checks with the reader's message convention ("<file>: <key> must be ..., got ...").
struct Checked {
  const TomlReader& r;
  double in(const toml::table& t, std::string_view key, const std::string& w, double lo, double hi) const {
    const double v = r.number(t, key, w);
    check_in(join_key(w, key), v, lo, hi);
    return v;
  }
  double in_or(const toml::table& t, std::string_view key, const std::string& w, double lo, double hi,
               double def) const {
    return t.contains(key) ? in(t, key, w, lo, hi) : def;
  }
  // lo < v <= hi
  double pos(const toml::table& t, std::string_view key, const std::string& w, double hi) const {
    const double v = r.number(t, key, w);
    if (!(v > 0.0)) r.fail(join_key(w, key), fmt::format("must be > 0, got {}", v));
    if (v > hi) r.fail(join_key(w, key), fmt::format("must be <= {}, got {}", hi, v));
    return v;
  }
  double pos_or(const toml::table& t, std::string_view key, const std::string& w, double hi,
                double def) const {
    return t.contains(key) ? pos(t, key, w, hi) : def;
  }
  void check_in(const std::string& key, double v, double lo, double hi) const {
    if (v < lo || v > hi) r.fail(key, fmt::format("must be in [{}, {}], got {}", lo, hi, v));
  }
};

OfftakeSpec read_offtake(const TomlReader& r, const Checked& c, const toml::table& t, const std::string& w) {
  r.allowed(t, {"mode", "width_m", "cd", "outlet_height_m"}, w);
  OfftakeSpec o;
  const std::string mode = r.string(t, "mode", w);
  if (mode == "none") {
    o.mode = OfftakeMode::kNone;
  } else if (mode == "orifice") {
    o.mode = OfftakeMode::kOrifice;
  } else if (mode == "flow") {
    o.mode = OfftakeMode::kFlow;
  } else {
    r.fail(join_key(w, "mode"), fmt::format("must be one of none, orifice, flow, got '{}'", mode));
  }
  if (o.mode == OfftakeMode::kOrifice) {
    o.width_m = c.pos(t, "width_m", w, 10.0);
    o.cd = c.pos(t, "cd", w, 1.5);
    o.outlet_height_m = c.in_or(t, "outlet_height_m", w, -10.0, 10.0, 0.0);
  } else {
    for (const char* k : {"width_m", "cd", "outlet_height_m"})
      if (t.contains(k)) r.fail(join_key(w, k), fmt::format("is only used with mode = \"orifice\""));
  }
  return o;
}

void read_solver(const TomlReader& r, const Checked& c, const toml::table& sv, SolverSpec& s) {
  const std::string w = "solver";
  r.allowed(sv,
            {"theta", "dx_m", "dt_s", "newton_tol_m", "newton_tol_m3_s", "max_iterations", "min_depth_m",
             "max_froude", "smooth_head_m"},
            w);
  s.theta = c.in_or(sv, "theta", w, 0.5, 1.0, s.theta);
  s.dx_m = c.pos_or(sv, "dx_m", w, 1000.0, s.dx_m);
  s.dt_s = c.pos_or(sv, "dt_s", w, 600.0, s.dt_s);
  s.newton_tol_m = c.pos_or(sv, "newton_tol_m", w, 1e-3, s.newton_tol_m);
  s.newton_tol_m3_s = c.pos_or(sv, "newton_tol_m3_s", w, 1e-3, s.newton_tol_m3_s);
  const long it = r.integer_or(sv, "max_iterations", w, s.max_iterations);
  if (it < 1 || it > 1000)
    r.fail(join_key(w, "max_iterations"), fmt::format("must be in [1, 1000], got {}", it));
  s.max_iterations = static_cast<int>(it);
  s.min_depth_m = c.pos_or(sv, "min_depth_m", w, 1.0, s.min_depth_m);
  s.max_froude = c.pos_or(sv, "max_froude", w, 0.99, s.max_froude);
  s.smooth_head_m = c.in_or(sv, "smooth_head_m", w, 0.0, 0.1, s.smooth_head_m);
}

// pools[p]; dx_m is the solver's node spacing (a pool holds at least two reaches).
PoolSpec read_pool(const TomlReader& r, const Checked& c, const toml::array& pools, std::size_t p,
                   double dx_m) {
  const std::string w = fmt::format("pools[{}]", p);
  if (!pools.get(p)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *pools.get(p)->as_table();
  r.allowed(t,
            {"name", "length_m", "bottom_width_m", "side_slope", "manning_n", "bed_elevation_m", "bed_slope",
             "offtake", "offtake_event"},
            w);
  PoolSpec ps;
  ps.name = r.string_or(t, "name", w, fmt::format("pool-{}", p + 1));
  ps.length_m = c.pos(t, "length_m", w, 1e5);
  if (ps.length_m < 2.0 * dx_m)
    r.fail(join_key(w, "length_m"),
           fmt::format("must be at least 2 * solver.dx_m = {} m (two reaches), got {}", 2.0 * dx_m,
                       ps.length_m));
  ps.bottom_width_m = c.pos(t, "bottom_width_m", w, 100.0);
  ps.side_slope = c.in_or(t, "side_slope", w, 0.0, 10.0, 0.0);
  ps.manning_n = c.pos(t, "manning_n", w, 0.2);
  ps.bed_elevation_m = c.in(t, "bed_elevation_m", w, -1e4, 1e4);
  ps.bed_slope = c.in_or(t, "bed_slope", w, -0.1, 0.1, 0.0);
  if (const toml::table* o = r.opt_table(t, "offtake", w))
    ps.offtake = read_offtake(r, c, *o, join_key(w, "offtake"));
  const std::string ev = r.string_or(t, "offtake_event", w, "flow");
  if (ev == "flow") {
    ps.offtake_event = OfftakeEvent::kFlow;
  } else if (ev == "orifice") {
    ps.offtake_event = OfftakeEvent::kOrifice;
    if (ps.offtake.mode != OfftakeMode::kOrifice)
      r.fail(join_key(w, "offtake_event"),
             "= \"orifice\" opens the pool's offtake orifice, but offtake.mode is not \"orifice\"");
  } else {
    r.fail(join_key(w, "offtake_event"), fmt::format("must be one of flow, orifice, got '{}'", ev));
  }
  return ps;
}

GateSpec read_gate(const TomlReader& r, const Checked& c, const toml::array& gates, std::size_t g) {
  const std::string w = fmt::format("gates[{}]", g);
  if (!gates.get(g)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *gates.get(g)->as_table();
  r.allowed(t, {"name", "width_m", "cd", "cc"}, w);
  GateSpec gs;
  gs.name = r.string_or(t, "name", w, fmt::format("gate-{}", g + 1));
  gs.width_m = c.pos(t, "width_m", w, 100.0);
  gs.cd = c.pos(t, "cd", w, 1.5);
  gs.cc = c.pos_or(t, "cc", w, 1.0, gs.cc);
  return gs;
}

void read_spillway(const TomlReader& r, const Checked& c, const toml::table& root, SpillwaySpec& sw) {
  const toml::table& sp = r.table(root, "spillway", "");
  r.allowed(sp, {"crest_height_m", "width_m", "cd"}, "spillway");
  sw.crest_height_m = c.in(sp, "crest_height_m", "spillway", 0.0, 100.0);
  sw.width_m = c.pos(sp, "width_m", "spillway", 100.0);
  sw.cd = c.pos(sp, "cd", "spillway", 1.5);
}

void read_reservoir(const TomlReader& r, const Checked& c, const toml::table& root, ReservoirSpec& rs) {
  const toml::table& res = r.table(root, "reservoir", "");
  r.allowed(res, {"level_m", "schedule_t_s", "schedule_level_m"}, "reservoir");
  rs.level_m = c.in(res, "level_m", "reservoir", -1e4, 1e4);
  const bool has_t = res.contains("schedule_t_s"), has_z = res.contains("schedule_level_m");
  if (has_t != has_z)
    r.fail(has_t ? "reservoir.schedule_level_m" : "reservoir.schedule_t_s",
           "is missing (schedule_t_s and schedule_level_m go together)");
  if (has_t) {
    rs.schedule_t_s = r.numbers(res, "schedule_t_s", "reservoir");
    rs.schedule_level_m = r.numbers(res, "schedule_level_m", "reservoir");
    const auto& ts = rs.schedule_t_s;
    if (ts.empty()) r.fail("reservoir.schedule_t_s", "must not be empty");
    if (rs.schedule_level_m.size() != ts.size())
      r.fail("reservoir.schedule_level_m",
             fmt::format("must have as many entries as schedule_t_s ({}), got {}", ts.size(),
                         rs.schedule_level_m.size()));
    if (ts[0] < 0.0) r.fail("reservoir.schedule_t_s[0]", fmt::format("must be >= 0, got {}", ts[0]));
    for (std::size_t i = 1; i < ts.size(); ++i)
      if (!(ts[i] > ts[i - 1]))
        r.fail(fmt::format("reservoir.schedule_t_s[{}]", i),
               fmt::format("must be greater than the previous time {}, got {}", ts[i - 1], ts[i]));
    for (std::size_t i = 0; i < ts.size(); ++i)
      c.check_in(fmt::format("reservoir.schedule_level_m[{}]", i), rs.schedule_level_m[i], -1e4, 1e4);
  }
}

// operating_point, for np pools (and gates).
void read_operating_point(const TomlReader& r, const toml::table& op, std::size_t np, OperatingPoint& o) {
  const std::string w = "operating_point";
  r.allowed(op, {"gate_opening_m", "level_m"}, w);
  o.gate_opening_m = r.numbers(op, "gate_opening_m", w);
  o.level_m = r.numbers(op, "level_m", w);
  if (o.gate_opening_m.size() != np)
    r.fail(join_key(w, "gate_opening_m"),
           fmt::format("must list one opening per gate ({}), got {}", np, o.gate_opening_m.size()));
  if (o.level_m.size() != np)
    r.fail(join_key(w, "level_m"),
           fmt::format("must list one level per pool ({}), got {}", np, o.level_m.size()));
  for (std::size_t i = 0; i < np; ++i) {
    const double a = o.gate_opening_m[i], l = o.level_m[i];
    if (!(a > 0.0) || a > 10.0)
      r.fail(fmt::format("{}.gate_opening_m[{}]", w, i), fmt::format("must be in (0, 10], got {}", a));
    if (!(l > 0.0) || l > 100.0)
      r.fail(fmt::format("{}.level_m[{}]", w, i), fmt::format("must be in (0, 100], got {}", l));
  }
}
}  // namespace

Hydraulics parse_hydraulics(const std::string& path, std::string_view text) {
  const TomlReader r(path, text);
  const Checked c{r};
  const toml::table& root = r.root();
  r.allowed(root, {"canal", "reservoir", "solver", "pools", "gates", "spillway", "operating_point"}, "");
  Hydraulics h;

  const toml::table& canal = r.table(root, "canal", "");
  r.allowed(canal, {"name", "description", "g_m_s2"}, "canal");
  h.name = r.string(canal, "name", "canal");
  (void)r.string_or(canal, "description", "canal", "");
  h.g_m_s2 = c.in_or(canal, "g_m_s2", "canal", 9.7, 9.9, kGravity_m_s2);

  const toml::array& pools = r.array(root, "pools", "");
  const toml::array& gates = r.array(root, "gates", "");
  const std::size_t np = pools.size();
  if (np < 1 || np > static_cast<std::size_t>(SaintVenant::kMaxChainPools))
    r.fail("pools", fmt::format("must list 1..{} pools, got {}", SaintVenant::kMaxChainPools, np));
  if (gates.size() != np)
    r.fail("gates", fmt::format("must list one gate per pool (gate k feeds pool k): {} pools, got {} gates",
                                np, gates.size()));

  if (const toml::table* sv = r.opt_table(root, "solver", "")) read_solver(r, c, *sv, h.solver);
  for (std::size_t p = 0; p < np; ++p) h.pools.push_back(read_pool(r, c, pools, p, h.solver.dx_m));
  for (std::size_t g = 0; g < np; ++g) h.gates.push_back(read_gate(r, c, gates, g));
  read_spillway(r, c, root, h.spillway);
  read_reservoir(r, c, root, h.reservoir);
  if (const toml::table* op = r.opt_table(root, "operating_point", ""))
    read_operating_point(r, *op, np, h.operating);
  return h;
}

Hydraulics load_hydraulics(const std::string& path) {
  return parse_hydraulics(path, formats::read_file(path));
}

}  // namespace acequia::formats
