// acequia-sim: run a scenario against the simulated canal in virtual time through the firmware's
// control loop; write trace.csv, metrics.csv and plot.png to an output folder.
#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include "acequia/control/index.hpp"
#include "acequia/hal/guarded_main.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <sstream>

#include "acequia/formats/atomic_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/hydraulics_file.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/formats/scenario.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/sim/runner.hpp"

using namespace acequia;
namespace fs = std::filesystem;

namespace {
using acequia::us;

std::string fmt_or_empty(double v, bool show) {
  if (!show) return "";
  if (std::isinf(v)) return "inf";
  return fmt::format("{:.6g}", v);
}

// One row per controller and pool. The wear columns (gate_travel_m_per_h: distance the gate moved
// per hour of run; gate_reversals: its direction reversals) are those of `gate`, the gate that holds
// the pool (the design's PI gate: gate k for pool k on PAC-UPC).
void write_metrics(const std::string& path, const std::vector<sim::RunResult>& runs,
                   const control::Gains& g) {
  std::ostringstream f;
  f << "scenario,controller,pool,settling_2pct_s,settling_5pct_s,overshoot_pct,max_abs_dev_m,iae,itse,max_"
       "abs_du_m,"
       "max_abs_u_m,itae,rms_err_m,final_abs_dev_m,gate,gate_travel_m_per_h,gate_reversals,limits\n";
  for (const auto& r : runs)
    for (int p = 0; p < r.n_pools; ++p) {
      const auto& m = r.metrics[us(p)];
      const int gate = g.pi_gate[us(p)];
      f << fmt::format(
          "{},{},{},{},{},{},{},{:.6g},{:.6g},{:.6g},{:.6g},{:.6g},{:.6g},{:.6g},{},{:.6g},{},{}\n",
          r.scenario, control::law_name(r.law), p + 1, fmt_or_empty(m.settling_2pct_s, m.stepped),
          fmt_or_empty(m.settling_5pct_s, m.stepped), fmt_or_empty(m.overshoot_pct, m.stepped),
          fmt_or_empty(m.max_abs_dev_m, !m.stepped), m.iae, m.itse, r.max_abs_du_m[us(p)],
          r.max_abs_u_m[us(p)], m.itae, m.rms_m, r.final_abs_dev_m[us(p)], gate + 1,
          r.gate_travel_m_per_h[us(gate)], r.gate_reversals[us(gate)], control::limit_mode_name(r.limits));
    }
  formats::write_file_atomic_or_throw(path, f.str(), 0644);
}

// Trace columns, grouped by index k = 1, 2, ...: pool k's measured level and setpoint, gate k's
// command and measured position, pool k's disturbance estimate, gate k's mode (a group leaves out
// what the site does not have). Named for readers that map by name (acequia-identify: h{p}_m is pool
// p's measured level, u{g}_pos_m gate g's measured opening, both absolute m); for PAC-UPC (pool k fed
// by gate k) this is the historical layout h1_m,w1_m,u1_cmd_m,u1_pos_m,d1_est_m_s,mode1,...
std::vector<std::string> trace_columns(int np, int ng) {
  std::vector<std::string> c = {"controller", "t_s"};
  for (int k = 1; k <= std::max(np, ng); ++k) {
    if (k <= np) c.insert(c.end(), {fmt::format("h{}_m", k), fmt::format("w{}_m", k)});
    if (k <= ng) c.insert(c.end(), {fmt::format("u{}_cmd_m", k), fmt::format("u{}_pos_m", k)});
    if (k <= np) c.push_back(fmt::format("d{}_est_m_s", k));
    if (k <= ng) c.push_back(fmt::format("mode{}", k));
  }
  return c;
}

int column_of(const std::vector<std::string>& cols, const std::string& name) {  // 1-based (gnuplot)
  for (std::size_t i = 0; i < cols.size(); ++i)
    if (cols[i] == name) return static_cast<int>(i) + 1;
  return -1;
}

void write_trace(const std::string& path, const std::vector<sim::RunResult>& runs) {
  std::ostringstream f;
  const int np = runs.front().n_pools, ng = runs.front().n_gates;
  const auto cols = trace_columns(np, ng);
  for (std::size_t i = 0; i < cols.size(); ++i) f << (i ? "," : "") << cols[i];
  f << "\n";
  for (const auto& r : runs)
    for (const auto& row : r.trace) {
      f << control::law_name(r.law) << ',' << fmt::format("{:.1f}", row.t_s);
      for (int k = 0; k < std::max(np, ng); ++k) {
        if (k < np) f << fmt::format(",{:.6f},{:.6f}", row.level_m[us(k)], row.setpoint_m[us(k)]);
        if (k < ng) f << fmt::format(",{:.6f},{:.6f}", row.command_m[us(k)], row.position_m[us(k)]);
        if (k < np) f << fmt::format(",{:.6g}", row.dist_rate_m_s[us(k)]);
        if (k < ng) f << ',' << (row.mode[us(k)] != nullptr ? row.mode[us(k)] : "?");
      }
      f << "\n";
    }
  formats::write_file_atomic_or_throw(path, f.str(), 0644);
}

// One panel per pool (level and setpoint) and per gate (opening), every controller on the same axes.
bool write_plot(const fs::path& dir, const std::vector<sim::RunResult>& runs, const control::PlantModel& site,
                const control::Gains& g, const std::string& title) {
  const int np = site.n_pools;
  const auto cols = trace_columns(site.n_pools, site.n_gates);
  std::ostringstream f;
  f << "set terminal pngcairo size 1400," << 300 * np << " font 'sans,10'\n";
  f << "set output 'plot.png'\n";
  f << "set datafile separator ','\nset key top right\nset grid\n";
  f << fmt::format("set multiplot layout {},2 title '{}'\n", np, title);
  const char* colours[] = {"#1f4fd8", "#2ca02c", "#d62728", "#9467bd"};
  for (int p = 0; p < np; ++p) {
    const int col_h = column_of(cols, fmt::format("h{}_m", p + 1));
    const int col_w = column_of(cols, fmt::format("w{}_m", p + 1));
    f << fmt::format("set xlabel 't [min]'\nset ylabel 'level {} [m]'\n", p + 1);
    f << "plot ";
    for (std::size_t i = 0; i < runs.size(); ++i) {
      const char* law = control::law_name(runs[i].law);
      f << fmt::format(
          "'trace.csv' using ($2/60):(strcol(1) eq '{}' ? ${} : 1/0) with lines lw 1.5 lc rgb '{}' title "
          "'{} h{}', ",
          law, col_h, colours[i % 4], law, p + 1);
    }
    f << fmt::format(
        "'trace.csv' using ($2/60):(strcol(1) eq '{}' ? ${} : 1/0) with lines dt 2 lc rgb 'black' title "
        "'reference'\n",
        control::law_name(runs[0].law), col_w);
    const int gt = g.pi_gate[us(p)];
    const int col_u = column_of(cols, fmt::format("u{}_pos_m", gt + 1));
    f << fmt::format("set ylabel 'gate {} opening [m]'\n", gt + 1);
    f << "plot ";
    for (std::size_t i = 0; i < runs.size(); ++i) {
      const char* law = control::law_name(runs[i].law);
      f << fmt::format(
          "'trace.csv' using ($2/60):(strcol(1) eq '{}' ? ${} : 1/0) with lines lw 1.5 lc rgb '{}' title "
          "'{} u{}'{}",
          law, col_u, colours[i % 4], law, gt + 1, i + 1 < runs.size() ? ", " : "\n");
    }
  }
  f << "unset multiplot\n";
  formats::write_file_atomic_or_throw((dir / "plot.gp").string(), f.str(), 0644);
  const std::string cmd = fmt::format("cd '{}' && gnuplot plot.gp 2> gnuplot.err", dir.string());
  return std::system(cmd.c_str()) == 0;
}
// The command line.
struct SimOptions {
  std::string scenario_path, site_path, gains_path, controller = "all", out_dir, plant, hydraulics_path;
  double flow_scale = 0.0;
  bool no_plot = false;
  std::string limits = "patterns";
};

// The reference of the files acequia-sim reads besides the site and the gains (docs/CONFIG.md, after
// `acequia config-reference` and `acequia-design --config-reference`).
std::string config_reference() {
  std::vector<formats::SectionDoc> sections = formats::scenario_reference();
  for (auto& d : formats::hydraulics_reference()) sections.push_back(std::move(d));
  return formats::params_markdown("", "", sections);
}

void add_options(CLI::App& app, SimOptions& o) {
  // Before the required options are checked (CLI11 runs callbacks first), as --version.
  app.add_flag_callback(
      "--config-reference",
      [] {
        fmt::print("{}", config_reference());
        throw CLI::Success();
      },
      "print the scenario and hydraulics files' reference (Markdown, docs/CONFIG.md) and exit");
  app.add_option("--scenario", o.scenario_path, "scenario file (TOML)")->required();
  app.add_option("--site", o.site_path, "site file; default: the scenario's [scenario].site");
  app.add_option("--gains", o.gains_path, "gains file; default: gains.toml beside the site file");
  app.add_option("--controller", o.controller, "gpc-gpi, gpc, pi or all")->capture_default_str();
  app.add_option("--out", o.out_dir, "output folder (created)")->required();
  app.add_option("--plant", o.plant,
                 "linear (default) or saint-venant; default: the scenario's [plant] kind");
  app.add_option("--hydraulics", o.hydraulics_path,
                 "hydraulics file of the saint-venant plant; default: the scenario's, else hydraulics.toml "
                 "beside the site file");
  app.add_option("--flow-scale", o.flow_scale,
                 "operating flow as a multiple of the nominal one (saint-venant plant; default: the "
                 "scenario's, else 1)");
  app.add_flag("--no-plot", o.no_plot, "skip plot.png");
  app.add_option(
         "--limits", o.limits,
         "how the GPC meets the gate limits: patterns (the constraint-aware law, default), clip (the old "
         "clip-then-saturate) or qp (the online constrained QP baseline, offline only)")
      ->capture_default_str();
}

// The scenario with the command line's plant settings over its [plant] table; fills in o.site_path.
formats::Scenario load_scenario_for(SimOptions& o) {
  formats::Scenario sc = formats::load_scenario(o.scenario_path);
  if (o.site_path.empty()) o.site_path = sc.site_path;
  if (o.site_path.empty())
    throw formats::ConfigError(o.scenario_path + ": scenario.site is not set; pass --site");
  if (!o.plant.empty() && !sim_hal::parse_plant_kind(o.plant, &sc.plant_kind))
    throw formats::ConfigError(
        fmt::format("--plant: '{}' is not one of {}", o.plant, sim_hal::plant_kind_names()));
  if (!o.hydraulics_path.empty()) sc.hydraulics_path = o.hydraulics_path;
  if (sc.hydraulics_path.empty()) sc.hydraulics_path = formats::default_hydraulics_path(o.site_path);
  if (o.flow_scale != 0.0) {
    if (!(o.flow_scale > 0.0 && o.flow_scale <= 3.0))
      throw formats::ConfigError(fmt::format("--flow-scale: must be in (0, 3], got {}", o.flow_scale));
    sc.flow_scale = o.flow_scale;
  }
  return sc;
}

std::vector<control::Law> parse_laws(const std::string& controller) {
  std::vector<control::Law> laws;
  if (controller == "all") {
    laws = {control::Law::kGpcGpi, control::Law::kGpc, control::Law::kPi};
  } else {
    control::Law l;
    if (!control::parse_law(controller, &l) || l == control::Law::kHold)
      throw formats::ConfigError(
          fmt::format("--controller: '{}' is not one of gpc-gpi, gpc, pi, all", controller));
    laws = {l};
  }
  return laws;
}

std::vector<sim::RunResult> run_laws(const control::PlantModel& site, const control::Gains& gains,
                                     const formats::Scenario& sc, const std::vector<control::Law>& laws,
                                     const sim::RunOptions& opt) {
  std::vector<sim::RunResult> runs;
  for (auto l : laws) {
    fmt::print("  running {} over {:.0f} s of virtual time ...\n", control::law_name(l), sc.duration_s);
    runs.push_back(sim::run_scenario(site, gains, sc, l, opt));
    if (runs.size() == 1)
      for (const auto& w : runs.back().warnings) fmt::print("  WARNING: {}\n", w);
    if (runs.size() == 1 && sc.plant_kind != sim_hal::PlantKind::kLinear)
      fmt::print("  plant: {}\n", runs.back().plant);
    if (runs.back().plant_notices > 0)
      fmt::print("  plant notices: {} (latest: {})\n", runs.back().plant_notices, runs.back().last_notice);
  }
  return runs;
}

void print_summary(const std::vector<sim::RunResult>& runs) {
  fmt::print("\n  {:<8} {:>4} {:>12} {:>12} {:>10} {:>12} {:>10} {:>10} {:>14}\n", "ctrl", "pool",
             "settle2% [s]", "settle5% [s]", "overshoot%", "max|dev| [m]", "max|du| m", "max|u| m",
             "end|dev| [mm]");
  for (const auto& r : runs)
    for (int p = 0; p < r.n_pools; ++p) {
      const auto& m = r.metrics[us(p)];
      fmt::print("  {:<8} {:>4} {:>12} {:>12} {:>10} {:>12} {:>10.4f} {:>10.4f} {:>14.2f}\n",
                 control::law_name(r.law), p + 1, fmt_or_empty(m.settling_2pct_s, m.stepped),
                 fmt_or_empty(m.settling_5pct_s, m.stepped), fmt_or_empty(m.overshoot_pct, m.stepped),
                 fmt_or_empty(m.max_abs_dev_m, !m.stepped), r.max_abs_du_m[us(p)], r.max_abs_u_m[us(p)],
                 1000.0 * r.final_abs_dev_m[us(p)]);
    }
  fmt::print("  (end|dev|: mean |level - setpoint| over the last 5 min of the run)\n");
}

// Loads, runs every controller, writes the output folder. Throws on a bad input or a plant failure.
int simulate(SimOptions& o) {
  const formats::Scenario sc = load_scenario_for(o);
  const control::PlantModel site = formats::load_site(o.site_path);
  if (o.gains_path.empty()) o.gains_path = (fs::path(o.site_path).parent_path() / "gains.toml").string();
  const auto gains = formats::load_gains(o.gains_path, site);
  const std::vector<control::Law> laws = parse_laws(o.controller);
  fs::create_directories(o.out_dir);
  fmt::print("acequia-sim: scenario {} ({}), site '{}', gains '{}' ({})\n", sc.name, sc.description,
             site.site_name, gains->design_name, o.gains_path);
  if (sc.gain_scale != 1.0 || sc.delay_scale != 1.0)
    fmt::print("  plant perturbed: gains x{}, delays x{} against the design model\n", sc.gain_scale,
               sc.delay_scale);
  sim::RunOptions opt;
  opt.keep_trace = true;
  if (!control::parse_limit_mode(o.limits, &opt.limits))
    throw formats::ConfigError(fmt::format("--limits: '{}' is not one of patterns, clip, qp", o.limits));
  const std::vector<sim::RunResult> runs = run_laws(site, *gains, sc, laws, opt);
  const std::string& out_dir = o.out_dir;
  write_trace((fs::path(out_dir) / "trace.csv").string(), runs);
  write_metrics((fs::path(out_dir) / "metrics.csv").string(), runs, *gains);
  print_summary(runs);
  fmt::print("\n  wrote {}/trace.csv and {}/metrics.csv\n", out_dir, out_dir);
  if (!o.no_plot) {
    if (write_plot(out_dir, runs, site, *gains, sc.name + ": " + sc.description))
      fmt::print("  wrote {}/plot.png\n", out_dir);
    else
      fmt::print("  WARNING: gnuplot failed (see {}/gnuplot.err); no plot written\n", out_dir);
  }
  return 0;
}
}  // namespace

static int app_main(int argc, char** argv) {
  CLI::App app{
      "acequia-sim: run a scenario against the simulated canal, in virtual time (as fast as possible),\n"
      "through the same control loop the firmware runs.\n\n"
      "The canal is the linear Eq. 10 plant of the site (default) or the Saint-Venant plant of a\n"
      "hydraulics file (--plant saint-venant; hydraulics.toml beside the site file unless --hydraulics\n"
      "or the scenario's [plant] hydraulics names one), optionally at another operating flow\n"
      "(--flow-scale). The command line wins over the scenario's [plant] table.\n\n"
      "Writes to --out: trace.csv (every sensor tick: per pool p the measured level h{p}_m and setpoint\n"
      "w{p}_m and disturbance estimate d{p}_est_m_s, per gate g the command u{g}_cmd_m, the measured\n"
      "opening u{g}_pos_m and what drives it, mode{g}), metrics.csv (one row per controller and pool)\n"
      "and plot.png.\n\n"
      "Example:\n"
      "  acequia-sim --scenario deploy/sites/pac-upc/scenarios/s1_pool1_step.toml --controller all --out "
      "out/s1\n"
      "  acequia-sim --scenario deploy/sites/pac-upc/scenarios/s1_pool1_step.toml --plant saint-venant \\\n"
      "              --flow-scale 0.7 --out out/s1-sv-70\n\n"
      "Exit status: 0 ran, 2 bad input (the message names the file and the key), 3 the plant refused to\n"
      "go on (a pool ran dry, near-critical flow, the solver failed: the message names pool, node, time)."};
  app.set_version_flag("--version", std::string("acequia-sim ") + ACEQUIA_VERSION_STRING);
  SimOptions o;
  add_options(app, o);
  CLI11_PARSE(app, argc, argv);

  try {
    return simulate(o);
  } catch (const sim::PlantFailure& e) {
    fmt::print(stderr, "acequia-sim: {}\n", e.what());
    return 3;
  } catch (const formats::ConfigError& e) {
    fmt::print(stderr, "acequia-sim: {}\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    fmt::print(stderr, "acequia-sim: {}\n", e.what());
    return 2;
  }
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequia-sim", [&] { return app_main(argc, argv); });
}
