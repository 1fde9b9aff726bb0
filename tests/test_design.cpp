// The offline designer and the runtime laws it feeds.
#include <gtest/gtest.h>
#include "acequia/control/index.hpp"

#include <cmath>
#include <map>
#include <memory>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/control/closed_loop.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/offline/design.hpp"
#include "test_util.hpp"

using namespace acequia;

namespace {
struct Designed {
  control::PlantModel site;
  control::DesignSettings settings;
  std::unique_ptr<control::Gains> gains;
  control::DesignReport report;
};
Designed& design_for(const std::string& controller_file) {
  static std::map<std::string, Designed> cache;
  auto it = cache.find(controller_file);
  if (it != cache.end()) return it->second;
  Designed& d = cache[controller_file];
  d.site = formats::load_site(test::site_path());
  d.settings = formats::load_design_settings(test::site_file(controller_file), d.site);
  std::string err;
  d.gains = control::design(d.site, d.settings, &d.report, &err);
  EXPECT_TRUE(d.gains) << err;
  return d;
}
}  // namespace

// With limits that never bind, the runtime move equals the first move of the GPC cost minimised
// directly: free response simulated forward on an independent Ts-rate model, forced response from
// simulated unit steps, and the normal equations solved here. Also with plain GPC's disturbance model
// (Gains::disturbance_tau_s): the residual then continues by v (1 - p^j) / (1 - p), v from the CARIMA
// predictor v = t v + (p - t) dr run here on the period means of the residual.
TEST(Gpc, RuntimeLawEqualsDirectUnconstrainedOptimum) {
  for (const auto& [file, with_dist] :
       {std::pair{"controller-paper.toml", false}, std::pair{"controller.toml", false},
        std::pair{"controller.toml", true}}) {
    Designed& d = design_for(file);
    ASSERT_TRUE(d.gains);
    control::Gains gains = *d.gains;
    const std::array<double, 3> dtau{180.0, 120.0, 300.0}, dfilt{20.0, 0.0, 40.0};
    std::array<double, 3> pd{}, td{}, v{}, acc{}, prev{};
    std::array<int, 3> cnt{};
    if (with_dist)
      for (int p = 0; p < 3; ++p) {
        gains.disturbance_tau_s[us(p)] = dtau[us(p)];
        gains.disturbance_filter_tau_s[us(p)] = dfilt[us(p)];
        pd[us(p)] = std::exp(-gains.ts_s / dtau[us(p)]);
        td[us(p)] = dfilt[us(p)] > 0.0 ? std::exp(-gains.ts_s / dfilt[us(p)]) : 0.0;
      }
    control::PlantModel wide = d.site;
    for (int g = 0; g < wide.n_gates; ++g) {
      wide.gates[us(g)].min_opening_m = -100;
      wide.gates[us(g)].max_opening_m = 100;
      // Motors this fast reach their targets at once: the internal model (which follows the motors'
      // ramps) then sees the same steps as the independent model below.
      wide.gates[us(g)].max_rate_m_s = 1e6;
    }
    auto ctl = std::make_unique<control::Controller>();
    std::string err;
    ASSERT_TRUE(ctl->init(wide, gains, &err)) << err;
    const int np = wide.n_pools, ng = wide.n_gates;
    std::array<double, 8> y{}, u{}, w{};
    ctl->reset(y.data(), u.data());
    for (int p = 0; p < np; ++p) prev[us(p)] = ctl->residual(p);
    control::ChainSim ts_model;  // independent Ts-rate model of the same plant
    ASSERT_TRUE(ts_model.configure(wide, d.gains->ts_s, &err)) << err;
    const int M = ctl->sensor_ticks_per_control();
    w = {0.05, -0.02, 0.03};
    const int periods = 30;
    for (int i = 0; i <= periods * M; ++i) {
      for (int p = 0; p < np; ++p) y[us(p)] = 0.01 * std::sin(0.07 * i + p) + 0.002 * p;
      ctl->on_sensor(y.data(), nullptr);
      for (int p = 0; p < np; ++p) {
        acc[us(p)] += ctl->residual(p);
        cnt[us(p)] += 1;
      }
      if (i % M != 0) continue;
      for (int p = 0; p < np; ++p) {  // the period closes: its mean residual's change
        const double mean = acc[us(p)] / cnt[us(p)];
        v[us(p)] = td[us(p)] * v[us(p)] + (pd[us(p)] - td[us(p)]) * (mean - prev[us(p)]);
        prev[us(p)] = mean;
        acc[us(p)] = 0.0;
        cnt[us(p)] = 0;
      }
      if (i == periods * M) {
        // Direct solve at this instant.
        Eigen::VectorXd f, wv, q;
        std::vector<int> rp, rj;
        for (int p = 0; p < np; ++p) {
          const double r = y[us(p)] - ts_model.level(p);
          auto fwd = std::make_unique<control::ChainSim>(ts_model);
          std::array<double, 8> uh{};
          for (int g = 0; g < ng; ++g) uh[us(g)] = ctl->applied(g);
          std::vector<double> fr;
          for (int j = 1; j <= d.gains->n1[us(p)] + d.gains->horizon[us(p)] - 1; ++j) {
            fwd->step(uh.data(), nullptr);
            if (j >= d.gains->n1[us(p)]) {
              const double cont =
                  with_dist ? v[us(p)] * (1.0 - std::pow(pd[us(p)], j)) / (1.0 - pd[us(p)]) : 0.0;
              fr.push_back(fwd->level(p) + r + cont);
              rp.push_back(p);
              rj.push_back(j);
            }
          }
          const auto n0 = f.size();
          f.conservativeResize(n0 + static_cast<Eigen::Index>(fr.size()));
          wv.conservativeResize(f.size());
          q.conservativeResize(f.size());
          for (std::size_t k = 0; k < fr.size(); ++k) {
            f(n0 + static_cast<Eigen::Index>(k)) = fr[k];
            wv(n0 + static_cast<Eigen::Index>(k)) = w[us(p)];
            q(n0 + static_cast<Eigen::Index>(k)) = d.settings.delta[us(p)];
          }
        }
        // Step responses of the same model from rest.
        std::vector<std::vector<std::vector<double>>> S(us(np), std::vector<std::vector<double>>(us(ng)));
        for (int g = 0; g < ng; ++g) {
          control::ChainSim s;
          ASSERT_TRUE(s.configure(wide, d.gains->ts_s, &err));
          std::array<double, 8> ustep{};
          ustep[us(g)] = 1.0;
          for (int j = 0; j <= 80; ++j) {
            for (int p = 0; p < np; ++p) S[us(p)][us(g)].push_back(s.level(p));
            s.step(ustep.data(), nullptr);
          }
        }
        int moves = 0;
        for (int g = 0; g < ng; ++g) moves += d.settings.control_horizon[us(g)];
        Eigen::MatrixXd G = Eigen::MatrixXd::Zero(f.size(), moves);
        Eigen::VectorXd rv(moves);
        int c = 0;
        std::vector<int> first(us(ng));
        for (int g = 0; g < ng; ++g) {
          first[us(g)] = c;
          for (int l = 0; l < d.settings.control_horizon[us(g)]; ++l, ++c) {
            rv(c) = d.settings.lambda[us(g)];
            for (Eigen::Index r = 0; r < f.size(); ++r) {
              const int lag = rj[us(static_cast<int>(r))] - l;
              if (lag >= 1) G(r, c) = S[us(rp[us(static_cast<int>(r))])][us(g)][us(lag)];
            }
          }
        }
        Eigen::MatrixXd H = G.transpose() * q.asDiagonal() * G;
        H.diagonal() += rv;
        const Eigen::VectorXd du = H.ldlt().solve(G.transpose() * q.asDiagonal() * (wv - f));
        std::array<double, 8> before{};
        for (int g = 0; g < ng; ++g) before[us(g)] = ctl->applied(g);
        ctl->on_control(w.data(), control::Law::kGpc, u.data());
        for (int g = 0; g < ng; ++g)
          EXPECT_NEAR(u[us(g)] - before[us(g)], du(first[us(g)]), 1e-9 * (1.0 + std::abs(du(first[us(g)]))))
              << file << (with_dist ? " with the disturbance model" : "") << " gate " << g + 1;
        if (with_dist)  // and it matters here: the residual is changing
          for (int p = 0; p < np; ++p) {
            EXPECT_NEAR(ctl->disturbance_change(p), v[us(p)], 1e-12) << "pool " << p + 1;
            EXPECT_GT(std::abs(v[us(p)]), 1e-5) << "pool " << p + 1;
          }
        break;
      }
      ctl->on_control(w.data(), control::Law::kGpc, u.data());
      ts_model.step(u.data(), nullptr);
    }
  }
}

// The firmware's own stability check of a gains file (control::closed_loop_radii: the runtime side,
// no designer) agrees with the designer: the GPC loop with its report's spectral radius, the PI loops
// with pi_linear_radius -- on PAC-UPC, where the pools are coupled in a chain (pool p answers gates p
// and p + 1), every PI closed at once has the poles of the three loops each on its own; the observers
// with the rates the designer reports (Gpc.ShippedDesignsAreStableAtTheNominalModel, which has the two
// designs at hand). On the identified canal (sequential tuning), the last pool's loop with the other
// two closed is all three: the same radius as every PI closed at once.
void expect_the_firmware_agrees(const Designed& d, const char* file) {
  control::ClosedLoopRadii cl;
  std::string err;
  ASSERT_TRUE(control::closed_loop_radii(d.site, *d.gains, &cl, &err)) << err;
  EXPECT_NEAR(cl.gpc, d.report.spectral_radius, 1e-9) << file;
  double pi = 0.0;
  for (int p = 0; p < d.site.n_pools; ++p)
    pi = std::max(pi, control::pi_linear_radius(d.site, p, d.gains->pi_gate[us(p)], d.gains->pi_kp[us(p)],
                                                d.gains->pi_ti_s[us(p)], d.gains->ts_s));
  EXPECT_NEAR(cl.pi, pi, 1e-9) << file;
  for (int p = 0; p < d.site.n_pools; ++p) {
    const auto rates =
        control::observer_rates(d.gains->obs_phi[us(p)], d.gains->obs_l[us(p)], d.gains->sensor_period_s);
    double slowest = 1e9;
    for (double r : rates)
      if (r > 0.0) slowest = std::min(slowest, r);
    EXPECT_LE(cl.observer[us(p)], std::exp(-slowest * d.gains->sensor_period_s) + 1e-9) << file;
  }
}

TEST(Gpc, TheFirmwaresStabilityCheckAgreesWithTheDesignerOnTheIdentifiedCanal) {
  const control::PlantModel id = formats::load_site(test::site_file("identified/site.toml"));
  const auto g = formats::load_gains(test::site_file("identified/gains.toml"), id, 10.0);
  control::ClosedLoopRadii cl;
  std::string err;
  ASSERT_TRUE(control::closed_loop_radii(id, *g, &cl, &err)) << err;
  control::PiLoops first_two;
  for (int p = 0; p < 2; ++p) {
    first_two.pool[us(p)] = p;
    first_two.gate[us(p)] = g->pi_gate[us(p)];
    first_two.kp[us(p)] = g->pi_kp[us(p)];
    first_two.ti_s[us(p)] = g->pi_ti_s[us(p)];
  }
  first_two.n = 2;
  EXPECT_NEAR(
      cl.pi, control::pi_linear_radius(id, 2, g->pi_gate[2], g->pi_kp[2], g->pi_ti_s[2], g->ts_s, &first_two),
      1e-9);
  EXPECT_NEAR(cl.gpc, 0.964277, 1e-6);  // acequia-design's printed figure for the identified design
}

TEST(Gpc, ShippedDesignsAreStableAtTheNominalModel) {
  for (const char* file : {"controller-paper.toml", "controller.toml"}) {
    Designed& d = design_for(file);
    EXPECT_LT(d.report.spectral_radius, 1.0) << file;
    EXPECT_GT(d.report.spectral_radius, 0.5) << file;  // a real, slow canal loop
    EXPECT_TRUE(d.report.warnings.empty()) << file;
    expect_the_firmware_agrees(d, file);
  }
}

// The prediction window starts where each level first responds: pools 1 and 2 within one sample
// (the 4 s couplings), pool 3 after two samples (25 s).
TEST(Gpc, PredictionWindowsFollowTheDeadTimes) {
  Designed& d = design_for("controller-paper.toml");
  EXPECT_EQ(d.gains->n1[0], 1);
  EXPECT_EQ(d.gains->n1[1], 1);
  EXPECT_EQ(d.gains->n1[2], 3);
  EXPECT_EQ(d.gains->n_rows, 15 + 15 + 40);
}

// Observer: a ramp residual (an unmeasured offtake on an integrating pool) is tracked with zero
// steady error in level and in rate, and the paper's lambdas come out of (s+0.8)^3.
TEST(Gpi, TracksRampWithZeroSteadyError) {
  for (double a : {0.0, 1.0 / 375.0}) {
    Eigen::Matrix3d P;
    Eigen::Vector3d L;
    control::design_observer(a, {-0.8, -0.8, -0.8}, 1.0, &P, &L);
    // Error dynamics (I - L C) P have the mapped poles exp(-0.8).
    Eigen::Matrix3d E = P - L * (Eigen::RowVector3d(1, 0, 0) * P);
    Eigen::EigenSolver<Eigen::Matrix3d> es(E);
    for (int i = 0; i < 3; ++i) EXPECT_NEAR(std::abs(es.eigenvalues()(i)), std::exp(-0.8), 2e-4);
    Eigen::Vector3d x(0, 0, 0);
    const double psi = -1.6e-4;
    double r = 0.004;
    for (int k = 0; k < 400; ++k) {
      const Eigen::Vector3d xp = P * x;
      x = xp + L * (r - xp(0));
      // True residual dynamics dr/dt = -a r + psi, exact over 1 s.
      r = a == 0.0 ? r + psi : r * std::exp(-a) + psi * (1 - std::exp(-a)) / a;
    }
    EXPECT_NEAR(x(1), psi, 1e-12) << "a = " << a;
    EXPECT_NEAR(x(2), 0.0, 1e-12);
  }
  Designed& d = design_for("controller-paper.toml");
  EXPECT_NEAR(d.report.obs_lambda[0][0], 2.4, 1e-12);
  EXPECT_NEAR(d.report.obs_lambda[0][1], 1.92, 1e-12);
  EXPECT_NEAR(d.report.obs_lambda[0][2], 0.512, 1e-12);
  EXPECT_NEAR(d.report.obs_lambda[2][0], 3.0, 1e-12);
}

// ITSE tuning: the result is admissible (settles on the S5 plant) and no admissible neighbour has
// a lower ITSE; the plain ITSE optimum (no robustness demand) is a true local minimum.
TEST(Pi, RobustItseOptimumIsAConstrainedLocalMinimum) {
  Designed& d = design_for("controller-paper.toml");
  const control::PlantModel worst =
      control::perturbed(d.site, d.settings.pi_robust_gain_scale, d.settings.pi_robust_delay_scale);
  ASSERT_GT(d.settings.pi_robust_delay_scale, 1.0);
  for (int p = 0; p < 3; ++p) {
    const auto& pi = d.report.pi[us(p)];
    const double step = d.settings.pi_step_m[us(p)];
    EXPECT_TRUE(pi.converged) << "pool " << p + 1;
    EXPECT_TRUE(
        control::pi_admissible(worst, p, p, pi.kp, pi.ti_s, step, 10.0, d.settings.pi_sim_step_s, pi.itse));
    for (auto [fk, ft] : {std::pair{0.97, 1.0}, {1.03, 1.0}, {1.0, 0.97}, {1.0, 1.03}}) {
      const double kp = pi.kp * fk, ti = pi.ti_s * ft;
      const double J = control::pi_itse(d.site, p, p, kp, ti, step, 10.0, d.settings.pi_sim_step_s);
      if (control::pi_admissible(worst, p, p, kp, ti, step, 10.0, d.settings.pi_sim_step_s, J))
        EXPECT_GE(J * (1 + 1e-9), pi.itse) << "pool " << p + 1 << " kp x" << fk << " ti x" << ft;
    }
  }
}

TEST(Pi, PlainItseOptimumIsALocalMinimum) {
  Designed& d = design_for("controller-paper.toml");
  const auto pi = control::tune_pi_itse(d.site, 1, 1, 0.10, 10.0, 1.0);  // pool 2, plain ITSE
  for (double fk : {0.97, 1.03})
    EXPECT_GE(control::pi_itse(d.site, 1, 1, pi.kp * fk, pi.ti_s, 0.10, 10.0, 1.0) * (1 + 1e-9), pi.itse);
  for (double ft : {0.97, 1.03})
    EXPECT_GE(control::pi_itse(d.site, 1, 1, pi.kp, pi.ti_s * ft, 0.10, 10.0, 1.0) * (1 + 1e-9), pi.itse);
}

// Sequential loop closing on a coupled canal (the model identified on the Saint-Venant plant, where
// every gate acts on every pool): each pool's PI tuned on the whole canal with the upstream PIs closed
// holds the three loops together on the robustness plant (gains +60 %, delays +20 %, the gate ramp as
// Ts/2 of dead time); the decentralised PIs, each tuned on its own loop, do not (on the hydraulic plant
// at 70 % flow they limit-cycle, docs/RESULTS.md). 1 s simulation step here for speed (0.1 s shipped).
TEST(Pi, SequentialTuningHoldsTheCoupledCanal) {
  const control::PlantModel site = formats::load_site(test::site_file("identified/site.toml"));
  control::DesignSettings s =
      formats::load_design_settings(test::site_file("identified/controller.toml"), site);
  ASSERT_TRUE(s.pi_sequential) << "the identified design is shipped with sequential PI tuning";
  s.pi_sim_step_s = 1.0;
  const control::PlantModel worst = control::perturbed(site, s.pi_robust_gain_scale, s.pi_robust_delay_scale);
  control::PlantModel lag = worst;
  for (int p = 0; p < lag.n_pools; ++p)
    for (int i = 0; i < lag.pools[us(p)].n_elements; ++i)
      lag.pools[us(p)].elements[us(i)].tau_s += 0.5 * s.ts_s;
  auto tune = [&](bool sequential) {
    control::PiLoops loops;
    for (int p = 0; p < site.n_pools; ++p) {
      const auto pi = control::tune_pi_itse(site, p, p, s.pi_step_m[us(p)], s.ts_s, s.pi_sim_step_s,
                                            s.pi_robust_gain_scale, s.pi_robust_delay_scale,
                                            sequential ? &loops : nullptr);
      EXPECT_LT(pi.itse, 1e29) << "pool " << p + 1;
      loops.pool[us(loops.n)] = p;
      loops.gate[us(loops.n)] = p;
      loops.kp[us(loops.n)] = pi.kp;
      loops.ti_s[us(loops.n++)] = pi.ti_s;
    }
    return loops;
  };
  // The three loops closed together: pool 1 stepped 10 cm with pools 2 and 3 held by their PIs.
  auto judge = [&](const control::PiLoops& all, bool* settles) {
    control::PiLoops others;
    for (int i = 1; i < all.n; ++i) {
      others.pool[us(others.n)] = all.pool[us(i)];
      others.gate[us(others.n)] = all.gate[us(i)];
      others.kp[us(others.n)] = all.kp[us(i)];
      others.ti_s[us(others.n++)] = all.ti_s[us(i)];
    }
    double h = 0.0;
    control::pi_itse(worst, 0, 0, all.kp[0], all.ti_s[0], 0.10, s.ts_s, s.pi_sim_step_s, &h, settles,
                     &others);
    *settles = *settles && h <= 4.0 * 3600.0;
    return control::pi_linear_radius(lag, 0, 0, all.kp[0], all.ti_s[0], s.ts_s, &others);
  };
  bool seq_settles = false, dec_settles = true;
  const double r_seq = judge(tune(true), &seq_settles);
  const double r_dec = judge(tune(false), &dec_settles);
  std::printf(
      "three loops on the robustness plant: sequential radius %.4f (settles: %d), decentralised %.4f "
      "(settles: %d)\n",
      r_seq, seq_settles, r_dec, dec_settles);
  EXPECT_TRUE(seq_settles);
  EXPECT_LE(r_seq, 0.99);
  EXPECT_TRUE(!dec_settles || r_dec > 0.99) << "the decentralised PIs hold the coupled canal too: the test "
                                               "proves nothing";
}

TEST(Design, RefusesWhatDoesNotFit) {
  Designed& d = design_for("controller-paper.toml");
  control::DesignSettings s = d.settings;
  s.horizon[0] = control::kMaxHorizon + 1;
  control::DesignReport rep;
  std::string err;
  EXPECT_FALSE(control::design(d.site, s, &rep, &err));
  EXPECT_NE(err.find("pool 1: prediction horizon"), std::string::npos) << err;
  s = d.settings;
  s.sensor_period_s = 3.0;
  err.clear();
  EXPECT_FALSE(control::design(d.site, s, &rep, &err));
  EXPECT_NE(err.find("whole multiple"), std::string::npos) << err;
}
