#include "acequia/formats/hydraulics_file.hpp"

#include <fmt/format.h>

#include "acequia/formats/params.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
using namespace sim_hal;
namespace {
using formats::join_key;
using formats::TomlReader;

// ---- the descriptor tables, one per section (docs/CONFIG.md is generated from them) ----

// [canal]; the description is read (a string) and not kept.
struct Canal {
  std::string name, description;
  double g_m_s2 = Hydraulics{}.g_m_s2;
};
const Param<Canal> kCanal[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the canal's name (the plant's description)",
     .string = [](Canal& c) -> std::string& { return c.name; },
     .required = true},
    {.key = "description",
     .type = ParamType::kString,
     .doc = "free text",
     .string = [](Canal& c) -> std::string& { return c.description; }},
    {.key = "g_m_s2",
     .type = ParamType::kReal,
     .unit = "m/s^2",
     .min = 9.7,
     .max = 9.9,
     .doc = "gravity (the site's latitude and height)",
     .real = [](Canal& c) -> double& { return c.g_m_s2; }},
};

using RS = ReservoirSpec;
const Param<RS> kReservoir[] = {
    {.key = "level_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = -1e4,
     .max = 1e4,
     .doc = "the water surface of the tank feeding gate 1 (elevation, the file's datum), when no schedule is "
            "given",
     .real = [](RS& r) -> double& { return r.level_m; },
     .required = true},
    {.key = "schedule_t_s",
     .type = ParamType::kRealList,
     .unit = "s",
     .min = 0.0,
     .doc = "a level schedule's times, increasing (with schedule_level_m: the level piecewise linear through "
            "them, held outside)",
     .reals = [](RS& r) -> std::vector<double>& { return r.schedule_t_s; }},
    {.key = "schedule_level_m",
     .type = ParamType::kRealList,
     .unit = "m",
     .min = -1e4,
     .max = 1e4,
     .doc = "the level at each of schedule_t_s (as many entries)",
     .reals = [](RS& r) -> std::vector<double>& { return r.schedule_level_m; }},
};

// A number in (0, max] with its unit, bound to the field F of T.
template <class T, double T::*F>
Param<T> positive(std::string_view key, std::string_view unit, double max, std::string_view doc,
                  bool required = false) {
  return Param<T>{.key = key,
                  .type = ParamType::kReal,
                  .unit = unit,
                  .min = 0.0,
                  .max = max,
                  .min_open = true,
                  .doc = doc,
                  .real = [](T& s) -> double& { return s.*F; },
                  .required = required};
}

using SS = SolverSpec;
const Param<SS> kSolver[] = {
    {.key = "theta",
     .type = ParamType::kReal,
     .min = 0.5,
     .max = 1.0,
     .doc = "Preissmann time weight (0.5: second order, no damping; more damps the scheme's short waves)",
     .real = [](SS& s) -> double& { return s.theta; }},
    positive<SS, &SS::dx_m>("dx_m", "m", 1000.0,
                            "target node spacing: each pool gets round(length / dx) reaches (at least two)"),
    positive<SS, &SS::dt_s>("dt_s", "s", 600.0,
                            "the plant's time step (a whole multiple of the scenario's sensors.fine_step_s)"),
    positive<SS, &SS::newton_tol_m>("newton_tol_m", "m", 1e-3,
                                    "Newton converged when every level update is below this ..."),
    positive<SS, &SS::newton_tol_m3_s>("newton_tol_m3_s", "m3/s", 1e-3,
                                       "... and every flow update below this"),
    {.key = "max_iterations",
     .type = ParamType::kInt,
     .min = 1,
     .max = 1000,
     .doc = "Newton iterations per step before the step is refused",
     .int32 = [](SS& s) -> int& { return s.max_iterations; }},
    positive<SS, &SS::min_depth_m>("min_depth_m", "m", 1.0,
                                   "a depth below this anywhere stops the run (a pool runs dry)"),
    positive<SS, &SS::max_froude>("max_froude", "", 0.99,
                                  "a Froude number above this stops the run (the scheme is subcritical)"),
    {.key = "smooth_head_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .max = 0.1,
     .doc = "below this head the square root of the gate law is smoothed (C1 at zero flow)",
     .real = [](SS& s) -> double& { return s.smooth_head_m; }},
};

using PS = PoolSpec;
const Param<PS> kPool[] = {
    {.key = "offtake",
     .type = ParamType::kReadByCode,
     .doc = "the offtake at the pool's downstream end (below)",
     .default_text = "mode = \"none\"",
     .type_text = "table"},
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the pool's name (messages)",
     .string = [](PS& p) -> std::string& { return p.name; },
     .default_text = "pool-N"},
    positive<PS, &PS::length_m>("length_m", "m", 1e5, "length; at least 2 * solver.dx_m (two reaches)", true),
    positive<PS, &PS::bottom_width_m>("bottom_width_m", "m", 100.0, "bottom width of the trapezoidal section",
                                      true),
    {.key = "side_slope",
     .type = ParamType::kReal,
     .min = 0.0,
     .max = 10.0,
     .doc = "horizontal per vertical of each bank (0: rectangular)",
     .real = [](PS& p) -> double& { return p.side_slope; }},
    positive<PS, &PS::manning_n>("manning_n", "s/m^(1/3)", 0.2, "Manning's roughness", true),
    {.key = "bed_elevation_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = -1e4,
     .max = 1e4,
     .doc = "the bed at the pool's upstream end (the file's datum)",
     .real = [](PS& p) -> double& { return p.bed_elevation_m; },
     .required = true},
    {.key = "bed_slope",
     .type = ParamType::kReal,
     .min = -0.1,
     .max = 0.1,
     .doc = "positive when the bed falls downstream",
     .real = [](PS& p) -> double& { return p.bed_slope; }},
    {.key = "offtake_event",
     .type = ParamType::kChoice,
     .doc = "how the simulated HAL applies a scenario's offtake event: flow (a prescribed outflow) or "
            "orifice (opens the offtake orifice, which needs offtake.mode = \"orifice\")",
     .choices = "flow|orifice",
     .get_choice = [](const PS& p) { return static_cast<int>(p.offtake_event); },
     .set_choice = [](PS& p, int i) { p.offtake_event = static_cast<OfftakeEvent>(i); }},
};

// pools[i].offtake (an inline table of the pool).
using OS = OfftakeSpec;
const Param<OS> kOfftake[] = {
    {.key = "mode",
     .type = ParamType::kChoice,
     .doc = "none; orifice (Q = cd width opening sqrt(2 g head), input = its opening, m); flow (Q = input, "
            "m3/s, whatever the level)",
     .choices = "none|orifice|flow",
     .get_choice = [](const OS& o) { return static_cast<int>(o.mode); },
     .set_choice = [](OS& o, int i) { o.mode = static_cast<OfftakeMode>(i); },
     .required = true},
    {.key = "width_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .max = 10.0,
     .min_open = true,
     .doc = "orifice only: its width",
     .real = [](OS& o) -> double& { return o.width_m; },
     .default_text = "(orifice: required)"},
    {.key = "cd",
     .type = ParamType::kReal,
     .min = 0.0,
     .max = 1.5,
     .min_open = true,
     .doc = "orifice only: its discharge coefficient",
     .real = [](OS& o) -> double& { return o.cd; },
     .default_text = "(orifice: required)"},
    {.key = "outlet_height_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = -10.0,
     .max = 10.0,
     .doc = "orifice only: the free-outfall level above the local bed (the head's datum)",
     .real = [](OS& o) -> double& { return o.outlet_height_m; }},
};

using GS = GateSpec;
const Param<GS> kGate[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the gate's name (messages)",
     .string = [](GS& g) -> std::string& { return g.name; },
     .default_text = "gate-N"},
    positive<GS, &GS::width_m>("width_m", "m", 100.0, "the gate's width", true),
    positive<GS, &GS::cd>("cd", "", 1.5, "discharge coefficient of the orifice law, free and submerged",
                          true),
    positive<GS, &GS::cc>("cc", "", 1.0,
                          "jet contraction: free flow while the tailwater is below cc x opening"),
};

using SW = SpillwaySpec;
const Param<SW> kSpillway[] = {
    {.key = "crest_height_m",
     .type = ParamType::kReal,
     .unit = "m",
     .min = 0.0,
     .max = 100.0,
     .doc = "the crest above the last pool's bed at its downstream end",
     .real = [](SW& s) -> double& { return s.crest_height_m; },
     .required = true},
    positive<SW, &SW::width_m>("width_m", "m", 100.0, "crest width", true),
    positive<SW, &SW::cd>("cd", "", 1.5, "weir coefficient: Q = cd width sqrt(2 g) (Z - crest)^1.5", true),
};

using OP = OperatingPoint;
const Param<OP> kOperatingPoint[] = {
    {.key = "gate_opening_m",
     .type = ParamType::kRealList,
     .unit = "m",
     .min = 0.0,
     .max = 10.0,
     .min_open = true,
     .doc = "one opening per gate, in gate order",
     .required = true,
     .reals = [](OP& o) -> std::vector<double>& { return o.gate_opening_m; }},
    {.key = "level_m",
     .type = ParamType::kRealList,
     .unit = "m",
     .min = 0.0,
     .max = 100.0,
     .min_open = true,
     .doc = "one level per pool, the depth at its sensor (its downstream end), in pool order",
     .required = true,
     .reals = [](OP& o) -> std::vector<double>& { return o.level_m; }},
};

// ---- the rules between keys, after each table is read ----

OfftakeSpec read_offtake(const TomlReader& r, const toml::table& t, const std::string& w) {
  OfftakeSpec o;
  read_params(r, &t, w, params_of(kOfftake), &o);
  if (o.mode == OfftakeMode::kOrifice) {
    for (const char* k : {"width_m", "cd"})
      if (!t.contains(k)) r.fail(join_key(w, k), "is missing (a number is required)");
  } else {
    for (const char* k : {"width_m", "cd", "outlet_height_m"})
      if (t.contains(k)) r.fail(join_key(w, k), fmt::format("is only used with mode = \"orifice\""));
  }
  return o;
}

// pools[p]; dx_m is the solver's node spacing (a pool holds at least two reaches).
PoolSpec read_pool(const TomlReader& r, const toml::array& pools, std::size_t p, double dx_m) {
  const std::string w = fmt::format("pools[{}]", p);
  if (!pools.get(p)->is_table()) r.fail(w, "must be a table");
  const toml::table& t = *pools.get(p)->as_table();
  PoolSpec ps;
  ps.name = fmt::format("pool-{}", p + 1);
  read_params(r, &t, w, params_of(kPool), &ps);
  if (ps.length_m < 2.0 * dx_m)
    r.fail(join_key(w, "length_m"),
           fmt::format("must be at least 2 * solver.dx_m = {} m (two reaches), got {}", 2.0 * dx_m,
                       ps.length_m));
  if (const toml::table* o = r.opt_table(t, "offtake", w))
    ps.offtake = read_offtake(r, *o, join_key(w, "offtake"));
  if (ps.offtake_event == OfftakeEvent::kOrifice && ps.offtake.mode != OfftakeMode::kOrifice)
    r.fail(join_key(w, "offtake_event"),
           "= \"orifice\" opens the pool's offtake orifice, but offtake.mode is not \"orifice\"");
  return ps;
}

GateSpec read_gate(const TomlReader& r, const toml::array& gates, std::size_t g) {
  const std::string w = fmt::format("gates[{}]", g);
  if (!gates.get(g)->is_table()) r.fail(w, "must be a table");
  GateSpec gs;
  gs.name = fmt::format("gate-{}", g + 1);
  read_params(r, gates.get(g)->as_table(), w, params_of(kGate), &gs);
  return gs;
}

void read_reservoir(const TomlReader& r, const toml::table& root, ReservoirSpec& rs) {
  const toml::table& res = r.table(root, "reservoir", "");
  read_params(r, &res, "reservoir", params_of(kReservoir), &rs);
  const bool has_t = res.contains("schedule_t_s"), has_z = res.contains("schedule_level_m");
  if (has_t != has_z)
    r.fail(has_t ? "reservoir.schedule_level_m" : "reservoir.schedule_t_s",
           "is missing (schedule_t_s and schedule_level_m go together)");
  if (has_t) {
    const auto& ts = rs.schedule_t_s;
    if (ts.empty()) r.fail("reservoir.schedule_t_s", "must not be empty");
    if (rs.schedule_level_m.size() != ts.size())
      r.fail("reservoir.schedule_level_m",
             fmt::format("must have as many entries as schedule_t_s ({}), got {}", ts.size(),
                         rs.schedule_level_m.size()));
    for (std::size_t i = 1; i < ts.size(); ++i)
      if (!(ts[i] > ts[i - 1]))
        r.fail(fmt::format("reservoir.schedule_t_s[{}]", i),
               fmt::format("must be greater than the previous time {}, got {}", ts[i - 1], ts[i]));
  }
}

// operating_point, for np pools (and gates).
void read_operating_point(const TomlReader& r, const toml::table& op, std::size_t np, OperatingPoint& o) {
  const std::string w = "operating_point";
  read_params(r, &op, w, params_of(kOperatingPoint), &o);
  if (o.gate_opening_m.size() != np)
    r.fail(join_key(w, "gate_opening_m"),
           fmt::format("must list one opening per gate ({}), got {}", np, o.gate_opening_m.size()));
  if (o.level_m.size() != np)
    r.fail(join_key(w, "level_m"),
           fmt::format("must list one level per pool ({}), got {}", np, o.level_m.size()));
}
}  // namespace

Hydraulics parse_hydraulics(const std::string& path, std::string_view text) {
  const TomlReader r(path, text);
  const toml::table& root = r.root();
  r.allowed(root, {"canal", "reservoir", "solver", "pools", "gates", "spillway", "operating_point"}, "");
  Hydraulics h;

  Canal canal;
  read_params(r, &r.table(root, "canal", ""), "canal", params_of(kCanal), &canal);
  h.name = canal.name;
  h.g_m_s2 = canal.g_m_s2;

  const toml::array& pools = r.array(root, "pools", "");
  const toml::array& gates = r.array(root, "gates", "");
  const std::size_t np = pools.size();
  if (np < 1 || np > static_cast<std::size_t>(SaintVenant::kMaxChainPools))
    r.fail("pools", fmt::format("must list 1..{} pools, got {}", SaintVenant::kMaxChainPools, np));
  if (gates.size() != np)
    r.fail("gates", fmt::format("must list one gate per pool (gate k feeds pool k): {} pools, got {} gates",
                                np, gates.size()));

  read_params(r, r.opt_table(root, "solver", ""), "solver", params_of(kSolver), &h.solver);
  for (std::size_t p = 0; p < np; ++p) h.pools.push_back(read_pool(r, pools, p, h.solver.dx_m));
  for (std::size_t g = 0; g < np; ++g) h.gates.push_back(read_gate(r, gates, g));
  read_params(r, &r.table(root, "spillway", ""), "spillway", params_of(kSpillway), &h.spillway);
  read_reservoir(r, root, h.reservoir);
  if (const toml::table* op = r.opt_table(root, "operating_point", ""))
    read_operating_point(r, *op, np, h.operating);
  return h;
}

Hydraulics load_hydraulics(const std::string& path) {
  return parse_hydraulics(path, formats::read_file(path));
}

namespace {
// what: the section as the heading names it ("`[solver]`").
SectionDoc section(SectionDoc d, const char* what) {
  d.heading = fmt::format("Hydraulics files (`hydraulics.toml`, the Saint-Venant plant): {}", what);
  return d;
}
}  // namespace

std::vector<SectionDoc> hydraulics_reference() {
  std::vector<SectionDoc> out;
  out.push_back(section(
      describe_params<Canal>(
          "canal",
          "The canal as physics for the saint-venant plant (docs/HYDRAULICS.md): elevations (beds, "
          "reservoir) "
          "in one datum, levels the controller sees are depths at each pool's downstream end. The file has "
          "[canal], [reservoir], [[pools]], [[gates]] and [spillway] (required) and [solver] and "
          "[operating_point] (optional); array indices in messages are 0-based as written.",
          params_of(kCanal)),
      "`[canal]`"));
  out.push_back(section(
      describe_params<RS>("reservoir",
                          "The upstream tank feeding gate 1 (required). schedule_t_s and schedule_level_m go "
                          "together, with as many entries, the times strictly increasing.",
                          params_of(kReservoir)),
      "`[reservoir]`"));
  out.push_back(section(
      describe_params<SS>("solver", "The Preissmann scheme (optional).", params_of(kSolver)), "`[solver]`"));
  const SectionDoc pools = describe_params<PS>(
      "pools",
      "The pools of the chain in order, 1 to 8, pool k fed by gate k: each at least 2 * solver.dx_m long. "
      "offtake_event = \"orifice\" needs offtake.mode = \"orifice\".",
      params_of(kPool));
  out.push_back(section(pools, "`[[pools]]`"));
  out.push_back(
      section(describe_params<OS>(
                  "pools.offtake",
                  "An inline table of a pool (offtake = { mode = \"orifice\", ... }): width_m and cd are "
                  "required with mode = \"orifice\", and width_m, cd and outlet_height_m are refused "
                  "with the other modes.",
                  params_of(kOfftake)),
              "`pools.offtake`"));
  out.push_back(
      section(describe_params<GS>(
                  "gates",
                  "One gate per pool, in order (gate k feeds pool k; its sill is the bed just upstream "
                  "of it).",
                  params_of(kGate)),
              "`[[gates]]`"));
  out.push_back(section(describe_params<SW>("spillway", "The free overfall ending the last pool (required).",
                                            params_of(kSpillway)),
                        "`[spillway]`"));
  out.push_back(section(
      describe_params<OP>("operating_point",
                          "The operating point the file was calibrated for (optional; a start-up check: the "
                          "steady state at these openings gives these levels). When the table is given, both "
                          "lists are, gate_opening_m with one entry per gate and level_m one per pool.",
                          params_of(kOperatingPoint)),
      "`[operating_point]`"));
  return out;
}

}  // namespace acequia::formats
