// acequia-identify: the canal's model from step tests. Reads a site and a trace of levels and gate
// openings, fits every pool/gate element (b0 s + b1)/(s + a) e^(-tau s) by least squares on the exact ZOH
// simulation, and writes the site file with the identified elements (ready for acequia-design) and a
// report. Offline; never part of the firmware.
#include <fmt/format.h>
#include "acequia/formats/atomic_file.hpp"
#include "acequia/hal/guarded_main.hpp"

#include <CLI/CLI.hpp>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/strict_number.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/offline/identify.hpp"

using namespace acequia;
namespace fs = std::filesystem;

namespace {

std::string sha256_file(const std::string& path) {
  try {
    return formats::sha256_hex(formats::read_file(path, 1U << 30));
  } catch (const formats::ConfigError&) {
    return "";
  }
}

// "t0:t1", either side may be empty.
bool parse_window(const std::string& w, double* t0, double* t1, std::string* err) {
  const auto c = w.find(':');
  if (c == std::string::npos) {
    *err =
        fmt::format("--window: '{}' is not t0:t1 (seconds of the trace's t_s; either side may be empty)", w);
    return false;
  }
  auto num = [&](const std::string& s, double* v) {
    if (s.empty()) return true;
    char* end = nullptr;
    *v = std::strtod(s.c_str(), &end);
    return end != s.c_str() && *end == '\0' && std::isfinite(*v);
  };
  if (!num(w.substr(0, c), t0) || !num(w.substr(c + 1), t1) || !(*t1 > *t0)) {
    *err = fmt::format("--window: '{}' is not t0:t1 with t0 < t1 (seconds)", w);
    return false;
  }
  return true;
}

// "P:G,G,..." (1-based): the gates acting on pool P.
bool parse_gates(const std::string& s, const control::PlantModel& site, std::vector<std::vector<int>>* pg,
                 std::string* err) {
  const auto c = s.find(':');
  auto bad = [&] {
    *err = fmt::format("--gates: '{}' is not POOL:GATE[,GATE...] with pool 1..{} and gates 1..{}", s,
                       site.n_pools, site.n_gates);
    return false;
  };
  if (c == std::string::npos) return bad();
  long pl = 0;
  if (!acequia::formats::parse_int(s.substr(0, c), 1, site.n_pools, &pl)) return bad();
  const int p = static_cast<int>(pl);
  std::vector<int> gates;
  std::stringstream ss(s.substr(c + 1));
  for (std::string g; std::getline(ss, g, ',');) {
    long gl = 0;
    if (!acequia::formats::parse_int(g, 1, site.n_gates, &gl)) return bad();
    const int gi = static_cast<int>(gl);
    gates.push_back(gi - 1);
  }
  if (gates.empty()) return bad();
  (*pg)[static_cast<std::size_t>(p - 1)] = gates;
  return true;
}

// What acequia-identify --help says.
const char* const kDescription =
    "acequia-identify: identify the canal's model from step tests.\n"
    "For every pool and every gate acting on it (the site's elements, or --gates) it fits\n"
    "  G(s) = (b0 s + b1)/(s + a) e^(-tau s)\n"
    "(a = 0: integrator-delay-zero; a > 0: self-regulating first order with a zero) by least squares on\n"
    "the exact ZOH simulation the controller uses, at the trace's sample period: each pool's level is the\n"
    "sum of its elements' responses to the recorded openings plus an offset. Delays are searched (grid,\n"
    "then refinement), and each element's structure is chosen by fit quality: first order replaces the\n"
    "integrator only if it lowers the pool's residual RMS by >= 1 % and its BIC by >= 10; b0 is dropped\n"
    "when the BIC does not get worse without it. With an immediate gain (b0) the samples fix a delay\n"
    "to its whole sample only (the fraction trades exactly against b0): such delays are reported at\n"
    "mid-sample and b0's standard error includes the trade. Openings are held at their mean over each\n"
    "period ((u_k + u_k+1)/2: a gate ramps between samples; --input-hold sample for gates that jump).\n"
    "A gate listed twice for a pool (--gates 1:1,1,2,3) gets a second element, first order without b0,\n"
    "fitted with the others after the first pass: a second time scale of that level's answer (a pool\n"
    "that answers at once and again as the next pool refills). It is kept only if it lowers the pool's\n"
    "residual RMS by >= 1 % and its BIC by >= 10; otherwise the identification is refused.\n\n"
    "Input: the trace CSV that acequia-sim writes: header 'controller,t_s,' then per pool p\n"
    "  h{p}_m,w{p}_m,u{p}_cmd_m,u{p}_pos_m,d{p}_est_m_s,mode{p}\n"
    "of which h{p}_m (pool p's measured level, absolute m) and u{g}_pos_m (gate g's measured opening,\n"
    "absolute m) are used, with t_s uniformly sampled. Rows of one controller are used (--controller,\n"
    "default the first). The window must start at rest: deviations are taken from its first sample.\n"
    "Each gate must be stepped (open loop) and held long enough for every pool to show its response.\n\n"
    "Output: --out, a complete site file (the site's gates, pools, levels, sensor ranges and offtakes,\n"
    "with the identified elements at full precision) that acequia-design takes as it is, written\n"
    "atomically; and a report (stdout, and --report): per element the parameters with standard errors,\n"
    "structure and why, the transfer function; per pool the residual RMS, R^2 and the window.\n\n"
    "Example:\n"
    "  acequia-identify --site deploy/sites/pac-upc/site.toml --trace out/id/trace.csv \\\n"
    "                   --out model.toml --report model-report.txt\n"
    "  acequia-design --site model.toml --controller deploy/sites/pac-upc/controller.toml --out "
    "gains.toml\n\n"
    "Checking a model on a record it was not fitted to (the small-signal test): --check TRACE (any\n"
    "number) simulates the identified model from that trace's openings and reports per pool R^2 and the\n"
    "residual; with --check-only the site file itself is the model checked and nothing is fitted or\n"
    "written (--trace, --out not needed). --min-r2 R makes a check below R on any pool exit 1.\n\n"
    "Exit status: 0 model written; 1 identification refused (the record does not excite an element, is\n"
    "too short, has NaN in the window, a non-uniform time axis, ...: the message says which); 2 bad input\n"
    "(unreadable files, a trace that does not match the site, bad options).";

// The command line.
struct CommandLine {
  std::string site_path, trace_path, out_path, report_path, controller, window;
  std::string structure = "auto", hold = "mean";
  std::vector<std::string> gates, checks;
  double max_delay_s = 300.0, min_r2 = -1.0, min_snr = 5.0;
  bool check_only = false;
};

// Reads the command line into *a; returns the exit status if the tool stops here (--help, --version,
// a bad or missing option).
std::optional<int> parse_arguments(int argc, char** argv, CommandLine* a) {
  CLI::App app{kDescription};
  app.add_option("--site", a->site_path, "site file (TOML): pools, gates, which gates act on which pool")
      ->required();
  auto* trace_opt = app.add_option("--trace", a->trace_path, "step-test trace (CSV, acequia-sim's format)");
  auto* out_opt = app.add_option("--out", a->out_path, "identified site file to write");
  app.add_option("--check", a->checks,
                 "also check the model on this trace (not used for the fit; repeatable)");
  app.add_flag("--check-only", a->check_only,
               "check the site file as it is on the --check traces; fit nothing");
  app.add_option("--min-snr", a->min_snr,
                 "an element's response must peak at this many residual RMS or it is refused (default 5)")
      ->check(CLI::PositiveNumber);
  app.add_option("--min-r2", a->min_r2, "with --check: exit 1 if a pool's R^2 is below this");
  app.add_option("--report", a->report_path, "also write the report to this file");
  app.add_option("--controller", a->controller, "rows of this controller column (default: the first row's)");
  app.add_option("--window", a->window, "fit window t0:t1 in the trace's seconds (either side may be empty)");
  app.add_option("--structure", a->structure, "auto (default), integrator or first-order for every element")
      ->check(CLI::IsMember({"auto", "integrator", "first-order"}));
  app.add_option("--gates", a->gates,
                 "POOL:GATE[,GATE...] (1-based): the gates acting on a pool (default: the site's); a gate "
                 "listed twice gets a second time scale");
  app.add_option("--max-delay", a->max_delay_s, "longest delay searched [s] (default 300)")
      ->check(CLI::PositiveNumber);
  app.add_option(
         "--input-hold", a->hold,
         "opening held over each period: mean (default: (u_k + u_k+1)/2, for gates that ramp) or sample")
      ->check(CLI::IsMember({"mean", "sample"}));
  app.set_version_flag("--version", std::string("acequia-identify ") + ACEQUIA_VERSION_STRING);
  CLI11_PARSE(app, argc, argv);
  if (a->check_only ? a->checks.empty() : (trace_opt->count() == 0 || out_opt->count() == 0)) {
    fmt::print(
        stderr, "acequia-identify: {}\n",
        a->check_only ? "--check-only needs at least one --check TRACE" : "--trace and --out are required");
    return 2;
  }
  return std::nullopt;
}

// The site file's description (empty if it has none).
std::string site_description(const std::string& site_path) {
  formats::TomlReader r(site_path);
  return r.string_or(r.table(r.root(), "site", ""), "description", "site", "");
}

// The identification's options from the command line; false (and the message printed) on a bad
// --window or --gates.
bool identify_options(const CommandLine& a, const control::PlantModel& site, control::IdentifyOptions* opt) {
  opt->max_delay_s = a.max_delay_s;
  opt->min_response_snr = a.min_snr;
  opt->structure = a.structure == "integrator"    ? control::StructureChoice::kIntegrator
                   : a.structure == "first-order" ? control::StructureChoice::kFirstOrder
                                                  : control::StructureChoice::kAuto;
  opt->input_hold = a.hold == "sample" ? control::InputHold::kSample : control::InputHold::kIntervalMean;
  std::string err;
  if (!a.window.empty() && !parse_window(a.window, &opt->window_t0_s, &opt->window_t1_s, &err)) {
    fmt::print(stderr, "acequia-identify: {}\n", err);
    return false;
  }
  if (!a.gates.empty()) {
    opt->pool_gates.assign(static_cast<std::size_t>(site.n_pools), {});
    for (int p = 0; p < site.n_pools; ++p)
      for (int i = 0; i < site.pools[static_cast<std::size_t>(p)].n_elements; ++i)
        opt->pool_gates[static_cast<std::size_t>(p)].push_back(
            site.pools[static_cast<std::size_t>(p)].elements[static_cast<std::size_t>(i)].gate);
    for (const auto& g : a.gates)
      if (!parse_gates(g, site, &opt->pool_gates, &err)) {
        fmt::print(stderr, "acequia-identify: {}\n", err);
        return false;
      }
  }
  return true;
}

// Checks of a model on records it was not fitted to; false if a pool is below --min-r2.
bool run_checks(const CommandLine& a, const control::PlantModel& model, const control::IdentifyOptions& o,
                std::string* text) {
  bool ok = true;
  for (const auto& path : a.checks) {
    const control::StepRecord r = control::read_trace_csv(path, model, a.controller);
    const control::ModelCheck c = control::check_model(model, r, o);
    *text += "\n" + control::format_check(c, model);
    for (const auto& pc : c.pools)
      if (a.min_r2 > -1.0 && !(pc.r2 >= a.min_r2)) {
        *text +=
            fmt::format("  FAILED: pool {} R^2 {:.6f} below --min-r2 {}\n", pc.pool + 1, pc.r2, a.min_r2);
        ok = false;
      }
  }
  return ok;
}

// --check-only: the site file as it is, checked on the --check traces.
int run_check_only(const CommandLine& a, const control::PlantModel& site,
                   const control::IdentifyOptions& opt) {
  std::string text;
  bool ok = false;
  try {
    ok = run_checks(a, site, opt, &text);
  } catch (const control::IdentifyError& e) {
    fmt::print(stderr, "acequia-identify: {}\n", e.what());
    return 1;
  }
  fmt::print("{}", text);
  if (!a.report_path.empty()) formats::write_file_atomic_or_throw(a.report_path, text);
  return ok ? 0 : 1;
}

// Provenance in the model file's header.
std::string provenance_header(const CommandLine& a, const control::Identification& id,
                              const std::string& sha) {
  std::string header = fmt::format(
      "Identified by acequia-identify {} from step tests; regenerate rather than edit.\n"
      "  site:  {}\n  trace: {} (sha256 {})\n  controller '{}', window {} .. {} s, {} samples at {} s\n",
      ACEQUIA_VERSION_STRING, a.site_path, a.trace_path, sha.empty() ? "?" : sha, id.controller, id.t0_s,
      id.t1_s, id.n_samples, id.period_s);
  for (const auto& pf : id.pools) {
    header +=
        fmt::format("  pool {}: residual RMS {:.4g} mm, R^2 {:.6f}", pf.pool + 1, 1e3 * pf.rms_m, pf.r2);
    header += "\n";
    for (const auto& ef : pf.elements) {
      const auto& e = ef.element;
      std::vector<std::string> se;
      if (ef.has_b0) se.push_back(fmt::format("b0 +-{:.2g}", ef.se_b0));
      se.push_back(fmt::format("b1 +-{:.2g}", ef.se_b1));
      if (e.a > 0.0) se.push_back(fmt::format("a +-{:.2g}", ef.se_a));
      se.push_back(std::isnan(ef.se_tau_s) ? std::string("tau to its one-sample cell")
                                           : fmt::format("tau +-{:.2g} s", ef.se_tau_s));
      std::string list;
      for (const auto& x : se) list += (list.empty() ? "" : ", ") + x;
      header += fmt::format("    gate {}: {} ({})\n", e.gate + 1, ef.structure, list);
    }
  }
  header +=
      "Gates, levels, sensor ranges and offtakes are the site's: a gate step test does not identify the\n"
      "offtake responses. Standard errors: report file / acequia-identify output.\n";
  return header;
}

// The model file (checked to load as a site before it replaces anything), then the report.
int write_outputs(const CommandLine& a, const std::string& text, const std::string& report, bool checks_ok) {
  // Check the file loads as a site before it replaces anything.
  const std::string check = a.out_path + ".check";
  formats::write_file_atomic_or_throw(check, text);
  try {
    (void)formats::load_site(check);
  } catch (const formats::ConfigError& e) {
    fs::remove(check);
    fmt::print(stderr, "acequia-identify: the identified model is not a valid site file (a bug): {}\n",
               e.what());
    return 2;
  }
  fs::remove(check);
  formats::write_file_atomic_or_throw(a.out_path, text);
  fmt::print("{}", report);
  if (!a.report_path.empty()) {
    formats::write_file_atomic_or_throw(a.report_path, report);
    fmt::print("  wrote {}\n", a.report_path);
  }
  fmt::print("  wrote {}\n", a.out_path);
  return checks_ok ? 0 : 1;
}

// The fit of the --trace, its report and checks, and the model file.
int identify_and_write(const CommandLine& a, const control::PlantModel& site,
                       const control::IdentifyOptions& opt, const std::string& description) {
  const control::StepRecord rec = control::read_trace_csv(a.trace_path, site, a.controller);
  control::Identification id;
  try {
    id = control::identify(site, rec, opt);
  } catch (const control::IdentifyError& e) {
    fmt::print(stderr, "acequia-identify: {}\n", e.what());
    return 1;
  }

  const std::string sha = sha256_file(a.trace_path);
  std::string report =
      fmt::format("acequia-identify {}: site '{}' ({} pools, {} gates) from {}\n", ACEQUIA_VERSION_STRING,
                  site.site_name, site.n_pools, site.n_gates, a.site_path);
  report += fmt::format("  trace {} (sha256 {})\n", a.trace_path, sha.empty() ? "?" : sha);
  report += control::format_report(id, site);
  bool checks_ok = true;
  try {
    control::IdentifyOptions copt = opt;
    copt.window_t0_s = -std::numeric_limits<double>::infinity();  // the fit's window is not the check's
    copt.window_t1_s = std::numeric_limits<double>::infinity();
    checks_ok = run_checks(a, id.model, copt, &report);
  } catch (const control::IdentifyError& e) {
    fmt::print(stderr, "acequia-identify: --check: {}\n", e.what());
    return 1;
  }

  const std::string header = provenance_header(a, id, sha);
  const std::string desc =
      fmt::format("{} (identified from {})", description.empty() ? site.site_name : description,
                  fs::path(a.trace_path).filename().string());
  const std::string text = control::site_toml(id.model, desc, header);
  return write_outputs(a, text, report, checks_ok);
}

}  // namespace

static int app_main(int argc, char** argv) {
  CommandLine a;
  if (const std::optional<int> stop = parse_arguments(argc, argv, &a)) return *stop;

  try {
    const control::PlantModel site = formats::load_site(a.site_path);
    const std::string description = site_description(a.site_path);
    control::IdentifyOptions opt;
    if (!identify_options(a, site, &opt)) return 2;
    if (a.check_only) return run_check_only(a, site, opt);
    return identify_and_write(a, site, opt, description);
  } catch (const formats::ConfigError& e) {
    fmt::print(stderr, "acequia-identify: {}\n", e.what());
    return 2;
  } catch (const control::TraceError& e) {
    fmt::print(stderr, "acequia-identify: {}\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    fmt::print(stderr, "acequia-identify: {}\n", e.what());
    return 2;
  }
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequia-identify", [&] { return app_main(argc, argv); });
}
