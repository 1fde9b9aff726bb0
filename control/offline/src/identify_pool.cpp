// One pool's identification: the first fit of its elements as integrators (or as forced), then the
// structure choice (first order where clearly better, right-half-plane zeros, b0 pruned), then the second
// time scales of gates listed twice.
#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <string>
#include <utility>
#include <vector>

#include "acequia/offline/identify.hpp"
#include "identify_internal.hpp"

namespace acequia::control::identify_detail {
namespace {

std::string structure_name(const Spec& s) {
  if (s.first_order) return s.has_b0 ? "first order with zero" : "first order";
  return s.has_b0 ? "integrator-delay-zero" : "integrator-delay";
}

// The pool's fit as it is chosen and, per element, its residual RMS as integrator and as first order
// (NaN: not fitted) and why it has its structure.
struct Selection {
  FitResult cur;
  std::vector<double> rms_int, rms_fo;
  std::vector<std::string> why;
};

// A delay must leave at least half of what follows its gate's first move to show the response.
double delay_bound(const FitContext& c, int g) {
  return std::max(2.0 * c.period_s, std::min(c.opt.max_delay_s, 0.5 * (c.t1_s - c.first_move[us(g)])));
}

// Greedy forward selection: each round tries every remaining integrator as first order and keeps
// the best one if it is clearly better (criterion in IdentifyOptions).
void choose_first_orders(PoolFitter& fitter, const IdentifyOptions& opt, Selection& sel) {
  FitResult& cur = sel.cur;
  std::vector<double>& rms_int = sel.rms_int;
  std::vector<double>& rms_fo = sel.rms_fo;
  std::vector<std::string>& why = sel.why;
  const int m = static_cast<int>(cur.specs.size());
  std::vector<bool> decided(us(m), false);
  for (int round = 0; round < m; ++round) {
    int best_e = -1;
    FitResult best;
    for (int e = 0; e < m; ++e) {
      if (cur.specs[us(e)].first_order) continue;
      std::vector<Spec> trial = cur.specs;
      trial[us(e)].first_order = true;
      fitter.grid_pole_delay(trial, e);
      FitResult fr = fitter.fit(trial, false);
      rms_int[us(e)] = cur.rms();
      rms_fo[us(e)] = fr.rms();
      if (best_e < 0 || fr.bic() < best.bic()) best_e = e, best = std::move(fr);
    }
    if (best_e < 0) break;
    const double gain = 1.0 - best.rms() / cur.rms();
    const double dbic = best.bic() - cur.bic();
    const bool take = gain >= opt.min_rms_gain && dbic <= -opt.min_bic_gain;
    const std::string stats = fmt::format(
        "residual RMS {:.4g} mm as integrator, {:.4g} mm as first order ({:+.2f} %, needs <= {:+.2f} %), "
        "BIC "
        "{:+.1f} (needs <= {:+.1f})",
        1e3 * cur.rms(), 1e3 * best.rms(), -100.0 * gain, -100.0 * opt.min_rms_gain, dbic, -opt.min_bic_gain);
    if (!take) {
      // No remaining element is clearly better as first order.
      for (int e = 0; e < m; ++e)
        if (!cur.specs[us(e)].first_order && !decided[us(e)]) {
          const double ge = 1.0 - rms_fo[us(e)] / rms_int[us(e)];
          why[us(e)] = e == best_e ? "first order is not clearly better: " + stats
                                   : fmt::format(
                                         "first order is not clearly better: residual RMS "
                                         "{:.4g} -> {:.4g} mm ({:+.2f} %)",
                                         1e3 * rms_int[us(e)], 1e3 * rms_fo[us(e)], -100.0 * ge);
        }
      break;
    }
    why[us(best_e)] = "first order is clearly better: " + stats;
    decided[us(best_e)] = true;
    cur = std::move(best);
  }
}

// An integrator whose zero lies in the right half plane (b0 and b1 of opposite signs: the level
// jumps one way, then ramps the other) is no pool's own answer: its ramp holds a slower mode of
// another path (on the hydraulic canal G12's slow recovery as pool 2 refills), and its pole at
// z = 1 with a tiny b1 is nearly uncontrollable, which the designer cannot place. Such an element
// is taken as first order with its zero in the left half plane (the fast answer the controller
// needs), fitted from the grid without the integrator's start; kept only if none is found.
void avoid_rhp_zeros(PoolFitter& fitter, Selection& sel) {
  FitResult& cur = sel.cur;
  const int m = static_cast<int>(cur.specs.size());
  for (int e = 0; e < m; ++e) {
    const Spec& sp = cur.specs[us(e)];
    if (sp.first_order || !sp.has_b0 || !(cur.b0[us(e)] * cur.b1[us(e)] < 0.0)) continue;
    std::vector<Spec> trial = cur.specs;
    trial[us(e)].first_order = true;
    fitter.grid_pole_delay(trial, e, false);
    FitResult fr = fitter.fit(trial, false);
    const bool lhp = !(fr.b0[us(e)] * fr.b1[us(e)] < 0.0);
    const std::string stats =
        fmt::format("residual RMS {:.4g} mm as integrator with zero at s = {:+.3g}, {:.4g} mm as first order",
                    1e3 * cur.rms(), -cur.b1[us(e)] / cur.b0[us(e)], 1e3 * fr.rms());
    if (lhp) {
      sel.why[us(e)] = "first order: the integrator's zero is in the right half plane (" + stats + ")";
      sel.rms_int[us(e)] = cur.rms();
      sel.rms_fo[us(e)] = fr.rms();
      cur = std::move(fr);
    } else {
      sel.why[us(e)] +=
          "; its zero is in the right half plane and no first order with a left one was found (" + stats +
          ")";
    }
  }
}

// Simplify: drop b0 where the fit does not get worse for it by BIC.
void prune_b0(PoolFitter& fitter, Selection& sel) {
  FitResult& cur = sel.cur;
  const int m = static_cast<int>(cur.specs.size());
  for (int round = 0; round < m; ++round) {
    int best_e = -1;
    FitResult best;
    for (int e = 0; e < m; ++e) {
      if (!cur.specs[us(e)].has_b0) continue;
      // Tried whatever its standard error: with a slow pole b0 makes a zero that trades against the
      // delay ((Tz s + 1) e^{-tau s} ~ e^{-(tau - Tz) s}), which the Jacobian at fixed delay misses.
      std::vector<Spec> trial = cur.specs;
      trial[us(e)].has_b0 = false;
      FitResult fr = fitter.fit(trial, false);
      if (best_e < 0 || fr.bic() < best.bic()) best_e = e, best = std::move(fr);
    }
    if (best_e < 0) break;
    const double dbic = best.bic() - cur.bic();
    if (!(dbic < 0.0)) break;
    sel.why[us(best_e)] += fmt::format(
        "; b0 dropped: the fit is as good without it (BIC {:+.1f} with one parameter "
        "fewer; b0 was {:.3g})",
        dbic, cur.b0[us(best_e)]);
    cur = std::move(best);
  }
}

// Second time scales. A level that answers a gate through another pool (pool 1 refilling as pool 2
// does, a wave's front and its slow tail) has two time scales, and one pole per element keeps the
// tail out of the model: the loop then removes it as a disturbance, over minutes. A gate listed
// twice gets a second element, first order without feed-through (a feed-through is the first
// element's), fitted jointly with all the others from a grid for its pole and delay; it is kept
// only if it is clearly better by the criterion of IdentifyOptions, as a first order is against an
// integrator. Returns the least-squares solves it spent.
long add_second_time_scales(const FitContext& c, int p, const std::vector<int>& second, const Vec& y,
                            const std::vector<Vec>& dup, const std::vector<double>& tau_hi, Selection& sel,
                            std::vector<std::string>& problems) {
  const IdentifyOptions& opt = c.opt;
  const double T = c.period_s;
  FitResult& cur = sel.cur;
  const int m = static_cast<int>(cur.specs.size());
  std::vector<Vec> dup2 = dup;
  std::vector<double> tau_hi2 = tau_hi;
  for (int g : second) {
    dup2.push_back(c.du[us(g)]);
    tau_hi2.push_back(delay_bound(c, g));
  }
  PoolFitter f2(y, dup2, T, c.a_lo, c.a_hi, tau_hi2, opt.feedthrough_delay_fraction);
  std::vector<Spec> s2 = cur.specs;
  for (int g : second) {
    Spec sp;
    sp.gate = g;
    sp.first_order = true;
    sp.has_b0 = false;
    sp.a = std::sqrt(c.a_lo * c.a_hi);
    sp.tau_s = opt.feedthrough_delay_fraction * T;
    s2.push_back(sp);
  }
  for (int e = m; e < static_cast<int>(s2.size()); ++e) f2.grid_pole_delay(s2, e);
  FitResult fr = f2.fit(s2, false);
  const long evals_extra = f2.evaluations();
  const double gain = 1.0 - fr.rms() / cur.rms();
  const double dbic = fr.bic() - cur.bic();
  const bool take = std::isfinite(fr.rss) && gain >= opt.min_rms_gain && dbic <= -opt.min_bic_gain;
  const std::string stats = fmt::format(
      "residual RMS {:.4g} mm with one element per gate, {:.4g} mm with the second time scale "
      "({:+.2f} %, needs <= {:+.2f} %), BIC {:+.1f} (needs <= {:+.1f})",
      1e3 * cur.rms(), 1e3 * fr.rms(), -100.0 * gain, -100.0 * opt.min_rms_gain, dbic, -opt.min_bic_gain);
  if (!take)
    problems.push_back(fmt::format(
        "pool {}: a second element of gate {} does not improve the fit clearly ({}): list the gate once",
        p + 1, second.size() == 1 ? std::to_string(second[0] + 1) : std::string("s listed twice"), stats));
  for (std::size_t i = 0; i < second.size(); ++i) {
    sel.rms_int.push_back(kNaN);
    sel.rms_fo.push_back(fr.rms());
    sel.why.push_back("second time scale of gate " + std::to_string(second[i] + 1) + ": " + stats);
  }
  cur = std::move(fr);
  return evals_extra;
}

// The pool's result from its chosen fit; its elements also go into the model's pool.
PoolFit pool_result(const FitContext& c, int p, const Vec& y, long evaluations, const Selection& sel,
                    Pool& mp) {
  const FitResult& cur = sel.cur;
  const int m = static_cast<int>(cur.specs.size());
  PoolFit pf;
  pf.pool = p;
  pf.offset_m = cur.offset;
  pf.se_offset_m = cur.se_offset;
  pf.rms_m = cur.rms();
  const double mean = y.mean();
  const double sst = (y.array() - mean).square().sum();
  pf.r2 = sst > 0.0 ? 1.0 - cur.rss / sst : kNaN;
  pf.evaluations = evaluations;
  mp.n_elements = m;
  for (int e = 0; e < m; ++e) {
    const Spec& sp = cur.specs[us(e)];
    ElementFit ef;
    ef.element = Element{sp.gate, cur.b0[us(e)], cur.b1[us(e)], sp.first_order ? sp.a : 0.0, sp.tau_s};
    ef.has_b0 = sp.has_b0;
    ef.se_b0 = cur.se_b0[us(e)];
    ef.se_b1 = cur.se_b1[us(e)];
    ef.se_a = cur.se_a[us(e)];
    ef.se_tau_s = cur.se_tau[us(e)];
    ef.gate_move_m = c.move[us(sp.gate)];
    ef.gate_first_move_s = c.first_move[us(sp.gate)];
    ef.response_peak_m = cur.response[us(e)].cwiseAbs().maxCoeff();
    ef.rms_integrator_m = sel.rms_int[us(e)];
    ef.rms_first_order_m = sel.rms_fo[us(e)];
    ef.structure = structure_name(sp);
    ef.reason = sel.why[us(e)];
    mp.elements[us(e)] = ef.element;
    pf.elements.push_back(ef);
  }
  return pf;
}

}  // namespace

PoolFit fit_pool(const FitContext& c, int p, const std::vector<int>& pool_gates, Pool& model_pool,
                 std::vector<std::string>& problems) {
  const IdentifyOptions& opt = c.opt;
  const double T = c.period_s;
  // A gate listed twice for the pool: its second element is fitted after the others (below).
  std::vector<int> gates, second;
  for (int g : pool_gates)
    (std::find(gates.begin(), gates.end(), g) == gates.end() ? gates : second).push_back(g);
  const int m = static_cast<int>(gates.size());
  Vec y(ix(c.n));
  const double y0 = c.rec.level_m[us(p)][us(c.k0)];
  for (long k = 0; k < c.n; ++k) y(ix(k)) = c.rec.level_m[us(p)][us(c.k0 + k)] - y0;
  std::vector<Vec> dup;
  std::vector<double> tau_hi;
  for (int g : gates) {
    dup.push_back(c.du[us(g)]);
    tau_hi.push_back(delay_bound(c, g));
  }
  PoolFitter fitter(y, dup, T, c.a_lo, c.a_hi, tau_hi, opt.feedthrough_delay_fraction);
  std::vector<Spec> specs(us(m));
  for (int e = 0; e < m; ++e) {
    specs[us(e)].gate = gates[us(e)];
    specs[us(e)].tau_s = opt.feedthrough_delay_fraction * T;
    specs[us(e)].first_order = opt.structure == StructureChoice::kFirstOrder;
    specs[us(e)].a = std::sqrt(c.a_lo * c.a_hi);
  }
  Selection sel;
  sel.cur = fitter.fit(specs, true);
  sel.rms_int.assign(us(m), kNaN);
  sel.rms_fo.assign(us(m), kNaN);
  sel.why.assign(us(m), std::string());
  for (int e = 0; e < m; ++e) {
    if (opt.structure == StructureChoice::kIntegrator) {
      sel.rms_int[us(e)] = sel.cur.rms();
      sel.why[us(e)] = "forced (structure = integrator)";
    } else if (opt.structure == StructureChoice::kFirstOrder) {
      sel.rms_fo[us(e)] = sel.cur.rms();
      sel.why[us(e)] = "forced (structure = first-order)";
    }
  }
  if (opt.structure == StructureChoice::kAuto) choose_first_orders(fitter, opt, sel);
  if (opt.structure == StructureChoice::kAuto) avoid_rhp_zeros(fitter, sel);
  if (opt.prune_b0) prune_b0(fitter, sel);
  long evals_extra = 0;
  if (!second.empty()) evals_extra = add_second_time_scales(c, p, second, y, dup, tau_hi, sel, problems);
  return pool_result(c, p, y, fitter.evaluations() + evals_extra, sel, model_pool);
}

}  // namespace acequia::control::identify_detail
