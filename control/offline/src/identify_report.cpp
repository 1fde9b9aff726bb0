// The text acequia-identify prints: the transfer functions, the identification's report and a
// model check's.
#include <fmt/format.h>

#include <cmath>
#include <cstddef>
#include <string>

#include "acequia/offline/identify.hpp"
#include "identify_internal.hpp"

namespace acequia::control {

using identify_detail::element_label;

// ---- output ----

std::string transfer_function_text(const Element& e) {
  auto delay = [&] { return e.tau_s > 0.0 ? fmt::format(" e^-{:.4g}s", e.tau_s) : std::string(); };
  auto plus = [](double v) { return v >= 0.0 ? fmt::format("+ {:.4g}", v) : fmt::format("- {:.4g}", -v); };
  if (e.a == 0.0) {
    if (e.b0 == 0.0) return fmt::format("{:.4g}/s{}", e.b1, delay());
    return fmt::format("{:.4g} (s {})/s{}", e.b0, plus(e.b1 / e.b0), delay());
  }
  const double k = e.b1 / e.a, tp = 1.0 / e.a;
  if (e.b0 == 0.0) return fmt::format("{:.4g}/({:.4g} s + 1){}", k, tp, delay());
  if (e.b1 == 0.0) return fmt::format("{:.4g} s/(s + {:.4g}){}", e.b0, e.a, delay());
  return fmt::format("{:.4g} ({:.4g} s + 1)/({:.4g} s + 1){}  [= {:.4g} (s {})/(s + {:.4g})]", k, e.b0 / e.b1,
                     tp, delay(), e.b0, plus(e.b1 / e.b0), e.a);
}

std::string format_report(const Identification& id, const PlantModel& site) {
  const IdentifyOptions& o = id.options;
  std::string s;
  s += fmt::format("Identification of site '{}' from {} (controller '{}')\n", site.site_name, id.source,
                   id.controller);
  s += fmt::format("  window {} .. {} s: {} samples at {} s; deviations from the window's first sample\n",
                   id.t0_s, id.t1_s, id.n_samples, id.period_s);
  s += fmt::format(
      "  model per pool: y = sum_e (b0 s + b1)/(s + a) e^(-tau s) u_e + offset, least squares on the exact "
      "ZOH\n"
      "  simulation at the record's period, openings held at {}; standard errors from the\n"
      "  Jacobian at the optimum (sigma^2 (J'J)^-1)\n"
      "  delays: without b0 searched on a half-sample grid and refined continuously; with b0 only the whole\n"
      "  samples are identifiable (a fraction theta of a sample trades exactly against b0: the samples fix\n"
      "  b0 + c gamma2(theta), c = b1 - a b0), so they are searched by whole samples and reported at {} of\n"
      "  their cell ('cell'), and b0's standard error includes |c| T / sqrt(12) for it\n",
      o.input_hold == InputHold::kIntervalMean ? "their mean over the period ((u_k + u_k+1)/2)"
                                               : "the sample u_k",
      o.feedthrough_delay_fraction);
  switch (o.structure) {
    case StructureChoice::kAuto:
      s += fmt::format(
          "  structure: integrator unless first order (a > 0) lowers the pool's residual RMS by >= {} % and "
          "its BIC "
          "by >= {} (n ln(RSS/n) + p ln n); {}\n",
          100.0 * o.min_rms_gain, o.min_bic_gain,
          o.prune_b0 ? "b0 dropped where BIC does not get worse without it" : "b0 always kept");
      break;
    case StructureChoice::kIntegrator:
      s += "  structure: integrator forced\n";
      break;
    case StructureChoice::kFirstOrder:
      s += "  structure: first order forced\n";
      break;
  }
  s += fmt::format("  fit time {:.2f} s\n", id.seconds);
  for (const auto& pf : id.pools) {
    const Pool& pl = site.pools[us(pf.pool)];
    s += fmt::format(
        "\npool {} '{}': residual RMS {:.4g} mm, R^2 = {:.6f}, offset {:.4g} +- {:.2g} mm, {} LS solves\n",
        pf.pool + 1, pl.name, 1e3 * pf.rms_m, pf.r2, 1e3 * pf.offset_m, 1e3 * pf.se_offset_m, pf.evaluations);
    s += fmt::format("  {:<6} {:>4}  {:>24}  {:>24}  {:>24}  {:>18}\n", "elem", "gate", "b0 [m/m]",
                     "b1 [m/(m s)]", "a [1/s]", "tau [s]");
    const auto gate_of = [](const ElementFit& f) { return f.element.gate; };
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      auto pm = [](double v, double se, bool fixed) {
        return fixed ? fmt::format("{:.6g} (fixed)", v) : fmt::format("{:.6g} +- {:.2g}", v, se);
      };
      s += fmt::format(
          "  {:<6} {:>4}  {:>24}  {:>24}  {:>24}  {:>18}\n", element_label(pf.pool, pf.elements, i, gate_of),
          e.gate + 1, pm(e.b0, ef.se_b0, !ef.has_b0), pm(e.b1, ef.se_b1, false), pm(e.a, ef.se_a, e.a == 0.0),
          std::isnan(ef.se_tau_s) ? fmt::format("{:.4g} (cell)", e.tau_s)
                                  : fmt::format("{:.4f} +- {:.2g}", e.tau_s, ef.se_tau_s));
    }
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      s += fmt::format("  {} = {}\n", element_label(pf.pool, pf.elements, i, gate_of),
                       transfer_function_text(e));
      s += fmt::format("      {}: {}\n", ef.structure, ef.reason);
      s += fmt::format("      gate {} moved {:.4g} m from t = {} s; response peak {:.4g} mm\n", e.gate + 1,
                       ef.gate_move_m, ef.gate_first_move_s, 1e3 * ef.response_peak_m);
    }
  }
  return s;
}

// ---- checking a model against a record ----

std::string format_check(const ModelCheck& c, const PlantModel& model) {
  std::string s = fmt::format(
      "Check of model '{}' against {}: window {} .. {} s, {} samples at {} s, rest level from the first {} "
      "samples\n",
      model.site_name, c.source, c.t0_s, c.t1_s, c.n_samples, c.period_s, c.rest_samples);
  for (const auto& pc : c.pools)
    s += fmt::format(
        "  pool {} '{}': R^2 = {:.6f}, residual RMS {:.4g} mm, max |residual| {:.4g} mm "
        "(response RMS {:.4g} mm)\n",
        pc.pool + 1, model.pools[us(pc.pool)].name, pc.r2, 1e3 * pc.rms_m, 1e3 * pc.max_abs_m,
        1e3 * pc.response_rms_m);
  return s;
}

}  // namespace acequia::control
