// identify(): the record's checks and the flow of the fit (each pool in identify_pool.cpp, the
// least squares in identify_fit.cpp); check_model(): a model against a record.
#include "acequia/offline/identify.hpp"

#include <fmt/format.h>

#include <Eigen/Dense>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <string>
#include <utility>
#include <vector>

#include "acequia/control/discretize.hpp"
#include "acequia/control/index.hpp"
#include "identify_internal.hpp"

namespace acequia::control {
namespace {

using identify_detail::element_label;
using identify_detail::element_name;
using identify_detail::ix;
using identify_detail::join;
using identify_detail::kNaN;
using identify_detail::Vec;

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

// Refusal with every problem found, one per line.
[[noreturn]] void refuse(const std::string& source, const std::vector<std::string>& problems) {
  std::string msg = fmt::format("{}: cannot identify from this record:", source);
  for (const auto& p : problems) msg += "\n  - " + p;
  throw IdentifyError(msg);
}

// The record's name in messages: its file and controller.
std::string record_source(const StepRecord& rec) {
  return (rec.source.empty() ? std::string("record") : rec.source) +
         (rec.controller.empty() ? std::string() : fmt::format(" (controller '{}')", rec.controller));
}

// The file line of sample k (header = line 1), and the columns of pool p's level and gate g's opening.
long record_line(const StepRecord& rec, long k) {
  return rec.line.empty() ? k + 2 : rec.line[us(k)];
}
std::string level_name(const StepRecord& rec, int p) {
  return p < static_cast<int>(rec.level_names.size()) ? rec.level_names[us(p)] : fmt::format("h{}_m", p + 1);
}
std::string opening_name(const StepRecord& rec, int g) {
  return g < static_cast<int>(rec.opening_names.size()) ? rec.opening_names[us(g)]
                                                        : fmt::format("u{}_pos_m", g + 1);
}

// The record's series against the site, and the options, before its data are looked at.
void check_record(const PlantModel& site, const StepRecord& rec, const IdentifyOptions& opt,
                  const std::string& src) {
  const int np = site.n_pools, ng = site.n_gates;
  if (static_cast<int>(rec.level_m.size()) != np || static_cast<int>(rec.opening_m.size()) != ng)
    throw IdentifyError(
        fmt::format("{}: the record has {} level and {} opening series, the site '{}' has {} "
                    "pools and {} gates",
                    src, rec.level_m.size(), rec.opening_m.size(), site.site_name, np, ng));
  const long n_all = static_cast<long>(rec.t_s.size());
  for (const auto& v : rec.level_m)
    if (static_cast<long>(v.size()) != n_all) throw IdentifyError(src + ": series of unequal length");
  for (const auto& v : rec.opening_m)
    if (static_cast<long>(v.size()) != n_all) throw IdentifyError(src + ": series of unequal length");
  if (n_all < 3) refuse(src, {fmt::format("only {} samples", n_all)});
  if (!(opt.feedthrough_delay_fraction > 0.0 && opt.feedthrough_delay_fraction <= 1.0))
    throw IdentifyError(
        fmt::format("feed-through delay fraction must be in (0, 1], got {}", opt.feedthrough_delay_fraction));
}

// Time axis: finite, strictly increasing, uniform (within the 0.1 s of acequia-sim's printed times).
// Returns the record's period.
double check_time_axis(const StepRecord& rec, const std::string& src) {
  const long n_all = static_cast<long>(rec.t_s.size());
  auto line = [&](long k) { return record_line(rec, k); };
  for (long k = 0; k < n_all; ++k)
    if (!std::isfinite(rec.t_s[us(k)]))
      refuse(src, {fmt::format("line {}: t_s is {}", line(k), rec.t_s[us(k)])});
  std::vector<double> dts;
  for (long k = 1; k < n_all; ++k) {
    const double dt = rec.t_s[us(k)] - rec.t_s[us(k - 1)];
    if (!(dt > 0.0))
      refuse(src, {fmt::format("time does not increase at line {}: t_s = {} after {} on line {}", line(k),
                               rec.t_s[us(k)], rec.t_s[us(k - 1)], line(k - 1))});
    dts.push_back(dt);
  }
  const double T0 = median(dts);
  const double tol = std::min(0.3 * T0, std::max(1e-3 * T0, 0.051));
  for (long k = 1; k < n_all; ++k)
    if (std::abs(dts[us(k - 1)] - T0) > tol)
      refuse(src,
             {fmt::format("non-uniform time at line {}: step {} s from t_s = {} to {}, the record's period "
                          "is {} s (a missing, repeated or late sample?)",
                          line(k), dts[us(k - 1)], rec.t_s[us(k - 1)], rec.t_s[us(k)], T0)});
  const double T = (rec.t_s.back() - rec.t_s.front()) / static_cast<double>(n_all - 1);
  for (long k = 0; k < n_all; ++k)
    if (std::abs(rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T) > tol)
      refuse(src, {fmt::format("non-uniform time at line {}: t_s = {} is off the record's {} s grid by {} s",
                               line(k), rec.t_s[us(k)], T,
                               rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T)});
  return T;
}

// The samples k0 .. k1 of the record that are fitted: n of them, from t0 to t1 [s].
struct Window {
  long k0 = 0, k1 = 0, n = 0;
  double t0 = 0.0, t1 = 0.0;
};
Window find_window(const StepRecord& rec, const IdentifyOptions& opt, const std::string& src) {
  const long n_all = static_cast<long>(rec.t_s.size());
  long k0 = 0, k1 = n_all - 1;
  while (k0 < n_all && rec.t_s[us(k0)] < opt.window_t0_s - 1e-9) ++k0;
  while (k1 >= 0 && rec.t_s[us(k1)] > opt.window_t1_s + 1e-9) --k1;
  if (k1 - k0 + 1 < 2)
    refuse(src, {fmt::format("the window {}:{} s holds no samples of the record (t_s = {} .. {} s)",
                             opt.window_t0_s, opt.window_t1_s, rec.t_s.front(), rec.t_s.back())});
  const long n = k1 - k0 + 1;
  const double t0 = rec.t_s[us(k0)], t1 = rec.t_s[us(k1)];
  return Window{k0, k1, n, t0, t1};
}

// Which gates act on which pool.
std::vector<std::vector<int>> gates_of_pools(const PlantModel& site, const IdentifyOptions& opt,
                                             const std::string& src) {
  const int np = site.n_pools, ng = site.n_gates;
  std::vector<std::vector<int>> pg = opt.pool_gates;
  if (pg.empty()) {
    pg.assign(us(np), {});
    for (int p = 0; p < np; ++p)
      for (int i = 0; i < site.pools[us(p)].n_elements; ++i)
        pg[us(p)].push_back(site.pools[us(p)].elements[us(i)].gate);
  }
  std::vector<std::string> bad;
  if (static_cast<int>(pg.size()) != np)
    bad.push_back(fmt::format("the gate assignment lists {} pools, the site has {}", pg.size(), np));
  std::vector<bool> used(us(ng), false);
  for (std::size_t p = 0; p < pg.size() && static_cast<int>(p) < np; ++p) {
    if (pg[p].empty() || static_cast<int>(pg[p].size()) > kMaxElementsPerPool)
      bad.push_back(fmt::format("pool {}: needs 1..{} gates acting on it, got {}", p + 1, kMaxElementsPerPool,
                                pg[p].size()));
    for (std::size_t i = 0; i < pg[p].size(); ++i) {
      const int g = pg[p][i];
      if (g < 0 || g >= ng) {
        bad.push_back(fmt::format("pool {}: gate {} does not exist (the site has {})", p + 1, g + 1, ng));
        continue;
      }
      if (std::count(pg[p].begin(), pg[p].begin() + static_cast<std::ptrdiff_t>(i), g) >= 2)
        bad.push_back(
            fmt::format("pool {}: gate {} listed three times (twice: a second time scale)", p + 1, g + 1));
      used[us(g)] = true;
    }
  }
  for (int g = 0; g < ng && bad.empty(); ++g)
    if (!used[us(g)])
      bad.push_back(fmt::format("gate {} acts on no pool (the site file would be refused)", g + 1));
  if (!bad.empty()) refuse(src, bad);
  return pg;
}

// Data: NaN rows in the window.
void check_nan_rows(const PlantModel& site, const StepRecord& rec, const Window& w, const std::string& src) {
  const int np = site.n_pools, ng = site.n_gates;
  const long k0 = w.k0, k1 = w.k1;
  auto line = [&](long k) { return record_line(rec, k); };
  auto lname = [&](int p) { return level_name(rec, p); };
  auto uname = [&](int g) { return opening_name(rec, g); };
  std::vector<std::string> problems;
  long nan_rows = 0;
  for (long k = k0; k <= k1; ++k) {
    std::vector<std::string> cols;
    for (int p = 0; p < np; ++p)
      if (!std::isfinite(rec.level_m[us(p)][us(k)])) cols.push_back(lname(p));
    for (int g = 0; g < ng; ++g)
      if (!std::isfinite(rec.opening_m[us(g)][us(k)])) cols.push_back(uname(g));
    if (cols.empty()) continue;
    if (++nan_rows <= 5)
      problems.push_back(fmt::format("line {} (t_s = {}): {} {} NaN or missing", line(k), rec.t_s[us(k)],
                                     join(cols, ", "), cols.size() == 1 ? "is" : "are"));
  }
  if (nan_rows > 5) problems.push_back(fmt::format("... {} rows with NaN in the window in all", nan_rows));
  if (nan_rows > 0) problems.push_back("choose a --window that avoids them, or repair the record");
  if (!problems.empty()) refuse(src, problems);
}

// The gates' opening deviations from the window's start (as the simulation holds them), how far
// [m] and when [s] each first moved.
struct GateInputs {
  std::vector<Vec> du;
  std::vector<double> move, first_move;
};

// Excitation: a gate that acts on a pool must move clearly in the window.
GateInputs gate_inputs(const PlantModel& site, const StepRecord& rec, const IdentifyOptions& opt,
                       const std::vector<std::vector<int>>& pg, const Window& w, const std::string& src) {
  const int np = site.n_pools, ng = site.n_gates;
  const long k0 = w.k0, n = w.n;
  const double t0 = w.t0, t1 = w.t1;
  auto uname = [&](int g) { return opening_name(rec, g); };
  std::vector<std::string> problems;
  std::vector<Vec> du(us(ng));
  std::vector<double> move(us(ng)), first_move(us(ng), kNaN), noise(us(ng));
  std::vector<bool> gate_used(us(ng), false);
  for (const auto& v : pg)
    for (int g : v) gate_used[us(g)] = true;
  for (int g = 0; g < ng; ++g) {
    Vec d(ix(n));
    const double u0 = rec.opening_m[us(g)][us(k0)];
    for (long k = 0; k < n; ++k) d(ix(k)) = rec.opening_m[us(g)][us(k0 + k)] - u0;
    // Sample noise of the opening: the robust spread of first differences (steps are rare).
    std::vector<double> diffs;
    for (long k = 1; k < n; ++k) diffs.push_back(std::abs(d(ix(k)) - d(ix(k - 1))));
    noise[us(g)] = 1.4826 * median(diffs) / std::sqrt(2.0);
    move[us(g)] = d.cwiseAbs().maxCoeff();
    for (long k = 0; k < n; ++k)
      if (std::abs(d(ix(k))) > 0.25 * move[us(g)] && move[us(g)] > 0.0) {
        first_move[us(g)] = rec.t_s[us(k0 + k)];
        break;
      }
    du[us(g)] = d;
    if (opt.input_hold == InputHold::kIntervalMean)
      for (long k = 0; k + 1 < n; ++k) du[us(g)](ix(k)) = 0.5 * (d(ix(k)) + d(ix(k + 1)));
    const double need = std::max(opt.min_gate_move_m, opt.gate_noise_ratio * noise[us(g)]);
    if (gate_used[us(g)] && !(move[us(g)] >= need)) {
      std::vector<std::string> els;
      for (int p = 0; p < np; ++p)
        for (int gg : pg[us(p)])
          if (gg == g) els.push_back(element_name(p, g));
      problems.push_back(
          fmt::format("gate {} ('{}', column {}) moves at most {:.4g} m in the window {} .. {} s (needs >= "
                      "{:.4g} m: {} m and "
                      "{}x its sample noise {:.2g} m): the step test does not excite {}",
                      g + 1, site.gates[us(g)].name, uname(g), move[us(g)], t0, t1, need, opt.min_gate_move_m,
                      opt.gate_noise_ratio, noise[us(g)], join(els, ", ")));
    }
  }
  if (!problems.empty()) refuse(src, problems);
  return GateInputs{std::move(du), std::move(move), std::move(first_move)};
}

// After the fit: each element must stand out of the noise, and the window must hold its response.
void check_fits(const Identification& id, const IdentifyOptions& opt, const Window& w,
                std::vector<std::string>& problems) {
  const double t0 = w.t0, t1 = w.t1;
  for (const auto& pf : id.pools)
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      const std::string nm = fmt::format(
          "{} (gate {} on pool {})",
          element_label(pf.pool, pf.elements, i, [](const ElementFit& f) { return f.element.gate; }),
          e.gate + 1, pf.pool + 1);
      if (ef.response_peak_m < opt.min_response_snr * pf.rms_m)
        problems.push_back(fmt::format(
            "{}: its response peaks at {:.3g} mm, under {}x the residual RMS {:.3g} mm: the step "
            "test does not excite it enough to identify it (or gate {} does not act on pool {})",
            nm, 1e3 * ef.response_peak_m, opt.min_response_snr, 1e3 * pf.rms_m, e.gate + 1, pf.pool + 1));
      // Time constant: the pole's if the window shows it, else (an integrator, or a pole slower than the
      // window, which acts as one) the time the ramp needs to match the immediate step, |b0/b1|.
      // An integrator whose ramp is slow against its jump (|b0/b1| long: a near-static element, as a
      // hydraulic pool's fast answer to its downstream gate is) need not be followed that long: it is
      // enough that the ramp grows out of the noise, to min_response_snr residual RMS.
      const bool pole_seen = e.a > 0.0 && 1.0 / e.a <= t1 - t0;
      double need = e.tau_s;
      if (pole_seen) {
        need += opt.settle_time_constants / e.a;
      } else if (e.b1 != 0.0) {
        const double t_jump = opt.settle_time_constants * std::abs(e.b0 / e.b1);
        const double t_seen = opt.min_response_snr * pf.rms_m / (std::abs(e.b1) * ef.gate_move_m);
        need += std::min(t_jump, t_seen);
      }
      const double tc = (need - e.tau_s) / opt.settle_time_constants;
      const double have = t1 - ef.gate_first_move_s;
      if (have < need)
        problems.push_back(
            fmt::format("the record is too short for {}: it needs tau + {} time constants = {:.0f} + {} x "
                        "{:.0f} = {:.0f} s after "
                        "gate {} first moves (t = {} s), the window ends {:.0f} s later",
                        nm, opt.settle_time_constants, e.tau_s, opt.settle_time_constants, tc, need,
                        e.gate + 1, ef.gate_first_move_s, have));
    }
}

}  // namespace

// ---- identification ----

Identification identify(const PlantModel& site, const StepRecord& rec, const IdentifyOptions& opt) {
  const auto clock0 = std::chrono::steady_clock::now();
  const std::string src = record_source(rec);
  check_record(site, rec, opt, src);
  const double T = check_time_axis(rec, src);

  // Window.
  const Window w = find_window(rec, opt, src);
  const long n = w.n;
  const double t0 = w.t0, t1 = w.t1;

  const std::vector<std::vector<int>> pg = gates_of_pools(site, opt, src);

  // Data: NaN rows, length, excitation.
  check_nan_rows(site, rec, w, src);
  const double dur = t1 - t0;
  if (dur < opt.min_record_s || n < opt.min_samples)
    refuse(src,
           {fmt::format("the record is too short: the window {} .. {} s is {} s ({} samples), identification "
                        "needs at least {} s and {} samples",
                        t0, t1, dur, n, opt.min_record_s, opt.min_samples)});
  const GateInputs in = gate_inputs(site, rec, opt, pg, w, src);

  Identification id;
  id.source = src;
  id.controller = rec.controller;
  id.period_s = T;
  id.t0_s = t0;
  id.t1_s = t1;
  id.n_samples = n;
  id.options = opt;
  id.model = site;

  // Pole range: from a time constant of 20 windows (indistinguishable from an integrator) to 2 samples.
  const double a_lo = 0.05 / dur, a_hi = 0.5 / T;
  const identify_detail::FitContext ctx{.rec = rec,
                                        .opt = opt,
                                        .k0 = w.k0,
                                        .n = n,
                                        .period_s = T,
                                        .t1_s = t1,
                                        .a_lo = a_lo,
                                        .a_hi = a_hi,
                                        .du = in.du,
                                        .move = in.move,
                                        .first_move = in.first_move};
  std::vector<std::string> problems;
  for (int p = 0; p < site.n_pools; ++p)
    id.pools.push_back(identify_detail::fit_pool(ctx, p, pg[us(p)], id.model.pools[us(p)], problems));

  check_fits(id, opt, w, problems);
  if (!problems.empty()) refuse(src, problems);
  id.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - clock0).count();
  return id;
}

// ---- checking a model against a record ----

ModelCheck check_model(const PlantModel& model, const StepRecord& rec, const IdentifyOptions& opt) {
  const int np = model.n_pools, ng = model.n_gates;
  const std::string src = rec.source.empty() ? std::string("record") : rec.source;
  if (static_cast<int>(rec.level_m.size()) != np || static_cast<int>(rec.opening_m.size()) != ng)
    throw IdentifyError(
        fmt::format("{}: {} level and {} opening series, the model '{}' has {} pools and {} gates", src,
                    rec.level_m.size(), rec.opening_m.size(), model.site_name, np, ng));
  const long n_all = static_cast<long>(rec.t_s.size());
  if (n_all < 3) throw IdentifyError(fmt::format("{}: only {} samples", src, n_all));
  const double T = (rec.t_s.back() - rec.t_s.front()) / static_cast<double>(n_all - 1);
  for (long k = 0; k < n_all; ++k)
    if (!(std::abs(rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T) <=
          std::max(0.051, 1e-3 * T)))
      throw IdentifyError(fmt::format("{}: non-uniform time at sample {} (t_s = {}), period {} s", src, k,
                                      rec.t_s[us(k)], T));
  long k0 = 0, k1 = n_all - 1;
  while (k0 < n_all && rec.t_s[us(k0)] < opt.window_t0_s - 1e-9) ++k0;
  while (k1 >= 0 && rec.t_s[us(k1)] > opt.window_t1_s + 1e-9) --k1;
  if (k1 - k0 + 1 < 3) throw IdentifyError(fmt::format("{}: the window holds fewer than 3 samples", src));
  const long n = k1 - k0 + 1;
  for (long k = k0; k <= k1; ++k) {
    for (int p = 0; p < np; ++p)
      if (!std::isfinite(rec.level_m[us(p)][us(k)]))
        throw IdentifyError(
            fmt::format("{}: t_s = {}: the level of pool {} is NaN or missing", src, rec.t_s[us(k)], p + 1));
    for (int g = 0; g < ng; ++g)
      if (!std::isfinite(rec.opening_m[us(g)][us(k)]))
        throw IdentifyError(fmt::format("{}: t_s = {}: the opening of gate {} is NaN or missing", src,
                                        rec.t_s[us(k)], g + 1));
  }
  // Inputs as deviations from the window's start; rest ends when a gate first moves by 0.1 mm.
  std::vector<std::vector<double>> du(us(ng), std::vector<double>(us(n)));
  long rest = n;
  for (int g = 0; g < ng; ++g) {
    const double u0 = rec.opening_m[us(g)][us(k0)];
    for (long k = 0; k < n; ++k) {
      du[us(g)][us(k)] = rec.opening_m[us(g)][us(k0 + k)] - u0;
      if (std::abs(du[us(g)][us(k)]) > 1e-4) rest = std::min(rest, k);
    }
    if (opt.input_hold == InputHold::kIntervalMean)
      for (long k = 0; k + 1 < n; ++k)
        du[us(g)][us(k)] = 0.5 * (du[us(g)][us(k)] + rec.opening_m[us(g)][us(k0 + k + 1)] - u0);
  }
  if (rest == n) throw IdentifyError(fmt::format("{}: no gate moves in the window: nothing to check", src));
  ModelCheck c;
  c.source = src;
  c.period_s = T;
  c.t0_s = rec.t_s[us(k0)];
  c.t1_s = rec.t_s[us(k1)];
  c.n_samples = n;
  c.rest_samples = std::max(rest, 1L);
  for (int p = 0; p < np; ++p) {
    const Pool& pl = model.pools[us(p)];
    std::vector<double> sim(us(n), 0.0);
    for (int i = 0; i < pl.n_elements; ++i) {
      const Element& e = pl.elements[us(i)];
      const std::vector<double> y = simulate_element(discretize(e, T), du[us(e.gate)]);
      for (long k = 0; k < n; ++k) sim[us(k)] += y[us(k)];
    }
    double y0 = 0.0;
    for (long k = 0; k < c.rest_samples; ++k) y0 += rec.level_m[us(p)][us(k0 + k)];
    y0 /= static_cast<double>(c.rest_samples);
    double mean = 0.0;
    for (long k = 0; k < n; ++k) mean += rec.level_m[us(p)][us(k0 + k)] - y0;
    mean /= static_cast<double>(n);
    PoolCheck pc;
    pc.pool = p;
    double sse = 0.0, sst = 0.0;
    for (long k = 0; k < n; ++k) {
      const double y = rec.level_m[us(p)][us(k0 + k)] - y0;
      const double r = y - sim[us(k)];
      sse += r * r;
      sst += (y - mean) * (y - mean);
      pc.max_abs_m = std::max(pc.max_abs_m, std::abs(r));
    }
    pc.r2 = sst > 0.0 ? 1.0 - sse / sst : kNaN;
    pc.rms_m = std::sqrt(sse / static_cast<double>(n));
    pc.response_rms_m = std::sqrt(sst / static_cast<double>(n));
    c.pools.push_back(pc);
  }
  return c;
}

}  // namespace acequia::control
