#include "acequia/formats/design_file.hpp"

#include <fmt/format.h>

#include <cmath>
#include <limits>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/control/discretize.hpp"

namespace acequia::formats {
namespace {
std::size_t us(long i) {
  return static_cast<std::size_t>(i);
}

// What a gains file may carry (GainsBounds): settings beyond it would give a file the firmware refuses.
using B = GainsBounds;

// An optional table of the settings file, or an empty one (every key takes its default).
const toml::table& table_or_empty(const TomlReader& r, const toml::table& root, std::string_view key) {
  static const toml::table kEmpty;
  const toml::table* p = r.opt_table(root, key, "");
  return p != nullptr ? *p : kEmpty;
}

// Missing per-pool/per-gate arrays take the paper's values (def): N = 15, delta = 1111,
// lambda = 4444, observer poles (s+0.8)^3. The paper's complete settings (N = 15/15/40,
// (s+1)^3 on pool 3) are in deploy/sites/pac-upc/controller-paper.toml.
// n is np (one entry per pool) or the number of gates; check(v, key) fails on a bad entry.
struct PerArray {
  const TomlReader& r;
  int np;
  template <class Check>
  std::vector<double> operator()(const toml::table& t, const char* key, const std::string& w, int n,
                                 Check check, double def = std::numeric_limits<double>::quiet_NaN()) const {
    if (!t.contains(key) && !std::isnan(def)) return std::vector<double>(static_cast<std::size_t>(n), def);
    std::vector<double> v = r.numbers(t, key, w);
    if (static_cast<int>(v.size()) != n)
      r.fail(join_key(w, key), fmt::format("must have {} entries (one per {}), got {}", n,
                                           n == np ? "pool" : "gate", v.size()));
    for (std::size_t i = 0; i < v.size(); ++i) check(v[i], fmt::format("{}[{}]", join_key(w, key), i));
    return v;
  }
};

// The check of an entry that must be >= 0 (gpc time constants, observer noise).
struct NonNeg {
  const TomlReader& r;
  void operator()(double v, const std::string& k) const {
    if (v < 0.0) r.fail(k, fmt::format("must be >= 0, got {}", v));
  }
};

// [design]: the name, the control period and the sensor period.
void read_design(const TomlReader& r, const toml::table& root, control::DesignSettings& s) {
  const toml::table& d = r.table(root, "design", "");
  r.allowed(d, {"name", "description", "ts_s", "sensor_period_s"}, "design");
  s.name = r.string(d, "name", "design");
  s.ts_s = r.number_or(d, "ts_s", "design", 10.0);
  s.sensor_period_s = r.number_or(d, "sensor_period_s", "design", 1.0);
  if (!(s.ts_s > 0.0)) r.fail("design.ts_s", fmt::format("must be > 0, got {}", s.ts_s));
  if (!(s.sensor_period_s > 0.0) || s.sensor_period_s > s.ts_s)
    r.fail("design.sensor_period_s",
           fmt::format("must be in (0, ts_s = {}], got {}", s.ts_s, s.sensor_period_s));
  const double ratio = s.ts_s / s.sensor_period_s;
  if (std::abs(ratio - std::round(ratio)) > 1e-9)
    r.fail("design.sensor_period_s",
           fmt::format("must divide ts_s = {} exactly, got {}", s.ts_s, s.sensor_period_s));
}

// [gpc]: the predictive controller's horizons, weights and reference and disturbance models.
void read_gpc(const TomlReader& r, const toml::table& root, int np, int ng, control::DesignSettings& s) {
  const PerArray per{r, np};
  auto positive = [&](double v, const std::string& k) {
    if (!(v > 0.0)) r.fail(k, fmt::format("must be > 0, got {}", v));
  };
  auto horizon = [&](double v, const std::string& k) {
    if (v != std::floor(v) || v < 1 || v > control::kMaxHorizon)
      r.fail(k, fmt::format("must be a whole number of samples in 1..{}, got {}", control::kMaxHorizon, v));
  };
  const NonNeg nonneg{r};
  auto weight = [&](double v, const std::string& k) {
    positive(v, k);
    if (v > B::kMaxWeight) r.fail(k, fmt::format("must be at most {:g}, got {}", B::kMaxWeight, v));
  };
  auto tau = [&](double v, const std::string& k) {
    nonneg(v, k);
    if (v > B::kMaxTimeConstantS)
      r.fail(k, fmt::format("must be at most {:g} s (a day), got {}", B::kMaxTimeConstantS, v));
  };

  const toml::table& gpc = table_or_empty(r, root, "gpc");
  r.allowed(gpc,
            {"horizon", "control_horizon", "delta", "lambda", "reference_tau_s", "disturbance_tau_s",
             "disturbance_filter_tau_s"},
            "gpc");
  auto hz = per(gpc, "horizon", "gpc", np, horizon, 15.0);
  auto chz = per(gpc, "control_horizon", "gpc", ng, horizon, 15.0);
  auto delta = per(gpc, "delta", "gpc", np, weight, 1111.0);
  auto lambda = per(gpc, "lambda", "gpc", ng, weight, 4444.0);
  auto ref_tau = per(gpc, "reference_tau_s", "gpc", np, tau, 0.0);  // 0: a step target (paper)
  // Plain GPC's disturbance model: 0, the residual held constant (the paper's GPC here).
  auto dist_tau = per(gpc, "disturbance_tau_s", "gpc", np, tau, 0.0);
  auto dist_ftau = per(gpc, "disturbance_filter_tau_s", "gpc", np, tau, 0.0);
  for (int p = 0; p < np; ++p) {
    s.horizon[us(p)] = static_cast<int>(hz[us(p)]);
    s.delta[us(p)] = delta[us(p)];
    s.reference_tau_s[us(p)] = ref_tau[us(p)];
    s.disturbance_tau_s[us(p)] = dist_tau[us(p)];
    s.disturbance_filter_tau_s[us(p)] = dist_ftau[us(p)];
    bool fk = false;
    if (const char* why = control::disturbance_model_error(dist_tau[us(p)], dist_ftau[us(p)], &fk))
      r.fail(fmt::format("gpc.disturbance_{}tau_s[{}]", fk ? "filter_" : "", p),
             fmt::format("{}, got {}", why, fk ? dist_ftau[us(p)] : dist_tau[us(p)]));
  }
  for (int g = 0; g < ng; ++g) {
    s.control_horizon[us(g)] = static_cast<int>(chz[us(g)]);
    s.lambda[us(g)] = lambda[us(g)];
  }
}

// observer.poles_rad_s: three stable real poles per pool, by default (s+0.8)^3.
void read_observer_poles(const TomlReader& r, const toml::table& obs, int np, control::DesignSettings& s) {
  const toml::array* poles_p = r.opt_array(obs, "poles_rad_s", "observer");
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

// The noise design's settings (observer.design = "noise").
void read_observer_noise(const TomlReader& r, const toml::table& obs, const control::PlantModel& site,
                         control::DesignSettings& s) {
  const int np = site.n_pools;
  const PerArray per{r, np};
  const NonNeg nonneg{r};
  auto noise = per(obs, "noise_std_m", "observer", np, nonneg, -1.0);
  auto step = per(
      obs, "rate_step_m_s", "observer", np,
      [&](double v, const std::string& k) {
        if (!(v > 0.0 && v <= B::kMaxRateStepMS))
          r.fail(k, fmt::format("must be in (0, {:g}] m/s, got {}", B::kMaxRateStepMS, v));
      },
      1.6e-4);
  for (int p = 0; p < np; ++p) {
    const control::Pool& pl = site.pools[us(p)];
    s.obs_noise_std_m[us(p)] = noise[us(p)] >= 0.0
                                   ? noise[us(p)]
                                   : std::sqrt(pl.sensor_noise_std_m * pl.sensor_noise_std_m +
                                               pl.sensor_quantum_m * pl.sensor_quantum_m / 12.0);
    s.obs_rate_step_m_s[us(p)] = step[us(p)];
    const double most = B::kMaxNoiseSpanFraction * (pl.sensor_max_m - pl.sensor_min_m);
    if (s.obs_noise_std_m[us(p)] > most)
      r.fail(fmt::format("observer.noise_std_m[{}]", p),
             fmt::format("must be in [0, {}] m (a tenth of pool {}'s sensor range), got {}", most, p + 1,
                         s.obs_noise_std_m[us(p)]));
  }
  s.obs_rate_step_interval_s = r.number_or(obs, "rate_step_interval_s", "observer", 3600.0);
  if (!(s.obs_rate_step_interval_s > 0.0 && s.obs_rate_step_interval_s <= B::kMaxRateStepIntervalS))
    r.fail("observer.rate_step_interval_s",
           fmt::format("must be in (0, {:g}] s (at most a year), got {}", B::kMaxRateStepIntervalS,
                       s.obs_rate_step_interval_s));
}

// [observer]: the poles or the noise design, the residual poles, the estimate's filter.
void read_observer(const TomlReader& r, const toml::table& root, const control::PlantModel& site,
                   control::DesignSettings& s) {
  const int np = site.n_pools;
  const PerArray per{r, np};
  const toml::table& obs = table_or_empty(r, root, "observer");
  r.allowed(obs,
            {"poles_rad_s", "residual_pole_rad_s", "estimate_lpf_tau_s", "design", "noise_std_m",
             "rate_step_m_s", "rate_step_interval_s"},
            "observer");
  read_observer_poles(r, obs, np, s);
  if (obs.contains("residual_pole_rad_s")) {
    auto rp = per(obs, "residual_pole_rad_s", "observer", np, [&](double v, const std::string& k) {
      if (!(v >= 0.0 && v <= B::kMaxResidualPoleRadS))
        r.fail(k, fmt::format("must be in [0, {:g}] rad/s (a canal pool's pole), got {}",
                              B::kMaxResidualPoleRadS, v));
    });
    for (int p = 0; p < np; ++p) s.residual_pole[us(p)] = rp[us(p)];
  }
  // design = "noise": the Kalman gain for the declared measurement noise (default: each pool's
  // sensor as the site declares it, the quantum folded in as q^2/12) and an offtake model, no faster
  // than the poles above.
  const std::string kind = r.string_or(obs, "design", "observer", "poles");
  if (kind == "noise")
    s.obs_kind = control::ObserverKind::kNoise;
  else if (kind != "poles")
    r.fail("observer.design", fmt::format("must be \"poles\" or \"noise\", got '{}'", kind));
  for (const char* k : {"noise_std_m", "rate_step_m_s", "rate_step_interval_s"})
    if (s.obs_kind != control::ObserverKind::kNoise && obs.contains(k))
      r.fail(join_key("observer", k), "applies to design = \"noise\" only");
  if (s.obs_kind == control::ObserverKind::kNoise) read_observer_noise(r, obs, site, s);
  s.estimate_lpf_tau_s = r.number_or(obs, "estimate_lpf_tau_s", "observer", 60.0);
  if (!(s.estimate_lpf_tau_s >= 0.0 && s.estimate_lpf_tau_s <= B::kMaxTimeConstantS))
    r.fail("observer.estimate_lpf_tau_s",
           fmt::format("must be in [0, {:g}] s (0: no filter; at most a day), got {}", B::kMaxTimeConstantS,
                       s.estimate_lpf_tau_s));
}

// [pi]: the PI controllers' gates, the ITSE tuning's step and simulation, the robustness margins.
void read_pi(const TomlReader& r, const toml::table& root, int np, int ng, control::DesignSettings& s) {
  const PerArray per{r, np};
  const toml::table& pi = r.table(root, "pi", "");
  r.allowed(pi, {"gate", "itse_step_m", "sim_step_s", "robust_gain_scale", "robust_delay_scale", "tuning"},
            "pi");
  auto gate = per(pi, "gate", "pi", np, [&](double v, const std::string& k) {
    if (v != std::floor(v) || v < 1 || v > ng)
      r.fail(k, fmt::format("must be a gate number 1..{}, got {}", ng, v));
  });
  auto step = per(pi, "itse_step_m", "pi", np, [&](double v, const std::string& k) {
    if (v == 0.0 || std::abs(v) > 1.0) r.fail(k, fmt::format("must be non-zero and within +-1 m, got {}", v));
  });
  for (int p = 0; p < np; ++p) {
    s.pi_gate[us(p)] = static_cast<int>(gate[us(p)]) - 1;
    s.pi_step_m[us(p)] = step[us(p)];
  }
  s.pi_sim_step_s = r.number_or(pi, "sim_step_s", "pi", 1.0);
  s.pi_robust_gain_scale = r.number_or(pi, "robust_gain_scale", "pi", 1.0);
  s.pi_robust_delay_scale = r.number_or(pi, "robust_delay_scale", "pi", 1.0);
  if (s.pi_robust_gain_scale < 1.0 || s.pi_robust_gain_scale > 3.0)
    r.fail("pi.robust_gain_scale", fmt::format("must be in [1, 3], got {}", s.pi_robust_gain_scale));
  if (s.pi_robust_delay_scale < 1.0 || s.pi_robust_delay_scale > 3.0)
    r.fail("pi.robust_delay_scale", fmt::format("must be in [1, 3], got {}", s.pi_robust_delay_scale));
  const std::string tuning = r.string_or(pi, "tuning", "pi", "decentralised");
  if (tuning != "decentralised" && tuning != "sequential")
    r.fail("pi.tuning", fmt::format("must be \"decentralised\" (each PI on its own loop, the paper's) or "
                                    "\"sequential\" (pool by pool with the upstream PIs closed), got \"{}\"",
                                    tuning));
  s.pi_sequential = tuning == "sequential";
  if (!(s.pi_sim_step_s > 0.0) || s.pi_sim_step_s > s.ts_s)
    r.fail("pi.sim_step_s", fmt::format("must be in (0, ts_s], got {}", s.pi_sim_step_s));
}
}  // namespace

control::DesignSettings load_design_settings(const std::string& path, const control::PlantModel& site) {
  TomlReader r(path);
  const toml::table& root = r.root();
  r.allowed(root, {"design", "gpc", "observer", "pi"}, "");
  control::DesignSettings s;
  const int np = site.n_pools, ng = site.n_gates;
  read_design(r, root, s);
  read_gpc(r, root, np, ng, s);
  read_observer(r, root, site, s);
  read_pi(r, root, np, ng, s);
  // The same period checks the runtime makes, before the designer discretises anything.
  std::string why;
  const control::PlantModel worst = control::perturbed(site, 1.0, s.pi_robust_delay_scale);
  if (!control::check_period(site, s.ts_s, control::kMaxHistoryTs, "ts_s", &why)) r.fail("design.ts_s", why);
  if (!control::check_period(site, s.sensor_period_s, control::kMaxHistoryFine, "sensor_period_s", &why))
    r.fail("design.sensor_period_s", why);
  if (!control::check_period(worst, s.pi_sim_step_s, control::kMaxHistoryFine, "sim_step_s", &why))
    r.fail("pi.sim_step_s", why);
  return s;
}

}  // namespace acequia::formats
