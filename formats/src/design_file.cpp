#include "acequia/formats/design_file.hpp"

#include <fmt/format.h>

#include <array>
#include <cmath>
#include <span>

#include "acequia/control/controller.hpp"
#include "acequia/control/discretize.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
namespace {
std::size_t us(long i) {
  return static_cast<std::size_t>(i);
}

// What a gains file may carry (GainsBounds): settings beyond it would give a file the firmware refuses.
using B = GainsBounds;

// What the file fills: the settings, and the few values the file holds otherwise than DesignSettings.
struct DesignFile {
  control::DesignSettings s;
  std::string description;                        // [design] description: for the reader only
  std::array<int, control::kMaxPools> pi_gate{};  // pi.gate as written: gate numbers from 1
  int n_pools = 0;                                // the defaults filled per pool fill this many
};
using F = DesignFile;
using P = Param<F>;

// ---- the descriptor tables, one per section (docs/CONFIG.md is generated from them) ----
// Missing per-pool/per-gate lists take the paper's values: N = 15, delta = 1111, lambda = 4444,
// observer poles (s+0.8)^3. The paper's complete settings (N = 15/15/40, (s+1)^3 on pool 3) are in
// deploy/sites/pac-upc/controller-paper.toml.

const P kDesign[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the design's name (the design report, the gains file's provenance)",
     .string = [](F& f) -> std::string& { return f.s.name; },
     .required = true},
    {.key = "description",
     .type = ParamType::kString,
     .doc = "what the design is for (for the reader; not used)",
     .string = [](F& f) -> std::string& { return f.description; }},
    {.key = "ts_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .min_open = true,
     .doc = "Ts, the control period: the gates are moved this often (the box's loop.control_period_s)",
     .real = [](F& f) -> double& { return f.s.ts_s; }},
    {.key = "sensor_period_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .min_open = true,
     .doc = "the observers' period, the loop's tick (the box's loop.sensor_period_s); at most ts_s, which "
            "it divides exactly",
     .real = [](F& f) -> double& { return f.s.sensor_period_s; }},
};

const P kGpc[] = {
    {.key = "horizon",
     .type = ParamType::kIntEach,
     .unit = "samples",
     .min = 1,
     .max = control::kMaxHorizon,
     .doc = "prediction horizon N, in samples of ts_s (a TOML integer)",
     .each_int = [](F& f) { return f.s.horizon.data(); },
     .each = Each::kPool,
     .each_default = 15},
    {.key = "control_horizon",
     .type = ParamType::kIntEach,
     .unit = "samples",
     .min = 1,
     .max = control::kMaxHorizon,
     .doc = "control horizon Nu, in samples of ts_s (a TOML integer)",
     .each_int = [](F& f) { return f.s.control_horizon.data(); },
     .each = Each::kGate,
     .each_default = 15},
    {.key = "delta",
     .type = ParamType::kRealEach,
     .min = 0.0,
     .max = B::kMaxWeight,
     .min_open = true,
     .doc = "output weight: the cost of a level error",
     .each_real = [](F& f) { return f.s.delta.data(); },
     .each = Each::kPool,
     .each_default = 1111.0},
    {.key = "lambda",
     .type = ParamType::kRealEach,
     .min = 0.0,
     .max = B::kMaxWeight,
     .min_open = true,
     .doc = "move weight: the cost of a gate move",
     .each_real = [](F& f) { return f.s.lambda.data(); },
     .each = Each::kGate,
     .each_default = 4444.0},
    {.key = "reference_tau_s",
     .type = ParamType::kRealEach,
     .unit = "s",
     .min = 0.0,
     .max = B::kMaxTimeConstantS,
     .doc = "approach a new setpoint along a first-order path of this time constant, a setpoint prefilter "
            "(0: a step target, the paper's)",
     .each_real = [](F& f) { return f.s.reference_tau_s.data(); },
     .each = Each::kPool,
     .each_default = 0.0},
    {.key = "disturbance_tau_s",
     .type = ParamType::kRealEach,
     .unit = "s",
     .min = 0.0,
     .max = B::kMaxTimeConstantS,
     .doc = "plain GPC only: continue the residual's change over the horizon, decaying with this time "
            "constant (0: the residual held constant, the paper's GPC)",
     .each_real = [](F& f) { return f.s.disturbance_tau_s.data(); },
     .each = Each::kPool,
     .each_default = 0.0},
    {.key = "disturbance_filter_tau_s",
     .type = ParamType::kRealEach,
     .unit = "s",
     .min = 0.0,
     .max = B::kMaxTimeConstantS,
     .doc = "the T filter that change is seen through (0: none); needs disturbance_tau_s > 0 and is below "
            "it",
     .each_real = [](F& f) { return f.s.disturbance_filter_tau_s.data(); },
     .each = Each::kPool,
     .each_default = 0.0},
};

const P kObserver[] = {
    // A list of three-pole lists, which no descriptor type reads: read_observer_poles reads it.
    {.key = "poles_rad_s",
     .type = ParamType::kReadByCode,
     .unit = "rad/s",
     .min = B::kMinObserverPoleRadS,
     .max = 0.0,
     .doc = "three stable real poles (< 0) per pool, [[p1, p2, p3], ...]: the observer's error dynamics "
            "(design = \"noise\": the fastest it may be); faster is a deadbeat estimator",
     .default_text = "[-0.8, -0.8, -0.8] each",
     .type_text = "three numbers per pool"},
    {.key = "residual_pole_rad_s",
     .type = ParamType::kRealEach,
     .unit = "rad/s",
     .min = 0.0,
     .max = B::kMaxResidualPoleRadS,
     .doc = "the residual model's pole a in dr/dt = -a r + psi: 0 for an integrator pool, a self-regulating "
            "pool's own pole (a canal pool's pole)",
     .each_real = [](F& f) { return f.s.residual_pole.data(); },
     .each = Each::kPool,
     .each_default = 0.0},
    {.key = "estimate_lpf_tau_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = B::kMaxTimeConstantS,
     .doc = "low-pass on the period-averaged rate estimate (0: no filter; at most a day)",
     .real = [](F& f) -> double& { return f.s.estimate_lpf_tau_s; }},
    {.key = "design",
     .type = ParamType::kChoice,
     .doc =
         "poles: the observer gain places poles_rad_s; noise: the steady-state Kalman gain of the residual "
         "and its rate for the declared measurement noise and offtake model, no faster than poles_rad_s",
     .choices = "poles|noise",
     .get_choice = [](const F& f) { return static_cast<int>(f.s.obs_kind); },
     .set_choice = [](F& f, int i) { f.s.obs_kind = static_cast<control::ObserverKind>(i); }},
    {.key = "noise_std_m",
     .type = ParamType::kRealEach,
     .unit = "m",
     .min = 0.0,
     .doc = "design = \"noise\" only: the measurement noise designed for (white-equivalent standard "
            "deviation); at most a tenth of the pool's sensor range",
     .each_real = [](F& f) { return f.s.obs_noise_std_m.data(); },
     .each = Each::kPool,
     .default_text = "the site's sensor: sqrt(sensor_noise_std_m^2 + sensor_quantum_m^2 / 12)"},
    {.key = "rate_step_m_s",
     .type = ParamType::kRealEach,
     .unit = "m/s",
     .min = 0.0,
     .max = B::kMaxRateStepMS,
     .min_open = true,
     .doc = "design = \"noise\" only: the offtake model, the residual's rate steps by this much ...",
     .each_real = [](F& f) { return f.s.obs_rate_step_m_s.data(); },
     .each = Each::kPool,
     // The S4 offtake; only for design = "noise" (a poles design records 0: the key is not its own).
     .fill_default =
         [](F& f) {
           if (f.s.obs_kind != control::ObserverKind::kNoise) return;
           for (int p = 0; p < f.n_pools; ++p) f.s.obs_rate_step_m_s[us(p)] = 1.6e-4;
         },
     .default_text = "1.6e-4 each"},
    {.key = "rate_step_interval_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .max = B::kMaxRateStepIntervalS,
     .min_open = true,
     .doc = "design = \"noise\" only: ... about once per this interval (at most a year)",
     .real = [](F& f) -> double& { return f.s.obs_rate_step_interval_s; }},
};

const P kPi[] = {
    {.key = "gate",
     .type = ParamType::kIntEach,
     .min = 1,
     .max = control::kMaxGates,
     .doc = "the gate each pool's PI drives (gate numbers from 1, at most the site's gates)",
     .required = true,
     .each_int = [](F& f) { return f.pi_gate.data(); },
     .each = Each::kPool},
    {.key = "itse_step_m",
     .type = ParamType::kRealEach,
     .unit = "m",
     .min = -1.0,
     .max = 1.0,
     .doc = "the setpoint step the ITSE tuning simulates; non-zero",
     .required = true,
     .each_real = [](F& f) { return f.s.pi_step_m.data(); },
     .each = Each::kPool},
    {.key = "sim_step_s",
     .type = ParamType::kReal,
     .unit = "s",
     .min = 0.0,
     .min_open = true,
     .doc = "the tuning simulation's step; at most ts_s",
     .real = [](F& f) -> double& { return f.s.pi_sim_step_s; }},
    {.key = "robust_gain_scale",
     .type = ParamType::kReal,
     .min = 1.0,
     .max = 3.0,
     .doc = "robust ITSE: only PIs that also settle on the plant with its gains this many times larger ...",
     .real = [](F& f) -> double& { return f.s.pi_robust_gain_scale; }},
    {.key = "robust_delay_scale",
     .type = ParamType::kReal,
     .min = 1.0,
     .max = 3.0,
     .doc = "... and its delays this many times longer qualify (1, 1: plain ITSE)",
     .real = [](F& f) -> double& { return f.s.pi_robust_delay_scale; }},
    {.key = "tuning",
     .type = ParamType::kChoice,
     .doc = "decentralised: each PI on its own loop (the paper's); sequential: pool by pool on the whole "
            "canal with the upstream PIs closed",
     .choices = "decentralised|sequential",
     .get_choice = [](const F& f) { return f.s.pi_sequential ? 1 : 0; },
     .set_choice = [](F& f, int i) { f.s.pi_sequential = i == 1; }},
};

// [design]: the name, the control period and the sensor period.
void read_design(const TomlReader& r, const toml::table& root, F& f) {
  read_params(r, &r.table(root, "design", ""), "design", params_of(kDesign), &f);
  const control::DesignSettings& s = f.s;
  if (s.sensor_period_s > s.ts_s)
    r.fail("design.sensor_period_s",
           fmt::format("must be in (0, ts_s = {}], got {}", s.ts_s, s.sensor_period_s));
  const double ratio = s.ts_s / s.sensor_period_s;
  if (std::abs(ratio - std::round(ratio)) > 1e-9)
    r.fail("design.sensor_period_s",
           fmt::format("must divide ts_s = {} exactly, got {}", s.ts_s, s.sensor_period_s));
}

// [gpc]: the predictive controller's horizons, weights and reference and disturbance models.
void read_gpc(const TomlReader& r, const toml::table& root, Counts n, F& f) {
  read_params(r, r.opt_table(root, "gpc", ""), "gpc", params_of(kGpc), &f, ".", n);
  const control::DesignSettings& s = f.s;
  for (int p = 0; p < n.pools; ++p) {
    const double tau = s.disturbance_tau_s[us(p)], ftau = s.disturbance_filter_tau_s[us(p)];
    bool fk = false;
    if (const char* why = control::disturbance_model_error(tau, ftau, &fk))
      r.fail(fmt::format("gpc.disturbance_{}tau_s[{}]", fk ? "filter_" : "", p),
             fmt::format("{}, got {}", why, fk ? ftau : tau));
  }
}

// observer.poles_rad_s: three stable real poles per pool, by default (s+0.8)^3.
void read_observer_poles(const TomlReader& r, const toml::table* obs, int np, control::DesignSettings& s) {
  const toml::array* poles_p = obs != nullptr ? r.opt_array(*obs, "poles_rad_s", "observer") : nullptr;
  if (poles_p == nullptr)
    for (int p = 0; p < np; ++p) s.obs_poles[us(p)] = {-0.8, -0.8, -0.8};
  if (poles_p != nullptr && static_cast<int>(poles_p->size()) != np)
    r.fail("observer.poles_rad_s",
           fmt::format("must have {} entries (three poles per pool), got {}", np, poles_p->size()));
  for (int p = 0; poles_p != nullptr && p < np; ++p) {
    const toml::array& poles = *poles_p;
    const std::string k = fmt::format("observer.poles_rad_s[{}]", p);
    const toml::node* n = poles.get(us(p));
    if (!n->is_array() || n->as_array()->size() != 3) r.fail(k, "must be an array of three poles (rad/s)");
    for (std::size_t i = 0; i < 3; ++i) {
      const double v = r.number_at(*n->as_array(), i, k);
      if (!(v < 0.0))
        r.fail(fmt::format("{}[{}]", k, i), fmt::format("must be < 0 (a stable real pole), got {}", v));
      if (v < B::kMinObserverPoleRadS)
        r.fail(fmt::format("{}[{}]", k, i),
               fmt::format("must be >= {:g} rad/s (faster is a deadbeat estimator), got {}",
                           B::kMinObserverPoleRadS, v));
      s.obs_poles[us(p)][i] = v;
    }
  }
}

// The noise design's measurement noise: by default each pool's sensor as the site declares it (the
// quantum folded in as q^2/12); at most a tenth of the pool's sensor range.
void observer_noise(const TomlReader& r, const toml::table* obs, const control::PlantModel& site,
                    control::DesignSettings& s) {
  const bool given = obs != nullptr && obs->contains("noise_std_m");
  for (int p = 0; p < site.n_pools; ++p) {
    const control::Pool& pl = site.pools[us(p)];
    double& noise = s.obs_noise_std_m[us(p)];
    if (!given)
      noise = std::sqrt(pl.sensor_noise_std_m * pl.sensor_noise_std_m +
                        pl.sensor_quantum_m * pl.sensor_quantum_m / 12.0);
    const double most = B::kMaxNoiseSpanFraction * (pl.sensor_max_m - pl.sensor_min_m);
    if (noise > most)
      r.fail(fmt::format("observer.noise_std_m[{}]", p),
             fmt::format("must be in [0, {}] m (a tenth of pool {}'s sensor range), got {}", most, p + 1,
                         noise));
  }
}

// [observer]: the poles or the noise design, the residual poles, the estimate's filter.
void read_observer(const TomlReader& r, const toml::table& root, const control::PlantModel& site, F& f) {
  const toml::table* obs = r.opt_table(root, "observer", "");
  read_params(r, obs, "observer", params_of(kObserver), &f, ".", Counts{site.n_pools, site.n_gates});
  control::DesignSettings& s = f.s;
  read_observer_poles(r, obs, site.n_pools, s);
  for (const char* k : {"noise_std_m", "rate_step_m_s", "rate_step_interval_s"})
    if (s.obs_kind != control::ObserverKind::kNoise && obs != nullptr && obs->contains(k))
      r.fail(join_key("observer", k), "applies to design = \"noise\" only");
  if (s.obs_kind == control::ObserverKind::kNoise) observer_noise(r, obs, site, s);
}

// [pi]: the PI controllers' gates, the ITSE tuning's step and simulation, the robustness margins.
void read_pi(const TomlReader& r, const toml::table& root, Counts n, F& f) {
  read_params(r, &r.table(root, "pi", ""), "pi", params_of(kPi), &f, ".", n);
  control::DesignSettings& s = f.s;
  for (int p = 0; p < n.pools; ++p) {
    const int gate = f.pi_gate[us(p)];
    if (gate > n.gates)
      r.fail(fmt::format("pi.gate[{}]", p),
             fmt::format("must be a gate number 1..{}, got {}", n.gates, gate));
    s.pi_gate[us(p)] = gate - 1;
    if (s.pi_step_m[us(p)] == 0.0)
      r.fail(fmt::format("pi.itse_step_m[{}]", p),
             fmt::format("must be non-zero and within +-1 m, got {}", s.pi_step_m[us(p)]));
  }
  if (s.pi_sim_step_s > s.ts_s)
    r.fail("pi.sim_step_s", fmt::format("must be in (0, ts_s], got {}", s.pi_sim_step_s));
}

SectionDoc section_doc(const char* name, std::string doc, std::span<const P> params) {
  SectionDoc d = describe_params<F>(name, std::move(doc), params);
  d.heading =
      fmt::format("Controller design files (`controller.toml`, read by acequia-design): `[{}]`", name);
  return d;
}
}  // namespace

control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"design", "gpc", "observer", "pi"}, "");
  F f;
  f.n_pools = site.n_pools;
  const Counts n{site.n_pools, site.n_gates};
  read_design(r, root, f);
  read_gpc(r, root, n, f);
  read_observer(r, root, site, f);
  read_pi(r, root, n, f);
  const control::DesignSettings& s = f.s;
  // The same period checks the runtime makes, before the designer discretises anything.
  std::string why;
  const control::PlantModel worst = control::perturbed(site, 1.0, s.pi_robust_delay_scale);
  if (!control::check_period(site, s.ts_s, control::kMaxHistoryTs, "ts_s", &why)) r.fail("design.ts_s", why);
  if (!control::check_period(site, s.sensor_period_s, control::kMaxHistoryFine, "sensor_period_s", &why))
    r.fail("design.sensor_period_s", why);
  if (!control::check_period(worst, s.pi_sim_step_s, control::kMaxHistoryFine, "sim_step_s", &why))
    r.fail("pi.sim_step_s", why);
  return f.s;
}

std::vector<SectionDoc> design_settings_reference() {
  std::vector<SectionDoc> out;
  out.push_back(section_doc(
      "design",
      "Required. The design's name and periods. Beyond the table: sensor_period_s is at most ts_s and "
      "divides it exactly, and ts_s, sensor_period_s and pi.sim_step_s are checked against the site's "
      "dead times as the runtime checks them, before anything is discretised.",
      params_of(kDesign)));
  out.push_back(section_doc(
      "gpc",
      "The predictive controller: one entry per pool, or per gate where the type says so; a missing "
      "list takes the paper's values. Beyond the table: the disturbance model's filter needs "
      "disturbance_tau_s > 0 and is below it (the controller refuses the same values in a gains file).",
      params_of(kGpc)));
  out.push_back(section_doc(
      "observer",
      "The GPI observers, one entry per pool. Beyond the table: poles_rad_s is read as a list of "
      "three-pole lists, each pole stable and at most as fast as the bound; noise_std_m, rate_step_m_s "
      "and rate_step_interval_s apply to design = \"noise\" only; noise_std_m, given or taken from the "
      "site's declared sensor, is at most a tenth of the pool's sensor range.",
      params_of(kObserver)));
  out.push_back(section_doc(
      "pi",
      "Required. The PI baseline, one entry per pool, tuned ITSE-optimal with the gate limits in force. "
      "Beyond the table: each gate is one of the site's, each step non-zero, sim_step_s at most "
      "design.ts_s.",
      params_of(kPi)));
  return out;
}

}  // namespace acequia::formats
