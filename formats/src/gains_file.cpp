#include "acequia/formats/gains_file.hpp"

#include "acequia/formats/atomic_file.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>
#include <sha2.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "acequia/formats/params.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/closed_loop.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/control/discretize.hpp"
#include "acequia/control/state_layout.hpp"

namespace acequia::formats {
namespace {
using acequia::us;
constexpr const char* kChecksumHeader = "\n[checksum]\n";

std::string num(double v) {
  return fmt::format("{:.17g}", v);
}

template <typename Seq>
std::string arr(const Seq& s, int n) {
  std::string o = "[";
  for (int i = 0; i < n; ++i) o += (i ? ", " : "") + fmt::format("{}", s[us(i)]);
  return o + "]";
}
template <typename Seq>
std::string arrd(const Seq& s, int n) {
  std::string o = "[";
  for (int i = 0; i < n; ++i) o += (i ? ", " : "") + num(s[us(i)]);
  return o + "]";
}
template <typename M>
std::string mat(const M& m, int rows, int cols) {
  std::string o = "[\n";
  for (int r = 0; r < rows; ++r) {
    o += "  [";
    for (int c = 0; c < cols; ++c) o += (c ? ", " : "") + num(m(r, c));
    o += "],\n";
  }
  return o + "]";
}
}  // namespace

std::string sha256_hex(const std::string& data) {
  // libmd (47 kB) rather than libcrypto (4.6 MB, locked whole into memory by mlockall) for one hash.
  char hex[SHA256_DIGEST_STRING_LENGTH];
  SHA256Data(reinterpret_cast<const std::uint8_t*>(data.data()), data.size(), hex);
  return hex;
}

std::string gains_to_text(const control::Gains& g) {
  std::string t;
  t += "# acequia gains file, written by acequia-design. Do not edit: the checksum at the end covers\n";
  t += "# every byte above it. Regenerate with acequia-design from the site and controller files.\n";
  t += "[provenance]\n";
  t += fmt::format("schema_version = {}\n", g.schema_version);
  t += fmt::format("tool = \"{}\"\n", g.tool_version);
  t += fmt::format("site = \"{}\"\n", g.site_name);
  t += fmt::format("design = \"{}\"\n", g.design_name);
  t += fmt::format("model_hash = \"{}\"\n\n", g.model_hash);
  t += "[dimensions]\n";
  t += fmt::format("n_pools = {}\nn_gates = {}\nn_states = {}\nn_rows = {}\n", g.n_pools, g.n_gates,
                   g.n_states, g.n_rows);
  t += fmt::format("ts_s = {}\nsensor_period_s = {}\n", num(g.ts_s), num(g.sensor_period_s));
  t += fmt::format("history_len = {}\n", arr(g.history_len, g.n_gates));
  t += fmt::format("n_groups = {}\nn_elements = {}\n", g.n_groups, g.n_elements);
  t += fmt::format("element_group = {}\nelement_coef = {}\n\n", arr(g.element_group, g.n_elements),
                   arrd(g.element_coef, g.n_elements));
  t += "[gpc]\n";
  t += fmt::format("n1 = {}\nhorizon = {}\ncontrol_horizon = {}\n", arr(g.n1, g.n_pools),
                   arr(g.horizon, g.n_pools), arr(g.control_horizon, g.n_gates));
  t += fmt::format("delta = {}\nlambda = {}\n", arrd(g.delta, g.n_pools), arrd(g.lambda, g.n_gates));
  // Written only when a pool has one, so a design without it keeps its bytes (and its checksum).
  bool has_ref = false;
  for (int p = 0; p < g.n_pools; ++p) has_ref = has_ref || g.reference_tau_s[us(p)] != 0.0;
  if (has_ref) t += fmt::format("reference_tau_s = {}\n", arrd(g.reference_tau_s, g.n_pools));
  bool has_dist = false;  // the same for plain GPC's disturbance model
  for (int p = 0; p < g.n_pools; ++p)
    has_dist = has_dist || g.disturbance_tau_s[us(p)] != 0.0 || g.disturbance_filter_tau_s[us(p)] != 0.0;
  if (has_dist)
    t += fmt::format("disturbance_tau_s = {}\ndisturbance_filter_tau_s = {}\n",
                     arrd(g.disturbance_tau_s, g.n_pools), arrd(g.disturbance_filter_tau_s, g.n_pools));
  t += fmt::format("row_pool = {}\nrow_j = {}\n", arr(g.row_pool, g.n_rows), arr(g.row_j, g.n_rows));
  t +=
      fmt::format("row_decay = {}\nrow_ramp = {}\n", arrd(g.row_decay, g.n_rows), arrd(g.row_ramp, g.n_rows));
  t += fmt::format("k0 = {}\n", mat(g.k0, g.n_gates, g.n_rows));
  t += fmt::format("phi = {}\n\n", mat(g.phi, g.n_rows, g.n_states));
  t += "[observer]\n";
  t += "poles_rad_s = [";
  for (int p = 0; p < g.n_pools; ++p) t += (p ? ", " : "") + arrd(g.obs_poles[us(p)], 3);
  t += "]\n";
  t += fmt::format("residual_pole_rad_s = {}\n", arrd(g.residual_pole, g.n_pools));
  t += fmt::format("estimate_lpf_tau_s = {}\n", num(g.estimate_lpf_tau_s));
  t += fmt::format("design = \"{}\"\n", g.obs_kind == 1 ? "noise" : "poles");
  t += fmt::format("noise_std_m = {}\n", arrd(g.obs_noise_std_m, g.n_pools));
  t += fmt::format("rate_step_m_s = {}\n", arrd(g.obs_rate_step_m_s, g.n_pools));
  t += fmt::format("rate_step_interval_s = {}\n", num(g.obs_rate_step_interval_s));
  t += "phi = [\n";
  for (int p = 0; p < g.n_pools; ++p) t += mat(g.obs_phi[us(p)], 3, 3) + ",\n";
  t += "]\nl = [\n";
  for (int p = 0; p < g.n_pools; ++p) {
    const auto& l = g.obs_l[us(p)];
    t += fmt::format("  [{}, {}, {}],\n", num(l(0)), num(l(1)), num(l(2)));
  }
  t += "]\n\n[constraints]\n";
  t += fmt::format("n_patterns = {}\n", g.n_patterns);
  t += "# k_pattern[mask]: first-move gains (gates x rows) with the gates of the mask held (bit g: gate g + "
       "1)\n";
  t += "k_pattern = [\n";
  for (int mk = 0; mk < g.n_patterns; ++mk) {
    t += "[\n";
    for (int gi = 0; gi < g.n_gates; ++gi) {
      t += "  [";
      for (int row = 0; row < g.n_rows; ++row)
        t += (row ? ", " : "") + num(g.k_pattern[us((mk * g.n_gates + gi) * g.n_rows + row)]);
      t += "],\n";
    }
    t += "],\n";
  }
  t += "]\n";
  t += "# k_total[mask]: the sum of all planned moves (gates x rows), same masks\n";
  t += "k_total = [\n";
  for (int mk = 0; mk < g.n_patterns; ++mk) {
    t += "[\n";
    for (int gi = 0; gi < g.n_gates; ++gi) {
      t += "  [";
      for (int row = 0; row < g.n_rows; ++row)
        t += (row ? ", " : "") + num(g.k_total[us((mk * g.n_gates + gi) * g.n_rows + row)]);
      t += "],\n";
    }
    t += "],\n";
  }
  t += "]\n";
  t += fmt::format("g_first = {}\n", mat(g.g_first, g.n_rows, g.n_gates));
  t += "\n[pi]\n";
  std::array<int, control::kMaxPools> gate1{};
  for (int p = 0; p < g.n_pools; ++p) gate1[us(p)] = g.pi_gate[us(p)] + 1;
  t += fmt::format("gate = {}\nkp = {}\nti_s = {}\nitse = {}\n", arr(gate1, g.n_pools),
                   arrd(g.pi_kp, g.n_pools), arrd(g.pi_ti_s, g.n_pools), arrd(g.pi_itse, g.n_pools));
  const std::string sum = sha256_hex(t);
  t += fmt::format("{}sha256 = \"{}\"\n", kChecksumHeader + 1, sum);
  return t;
}

void write_gains(const std::string& path, const control::Gains& g) {
  write_file_atomic_or_throw(path, gains_to_text(g), 0644);  // synced, the folder too
}

std::unique_ptr<control::Gains> load_gains(const std::string& path, const control::PlantModel& site,
                                           double expected_ts_s) {
  return parse_gains(path, read_file(path), site, expected_ts_s);
}

namespace {
// Refuses the gains file at `path`, naming the key and what is wrong with it.
[[noreturn]] void refuse(const std::string& path, const std::string& key, const std::string& what) {
  throw ConfigError(fmt::format("{}: {} {}", path, key, what));
}

// parse_gains' reader: one function per section (or per group of checks), called in the file's order,
// each filling *g and relying on what the ones before it read. Every refusal names the file and key.
struct GainsParser {
  using B = GainsBounds;
  const std::string& path;
  const TomlReader& r;
  const toml::table& root;
  const control::PlantModel& site;
  control::Gains* g;

  [[noreturn]] void bad(const std::string& key, const std::string& what) const { refuse(path, key, what); }
  // A plain number within [lo, hi] (an open end where asked), refused naming the key and the range.
  void within(const std::string& key, double v, double lo, double hi, bool lo_open, bool hi_open,
              const char* unit, const char* why = "") const {
    const bool ok = (lo_open ? v > lo : v >= lo) && (hi_open ? v < hi : v <= hi);
    if (!ok)
      bad(key, fmt::format("must be in {}{:g}, {:g}{}{}{}, got {}", lo_open ? "(" : "[", lo, hi,
                           hi_open ? ")" : "]", *unit != 0 ? std::string(" ") + unit : std::string(),
                           *why != 0 ? std::string(" (") + why + ")" : std::string(), v));
  }
  std::vector<long> ints(const toml::table& t, const char* key, const std::string& w, int n) const {
    auto v = r.integers(t, key, w);
    if (static_cast<int>(v.size()) != n)
      bad(join_key(w, key), fmt::format("must have {} entries, got {}", n, v.size()));
    return v;
  }
  std::vector<double> nums(const toml::table& t, const char* key, const std::string& w, int n) const {
    auto v = r.numbers(t, key, w);  // numbers() refuses NaN and Inf
    if (static_cast<int>(v.size()) != n)
      bad(join_key(w, key), fmt::format("must have {} entries, got {}", n, v.size()));
    return v;
  }
  template <typename Set>
  void matrix(const toml::table& t, const char* key, const std::string& w, int rows, int cols,
              Set set) const {
    const toml::array& a = r.array(t, key, w);
    const std::string k = join_key(w, key);
    if (static_cast<int>(a.size()) != rows) bad(k, fmt::format("must have {} rows, got {}", rows, a.size()));
    for (int i = 0; i < rows; ++i) {
      const toml::node* row = a.get(us(i));
      const std::string kr = fmt::format("{}[{}]", k, i);
      if (!row->is_array() || static_cast<int>(row->as_array()->size()) != cols)
        bad(kr, fmt::format("must be a row of {} numbers", cols));
      for (int j = 0; j < cols; ++j) {
        const double v = r.number_at(*row->as_array(), us(j), kr);
        if (std::abs(v) > B::kMaxMatrixEntry)
          bad(kr, fmt::format("column {} is {}, beyond the +-{:g} any design's entry stays within", j, v,
                              B::kMaxMatrixEntry));
        set(i, j, v);
      }
    }
  }
  // One pattern list of [constraints] (k_pattern, or k_total): n_patterns matrices of gates x rows.
  void read_patterns(const toml::table& cs, const char* key, std::vector<double>* out, bool first) const {
    const toml::array& a = r.array(cs, key, "constraints");
    const std::string kk = join_key("constraints", key);
    if (static_cast<int>(a.size()) != g->n_patterns)
      bad(kk, fmt::format("must have {} matrices, got {}", g->n_patterns, a.size()));
    out->assign(us(g->n_patterns * g->n_gates * g->n_rows), 0.0);
    for (int mk = 0; mk < g->n_patterns; ++mk) {
      const toml::node* m = a.get(us(mk));
      const std::string k = fmt::format("{}[{}]", kk, mk);
      if (!m->is_array() || static_cast<int>(m->as_array()->size()) != g->n_gates)
        bad(k, fmt::format("must be a matrix of {} rows (one per gate)", g->n_gates));
      for (int gi = 0; gi < g->n_gates; ++gi) {
        const toml::node* row = m->as_array()->get(us(gi));
        const std::string kr = fmt::format("{}[{}]", k, gi);
        if (!row->is_array() || static_cast<int>(row->as_array()->size()) != g->n_rows)
          bad(kr, fmt::format("must be a row of {} numbers", g->n_rows));
        const bool held = ((mk >> gi) & 1) != 0;
        for (int j = 0; j < g->n_rows; ++j) {
          const double v = r.number_at(*row->as_array(), us(j), kr);
          if (std::abs(v) > B::kMaxMatrixEntry)
            bad(kr, fmt::format("column {} is {}, beyond the +-{:g} any design's entry stays within", j, v,
                                B::kMaxMatrixEntry));
          if (held && v != 0.0)
            bad(kr, fmt::format("must be zero: gate {} is held in pattern {}, got {} in column {}", gi + 1,
                                mk, v, j));
          if (first && mk == 0 && v != g->k0(gi, j))
            bad(kr, fmt::format("column {} is {}, but pattern 0 (nothing held) must equal gpc.k0 ({})", j, v,
                                g->k0(gi, j)));
          (*out)[us((mk * g->n_gates + gi) * g->n_rows + j)] = v;
        }
      }
    }
  }

  void read_checksum(const std::string& body);
  void read_provenance();
  void read_dimensions(double expected_ts_s);
  void read_state_layout(const toml::table& dm);
  void read_gpc();
  void read_gpc_rows(const toml::table& gp);
  void read_observer();
  void check_row_prediction();
  void read_constraints();
  void read_pi();
  void check_closed_loop();
};

void GainsParser::read_checksum(const std::string& body) {
  r.allowed(root, {"provenance", "dimensions", "gpc", "observer", "constraints", "pi", "checksum"}, "");
  const toml::table& ck = r.table(root, "checksum", "");
  r.allowed(ck, {"sha256"}, "checksum");
  const std::string want = r.string(ck, "sha256", "checksum");
  const std::string have = sha256_hex(body);
  if (want != have)
    bad("checksum.sha256",
        fmt::format("does not match the contents (file says {}, contents hash to {})", want, have));
}

void GainsParser::read_provenance() {
  const toml::table& pv = r.table(root, "provenance", "");
  r.allowed(pv, {"schema_version", "tool", "site", "design", "model_hash"}, "provenance");
  g->schema_version = static_cast<int>(r.integer(pv, "schema_version", "provenance"));
  if (g->schema_version != control::kGainsSchemaVersion)
    bad("provenance.schema_version",
        fmt::format("is {}, this build reads {}", g->schema_version, control::kGainsSchemaVersion));
  g->tool_version = r.string(pv, "tool", "provenance");
  g->site_name = r.string(pv, "site", "provenance");
  g->design_name = r.string(pv, "design", "provenance");
  g->model_hash = r.string(pv, "model_hash", "provenance");
  const std::string mh = model_hash(site);
  if (g->model_hash != mh)
    bad("provenance.model_hash", fmt::format("is {}, but the site '{}' hashes to {}: the gains were designed "
                                             "for another plant model; rerun acequia-design",
                                             g->model_hash, site.site_name, mh));
}

void GainsParser::read_dimensions(double expected_ts_s) {
  const toml::table& dm = r.table(root, "dimensions", "");
  r.allowed(dm,
            {"n_pools", "n_gates", "n_states", "n_rows", "ts_s", "sensor_period_s", "history_len", "n_groups",
             "n_elements", "element_group", "element_coef"},
            "dimensions");
  g->n_pools = static_cast<int>(r.integer(dm, "n_pools", "dimensions"));
  g->n_gates = static_cast<int>(r.integer(dm, "n_gates", "dimensions"));
  if (g->n_pools != site.n_pools)
    bad("dimensions.n_pools", fmt::format("is {}, the site has {} pools", g->n_pools, site.n_pools));
  if (g->n_gates != site.n_gates)
    bad("dimensions.n_gates", fmt::format("is {}, the site has {} gates", g->n_gates, site.n_gates));
  g->ts_s = r.number(dm, "ts_s", "dimensions");
  g->sensor_period_s = r.number(dm, "sensor_period_s", "dimensions");
  if (!(g->ts_s > 0.0)) bad("dimensions.ts_s", fmt::format("must be > 0, got {}", g->ts_s));
  if (expected_ts_s > 0.0 && std::abs(g->ts_s - expected_ts_s) > 1e-12)
    bad("dimensions.ts_s",
        fmt::format("is {} s, the configuration runs the controller at {} s", g->ts_s, expected_ts_s));
  {
    std::string why;
    if (!control::check_period(site, g->ts_s, control::kMaxHistoryTs, "ts_s", &why))
      bad("dimensions.ts_s", why);
    if (!control::check_period(site, g->sensor_period_s, control::kMaxHistoryFine, "sensor_period_s", &why))
      bad("dimensions.sensor_period_s", why);
  }
  const double ratio = g->ts_s / g->sensor_period_s;
  if (ratio < 1.0 - 1e-9 || std::abs(ratio - std::round(ratio)) > 1e-9)
    bad("dimensions.sensor_period_s", fmt::format("must divide ts_s = {} exactly (and not exceed it), got {}",
                                                  g->ts_s, g->sensor_period_s));
  read_state_layout(dm);
  g->n_rows = static_cast<int>(r.integer(dm, "n_rows", "dimensions"));
  if (g->n_rows < 1 || g->n_rows > control::kMaxRows)
    bad("dimensions.n_rows", fmt::format("must be in 1..{}, got {}", control::kMaxRows, g->n_rows));
}

void GainsParser::read_state_layout(const toml::table& dm) {
  // The state layout follows from the site discretised at Ts: recompute and compare.
  control::StateLayout tm;
  std::string over;
  const bool fits = control::state_layout(site, g->ts_s, &tm, &over);
  const auto hist = r.integers(dm, "history_len", "dimensions");
  if (static_cast<int>(hist.size()) != g->n_gates)
    bad("dimensions.history_len", fmt::format("must have {} entries, got {}", g->n_gates, hist.size()));
  for (int gi = 0; gi < g->n_gates; ++gi) {
    if (hist[us(gi)] != tm.hist_len[us(gi)])
      bad(fmt::format("dimensions.history_len[{}]", gi),
          fmt::format("is {}, the site at ts_s = {} needs {}", hist[us(gi)], g->ts_s, tm.hist_len[us(gi)]));
    if (tm.hist_len[us(gi)] > control::kMaxHistoryTs)
      bad(fmt::format("dimensions.history_len[{}]", gi), "exceeds this build's capacity: " + over);
    g->history_len[us(gi)] = tm.hist_len[us(gi)];
  }
  g->n_groups = static_cast<int>(r.integer(dm, "n_groups", "dimensions"));
  if (g->n_groups != tm.n_groups)
    bad("dimensions.n_groups", fmt::format("is {}, the site has {} pole groups", g->n_groups, tm.n_groups));
  g->n_elements = static_cast<int>(r.integer(dm, "n_elements", "dimensions"));
  if (g->n_elements != tm.n_elements)
    bad("dimensions.n_elements",
        fmt::format("is {}, the site has {} elements", g->n_elements, tm.n_elements));
  {
    const auto eg = r.integers(dm, "element_group", "dimensions");
    const auto ec = r.numbers(dm, "element_coef", "dimensions");
    if (static_cast<int>(eg.size()) != tm.n_elements || static_cast<int>(ec.size()) != tm.n_elements)
      bad("dimensions.element_group",
          fmt::format("element_group and element_coef must have {} entries", tm.n_elements));
    for (int e = 0; e < tm.n_elements; ++e) {
      if (eg[us(e)] != tm.element_group[us(e)])
        bad(fmt::format("dimensions.element_group[{}]", e),
            fmt::format("is {}, the site gives {}", eg[us(e)], tm.element_group[us(e)]));
      g->element_group[us(e)] = tm.element_group[us(e)];
      // The coefficient that sums the element into its group's state: the site's c at Ts (the loop
      // forms its state with the file's, the stability check below with the site's: they must agree).
      const double want_c = tm.element_coef[us(e)];
      if (!(std::abs(ec[us(e)] - want_c) <= 1e-9 * std::max(std::abs(want_c), 1e-300)))
        bad(fmt::format("dimensions.element_coef[{}]", e),
            fmt::format("is {}, the site's element discretised at ts_s = {} gives {}", ec[us(e)], g->ts_s,
                        want_c));
      g->element_coef[us(e)] = ec[us(e)];
    }
  }
  if (!fits) bad("dimensions.n_states", "the site does not fit this build: " + over);
  const int n_states = tm.n_states;
  g->n_states = static_cast<int>(r.integer(dm, "n_states", "dimensions"));
  if (g->n_states != n_states)
    bad("dimensions.n_states",
        fmt::format("is {}, the site's controller state has {}", g->n_states, n_states));
}

void GainsParser::read_gpc() {
  const toml::table& gp = r.table(root, "gpc", "");
  r.allowed(gp,
            {"n1", "horizon", "control_horizon", "delta", "lambda", "reference_tau_s", "disturbance_tau_s",
             "disturbance_filter_tau_s", "row_pool", "row_j", "row_decay", "row_ramp", "k0", "phi"},
            "gpc");
  auto n1 = ints(gp, "n1", "gpc", g->n_pools);
  auto hz = ints(gp, "horizon", "gpc", g->n_pools);
  auto chz = ints(gp, "control_horizon", "gpc", g->n_gates);
  auto delta = nums(gp, "delta", "gpc", g->n_pools);
  auto lambda = nums(gp, "lambda", "gpc", g->n_gates);
  int rows = 0;
  for (int p = 0; p < g->n_pools; ++p) {
    if (hz[us(p)] < 1 || hz[us(p)] > control::kMaxHorizon)
      bad(fmt::format("gpc.horizon[{}]", p), fmt::format("must be in 1..{}", control::kMaxHorizon));
    if (n1[us(p)] < 1 || n1[us(p)] > control::kMaxHorizon)
      bad(fmt::format("gpc.n1[{}]", p),
          fmt::format("must be in 1..{} (the first sample of the pool's window), got {}",
                      control::kMaxHorizon, n1[us(p)]));
    within(fmt::format("gpc.delta[{}]", p), delta[us(p)], 0.0, B::kMaxWeight, true, false, "",
           "an output weight");
    g->n1[us(p)] = static_cast<int>(n1[us(p)]);
    g->horizon[us(p)] = static_cast<int>(hz[us(p)]);
    g->delta[us(p)] = delta[us(p)];
    rows += g->horizon[us(p)];
  }
  if (rows != g->n_rows)
    bad("dimensions.n_rows", fmt::format("is {}, the horizons add up to {}", g->n_rows, rows));
  for (int gi = 0; gi < g->n_gates; ++gi) {
    if (chz[us(gi)] < 1 || chz[us(gi)] > control::kMaxHorizon)
      bad(fmt::format("gpc.control_horizon[{}]", gi),
          fmt::format("must be in 1..{}, got {}", control::kMaxHorizon, chz[us(gi)]));
    within(fmt::format("gpc.lambda[{}]", gi), lambda[us(gi)], 0.0, B::kMaxWeight, true, false, "",
           "a move weight");
    g->control_horizon[us(gi)] = static_cast<int>(chz[us(gi)]);
    g->lambda[us(gi)] = lambda[us(gi)];
  }
  if (gp.contains("reference_tau_s")) {  // absent: no reference trajectory
    auto rt = nums(gp, "reference_tau_s", "gpc", g->n_pools);
    for (int p = 0; p < g->n_pools; ++p) {
      if (!(rt[us(p)] >= 0.0))
        bad(fmt::format("gpc.reference_tau_s[{}]", p),
            fmt::format("must be >= 0 (0: none), got {}", rt[us(p)]));
      within(fmt::format("gpc.reference_tau_s[{}]", p), rt[us(p)], 0.0, B::kMaxTimeConstantS, false, false,
             "s", "0: none; at most a day");
      g->reference_tau_s[us(p)] = rt[us(p)];
    }
  }
  // Absent: plain GPC holds the residual constant (the default).
  if (gp.contains("disturbance_tau_s")) {
    auto dt = nums(gp, "disturbance_tau_s", "gpc", g->n_pools);
    for (int p = 0; p < g->n_pools; ++p) g->disturbance_tau_s[us(p)] = dt[us(p)];
  }
  if (gp.contains("disturbance_filter_tau_s")) {
    auto df = nums(gp, "disturbance_filter_tau_s", "gpc", g->n_pools);
    for (int p = 0; p < g->n_pools; ++p) g->disturbance_filter_tau_s[us(p)] = df[us(p)];
  }
  for (int p = 0; p < g->n_pools; ++p) {
    const double tau = g->disturbance_tau_s[us(p)], tf = g->disturbance_filter_tau_s[us(p)];
    bool fk = false;
    if (const char* why = control::disturbance_model_error(tau, tf, &fk))
      bad(fmt::format("gpc.disturbance_{}tau_s[{}]", fk ? "filter_" : "", p),
          fmt::format("{}, got {} (disturbance_tau_s {}, disturbance_filter_tau_s {})", why, fk ? tf : tau,
                      tau, tf));
    within(fmt::format("gpc.disturbance_tau_s[{}]", p), tau, 0.0, B::kMaxTimeConstantS, false, false, "s",
           "0: the residual held; at most a day");
  }
  read_gpc_rows(gp);
}

void GainsParser::read_gpc_rows(const toml::table& gp) {
  auto rp = ints(gp, "row_pool", "gpc", g->n_rows);
  auto rj = ints(gp, "row_j", "gpc", g->n_rows);
  auto rd = nums(gp, "row_decay", "gpc", g->n_rows);
  auto rr = nums(gp, "row_ramp", "gpc", g->n_rows);
  // The rows are each pool's window in pool order, j = n1 .. n1 + horizon - 1 (the loop relies on it:
  // a row's neighbours are the same pool's next samples).
  for (int p = 0, i = 0; p < g->n_pools; ++p)
    for (int k = 0; k < g->horizon[us(p)]; ++k, ++i) {
      if (rp[us(i)] != p)
        bad(fmt::format("gpc.row_pool[{}]", i),
            fmt::format("is {}, the rows are each pool's window in pool order: pool index {} here", rp[us(i)],
                        p));
      if (rj[us(i)] != g->n1[us(p)] + k)
        bad(fmt::format("gpc.row_j[{}]", i),
            fmt::format("is {}, row {} of pool {}'s window starting at n1 = {} is j = {}", rj[us(i)], k,
                        p + 1, g->n1[us(p)], g->n1[us(p)] + k));
    }
  for (int i = 0; i < g->n_rows; ++i) {
    if (rp[us(i)] < 0 || rp[us(i)] >= g->n_pools)
      bad(fmt::format("gpc.row_pool[{}]", i), fmt::format("must be a pool index 0..{}", g->n_pools - 1));
    g->row_pool[us(i)] = static_cast<int>(rp[us(i)]);
    g->row_j[us(i)] = static_cast<int>(rj[us(i)]);
    g->row_decay[us(i)] = rd[us(i)];
    g->row_ramp[us(i)] = rr[us(i)];
  }
  g->k0.resize(g->n_gates, g->n_rows);
  matrix(gp, "k0", "gpc", g->n_gates, g->n_rows, [&](int i, int j, double v) { g->k0(i, j) = v; });
  g->phi.resize(g->n_rows, g->n_states);
  matrix(gp, "phi", "gpc", g->n_rows, g->n_states, [&](int i, int j, double v) { g->phi(i, j) = v; });
}

void GainsParser::read_observer() {
  const toml::table& ob = r.table(root, "observer", "");
  r.allowed(ob,
            {"poles_rad_s", "residual_pole_rad_s", "estimate_lpf_tau_s", "design", "noise_std_m",
             "rate_step_m_s", "rate_step_interval_s", "phi", "l"},
            "observer");
  {
    const std::string kind = r.string(ob, "design", "observer");
    if (kind != "poles" && kind != "noise")
      bad("observer.design", fmt::format("must be \"poles\" or \"noise\", got '{}'", kind));
    g->obs_kind = kind == "noise" ? 1 : 0;
    auto ns = nums(ob, "noise_std_m", "observer", g->n_pools);
    auto rs = nums(ob, "rate_step_m_s", "observer", g->n_pools);
    for (int p = 0; p < g->n_pools; ++p) {
      const control::Pool& pl = site.pools[us(p)];
      within(fmt::format("observer.noise_std_m[{}]", p), ns[us(p)], 0.0,
             B::kMaxNoiseSpanFraction * (pl.sensor_max_m - pl.sensor_min_m), false, false, "m",
             "at most a tenth of the pool's sensor range");
      within(fmt::format("observer.rate_step_m_s[{}]", p), rs[us(p)], 0.0, B::kMaxRateStepMS, false, false,
             "m/s");
      g->obs_noise_std_m[us(p)] = ns[us(p)];
      g->obs_rate_step_m_s[us(p)] = rs[us(p)];
    }
    g->obs_rate_step_interval_s = r.number(ob, "rate_step_interval_s", "observer");
    within("observer.rate_step_interval_s", g->obs_rate_step_interval_s, 0.0, B::kMaxRateStepIntervalS, true,
           false, "s", "at most a year");
  }
  matrix(ob, "poles_rad_s", "observer", g->n_pools, 3, [&](int i, int j, double v) {
    within(fmt::format("observer.poles_rad_s[{}][{}]", i, j), v, B::kMinObserverPoleRadS, 0.0, false, true,
           "rad/s", "a stable real pole");
    g->obs_poles[us(i)][us(j)] = v;
  });
  auto rpole = nums(ob, "residual_pole_rad_s", "observer", g->n_pools);
  for (int p = 0; p < g->n_pools; ++p) {
    within(fmt::format("observer.residual_pole_rad_s[{}]", p), rpole[us(p)], 0.0, B::kMaxResidualPoleRadS,
           false, false, "rad/s", "0: an integrating residual");
    g->residual_pole[us(p)] = rpole[us(p)];
  }
  g->estimate_lpf_tau_s = r.number(ob, "estimate_lpf_tau_s", "observer");
  within("observer.estimate_lpf_tau_s", g->estimate_lpf_tau_s, 0.0, B::kMaxTimeConstantS, false, false, "s",
         "0: no filter; at most a day");
  check_row_prediction();
  {
    const toml::array& a = r.array(ob, "phi", "observer");
    if (static_cast<int>(a.size()) != g->n_pools)
      bad("observer.phi", fmt::format("must have {} 3x3 matrices", g->n_pools));
    for (int p = 0; p < g->n_pools; ++p) {
      const toml::node* m = a.get(us(p));
      const std::string k = fmt::format("observer.phi[{}]", p);
      if (!m->is_array() || m->as_array()->size() != 3) bad(k, "must be a 3x3 matrix");
      for (int i = 0; i < 3; ++i) {
        const toml::node* row = m->as_array()->get(us(i));
        if (!row->is_array() || row->as_array()->size() != 3)
          bad(fmt::format("{}[{}]", k, i), "must be a row of 3 numbers");
        for (int j = 0; j < 3; ++j)
          g->obs_phi[us(p)](i, j) = r.number_at(*row->as_array(), us(j), fmt::format("{}[{}]", k, i));
      }
    }
  }
  matrix(ob, "l", "observer", g->n_pools, 3, [&](int i, int j, double v) { g->obs_l[us(i)](j) = v; });
}

void GainsParser::check_row_prediction() {
  // The rows' disturbance prediction follows from the residual pole: r e^(-a t), psi (1 - e^(-a t)) / a.
  for (int i = 0; i < g->n_rows; ++i) {
    const double a = g->residual_pole[us(g->row_pool[us(i)])], t = g->row_j[us(i)] * g->ts_s;
    const double decay = std::exp(-a * t), ramp = a == 0.0 ? t : -std::expm1(-a * t) / a;
    if (!(std::abs(g->row_decay[us(i)] - decay) <= 1e-9 * decay + 1e-15))
      bad(fmt::format("gpc.row_decay[{}]", i),
          fmt::format("is {}, the residual pole {} rad/s gives {} at j = {}", g->row_decay[us(i)], a, decay,
                      g->row_j[us(i)]));
    if (!(std::abs(g->row_ramp[us(i)] - ramp) <= 1e-9 * ramp + 1e-15))
      bad(fmt::format("gpc.row_ramp[{}]", i),
          fmt::format("is {}, the residual pole {} rad/s gives {} at j = {}", g->row_ramp[us(i)], a, ramp,
                      g->row_j[us(i)]));
  }
}

void GainsParser::read_constraints() {
  // Constraint patterns: one first-move gain matrix per set of held gates. Every dimension and value is
  // checked, and so is what the law relies on: a held gate's row is zero (it is never moved by its
  // pattern) and pattern 0 (nothing held) is the unconstrained k0.
  const toml::table& cs = r.table(root, "constraints", "");
  r.allowed(cs, {"n_patterns", "k_pattern", "k_total", "g_first"}, "constraints");
  g->n_patterns = static_cast<int>(r.integer(cs, "n_patterns", "constraints"));
  if (g->n_patterns != (1 << g->n_gates))
    bad("constraints.n_patterns", fmt::format("is {}, {} gates need 2^{} = {}", g->n_patterns, g->n_gates,
                                              g->n_gates, 1 << g->n_gates));
  read_patterns(cs, "k_pattern", &g->k_pattern, true);
  read_patterns(cs, "k_total", &g->k_total, false);
  g->g_first.resize(g->n_rows, g->n_gates);
  matrix(cs, "g_first", "constraints", g->n_rows, g->n_gates,
         [&](int i, int j, double v) { g->g_first(i, j) = v; });
}

void GainsParser::read_pi() {
  const toml::table& pi = r.table(root, "pi", "");
  r.allowed(pi, {"gate", "kp", "ti_s", "itse"}, "pi");
  auto pg = ints(pi, "gate", "pi", g->n_pools);
  auto kp = nums(pi, "kp", "pi", g->n_pools);
  auto ti = nums(pi, "ti_s", "pi", g->n_pools);
  auto itse = nums(pi, "itse", "pi", g->n_pools);
  for (int p = 0; p < g->n_pools; ++p) {
    if (pg[us(p)] < 1 || pg[us(p)] > g->n_gates)
      bad(fmt::format("pi.gate[{}]", p), fmt::format("must be a gate number 1..{}", g->n_gates));
    if (!(ti[us(p)] > 0.0)) bad(fmt::format("pi.ti_s[{}]", p), fmt::format("must be > 0, got {}", ti[us(p)]));
    within(fmt::format("pi.kp[{}]", p), kp[us(p)], 0.0, B::kMaxKp, true, false, "m/m",
           "m of gate travel per m of level error; the PI drives the gate that raises its pool");
    within(fmt::format("pi.ti_s[{}]", p), ti[us(p)], B::kMinTiPerTs * g->ts_s, B::kMaxTiS, false, false, "s",
           "a tenth of ts_s to a day");
    if (!(itse[us(p)] >= 0.0))
      bad(fmt::format("pi.itse[{}]", p),
          fmt::format("must be >= 0 (an integral of a square), got {}", itse[us(p)]));
    g->pi_gate[us(p)] = static_cast<int>(pg[us(p)]) - 1;
    g->pi_kp[us(p)] = kp[us(p)];
    g->pi_ti_s[us(p)] = ti[us(p)];
    g->pi_itse[us(p)] = itse[us(p)];
  }
}

void GainsParser::check_closed_loop() {
  // Whatever the checksum says, the file must stabilise the model it was made for: the nominal closed
  // loop of every law it carries, on the site's model (docs/SAFETY.md).
  control::ClosedLoopRadii cl;
  std::string why;
  if (!control::closed_loop_radii(site, *g, &cl, &why)) bad("gpc.k0", why);
  auto unstable = [&](const char* key, const char* law, double rho, const char* how) {
    if (!(rho < 1.0))
      bad(key,
          fmt::format("does not stabilise the site's model: the nominal {} closed loop has spectral radius "
                      "{:.6f} >= 1 ({}); redesign with acequia-design",
                      law, rho, how));
  };
  unstable("gpc.k0", "GPC", cl.gpc, "unconstrained, on the Ts model");
  for (int p = 0; p < g->n_pools; ++p)
    if (!(cl.observer[us(p)] < 1.0))
      bad(fmt::format("observer.l[{}]", p),
          fmt::format(
              "does not stabilise pool {}'s GPI observer: its error dynamics have spectral radius {:.6f} "
              ">= 1 per sensor period; redesign with acequia-design",
              p + 1, cl.observer[us(p)]));
  unstable("pi.kp", "PI", cl.pi, "every pool's PI closed at once on the whole model at ts_s");
}

}  // namespace

std::unique_ptr<control::Gains> parse_gains(const std::string& path, const std::string& text,
                                            const control::PlantModel& site, double expected_ts_s) {
  // Checksum first: a torn or edited file is refused before anything else is believed.
  const auto pos = text.rfind(kChecksumHeader);
  if (pos == std::string::npos) refuse(path, "checksum", "is missing (truncated file or not a gains file)");
  const std::string body = text.substr(0, pos + 1);
  TomlReader r(path, text);
  const toml::table& root = r.root();
  auto g = std::make_unique<control::Gains>();
  GainsParser parser{path, r, root, site, g.get()};
  parser.read_checksum(body);
  parser.read_provenance();
  parser.read_dimensions(expected_ts_s);
  parser.read_gpc();
  parser.read_observer();
  parser.read_constraints();
  parser.read_pi();
  parser.check_closed_loop();
  return g;
}

std::vector<SectionDoc> gains_reference() {
  using B = GainsBounds;
  using Row = SectionDoc::Row;
  auto num = [](double v) { return detail::number_text(v); };
  auto range = [&](const char* lo, double a, double b, const char* hi) {
    return fmt::format("in {}{}, {}{}", lo, num(a), num(b), hi);
  };
  const std::string day = num(B::kMaxTimeConstantS);
  std::vector<SectionDoc> out;
  out.push_back(SectionDoc{
      "pi",
      "Gains files (`gains.toml`, written by acequia-design): `[pi]`",
      "Checked after the checksum, whatever it says (docs/SAFETY.md). One entry per pool.",
      {Row{"kp", "number list", "(designed)", range("(", 0.0, B::kMaxKp, "]"), "m/m",
           "proportional gain: m of gate travel per m of level error; the designer tunes kp > 0 (each PI "
           "drives "
           "the gate that raises its pool); 1000 asks 1 m of travel for a 1 mm error"},
       Row{"ti_s", "number list", "(designed)",
           fmt::format("in [ts_s / {}, {}]", num(1.0 / B::kMinTiPerTs), num(B::kMaxTiS)), "s",
           "integral time: below a tenth of the control period each period's error is integrated more than "
           "ten "
           "times over; above a day no offset is removed within an operating day"},
       Row{"itse", "number list", "(designed)", ">= 0", "m^2 s^2",
           "the ITSE the tuning reached (provenance)"}}});
  out.push_back(SectionDoc{
      "gpc",
      "Gains files: `[gpc]` and `[dimensions]`",
      "Besides the dimensions the site dictates: the rows are each pool's window in pool order "
      "(row_pool, row_j "
      "= n1 .. n1 + horizon - 1), row_decay and row_ramp are what the residual pole gives, "
      "element_coef is the "
      "site's element discretised at ts_s (to 1e-9).",
      {Row{"delta", "number list", "(designed)", range("(", 0.0, B::kMaxWeight, "]"), "",
           "output weights (provenance of k0)"},
       Row{"lambda", "number list", "(designed)", range("(", 0.0, B::kMaxWeight, "]"), "",
           "move weights (provenance of k0)"},
       Row{"n1", "integer list", "(designed)", fmt::format("in 1..{}", control::kMaxHorizon), "",
           "first sample of each window"},
       Row{"control_horizon", "integer list", "(designed)", fmt::format("in 1..{}", control::kMaxHorizon), "",
           "per gate"},
       Row{"reference_tau_s", "number list", "(designed)", range("[", 0.0, B::kMaxTimeConstantS, "]"), "s",
           "reference trajectory (0: none; at most a day)"},
       Row{"disturbance_tau_s", "number list", "(designed)", range("[", 0.0, B::kMaxTimeConstantS, "]"), "s",
           "plain GPC's disturbance model (0: the residual held); its filter below it"},
       Row{"k0, phi (and every matrix of [observer] and [constraints])", "number matrix", "(designed)",
           fmt::format("within +-{}", num(B::kMaxMatrixEntry)), "",
           "the shipped designs' largest entry is below 2"}}});
  out.push_back(SectionDoc{
      "observer",
      "Gains files: `[observer]`",
      "The observers' own numbers; their gains must also make a stable estimator (below).",
      {Row{"poles_rad_s", "number matrix", "(designed)",
           fmt::format("in [{}, 0)", num(B::kMinObserverPoleRadS)), "rad/s",
           "stable real poles; faster than -100 rad/s is a deadbeat estimator at any sensor period"},
       Row{"residual_pole_rad_s", "number list", "(designed)", range("[", 0.0, B::kMaxResidualPoleRadS, "]"),
           "rad/s", "a canal pool's pole (0: an integrating residual)"},
       Row{"estimate_lpf_tau_s", "number", "(designed)", range("[", 0.0, B::kMaxTimeConstantS, "]"), "s",
           "low-pass of the rate estimate (0: none; at most a day)"},
       Row{"noise_std_m", "number list", "(designed)", "in [0, sensor range / 10]", "m",
           "the noise the design assumed"},
       Row{"rate_step_m_s", "number list", "(designed)", range("[", 0.0, B::kMaxRateStepMS, "]"), "m/s",
           "the noise design's offtake model"},
       Row{"rate_step_interval_s", "number", "(designed)", range("(", 0.0, B::kMaxRateStepIntervalS, "]"),
           "s", "... about once per this interval (at most a year)"}}});
  out.push_back(SectionDoc{
      "stability",
      "Gains files: the closed loops they promise",
      "At load (`acequia check`, `acequia run`, `acequia install-gains`) the nominal closed loop "
      "of every law "
      "the file carries is computed on the site's model with the loaded gains, and the file is "
      "refused (exit 2, "
      "naming it) when a spectral radius is >= 1, whatever the checksum; `acequia check` prints "
      "them. GPC: the "
      "unconstrained law on the Ts model (acequia-design's \"nominal closed-loop spectral "
      "radius\"); GPC+GPI: "
      "that and each pool's observer error dynamics over one control period; PI: every pool's PI "
      "closed at once "
      "on the whole Eq. 10 model at ts_s.",
      {Row{"gpc.k0", "matrix", "(designed)", "radius < 1", "", "the GPC loop"},
       Row{"observer.l", "matrix", "(designed)", "radius < 1", "", "each pool's GPI observer"},
       Row{"pi.kp, pi.ti_s", "number lists", "(designed)", "radius < 1", "", "every PI closed at once"}}});
  return out;
}

}  // namespace acequia::formats
