// Closed-loop behaviour on the simulated PAC-UPC canal, through the firmware's loop in virtual time,
// with the shipped gains. Thresholds are the targets; figures go to docs/RESULTS.md.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/sim/runner.hpp"
#include "test_util.hpp"

using namespace acequia;
using control::Law;

namespace {
struct Fixture {
  control::PlantModel site = formats::load_site(test::site_path());
  std::unique_ptr<control::Gains> tuned = formats::load_gains(test::site_file("gains.toml"), site);
  std::unique_ptr<control::Gains> paper = formats::load_gains(test::site_file("gains-paper.toml"), site);
};
Fixture& fx() {
  static Fixture f;
  return f;
}
sim::RunResult run(const char* scenario, Law law, bool paper = false, bool trace = false) {
  const auto sc = formats::load_scenario(test::site_file(std::string("scenarios/") + scenario));
  return sim::run_scenario(fx().site, paper ? *fx().paper : *fx().tuned, sc, law, trace);
}
void print(const sim::RunResult& r) {
  for (int p = 0; p < r.n_pools; ++p) {
    const auto& m = r.metrics[static_cast<std::size_t>(p)];
    std::printf(
        "  %-6s %-8s pool %d: settle2 %7.1f s settle5 %7.1f s overshoot %6.2f %% max|dev| %.4f m final %.5f "
        "m\n",
        r.scenario.c_str(), control::law_name(r.law), p + 1, m.settling_2pct_s, m.settling_5pct_s,
        m.overshoot_pct, m.max_abs_dev_m, r.final_abs_dev_m[static_cast<std::size_t>(p)]);
  }
}
// Every run: the gates never travel faster than 1.5 cm per 10 s nor beyond +-0.25 m.
void expect_limits(const sim::RunResult& r) {
  for (int g = 0; g < r.n_gates; ++g) {
    EXPECT_LE(r.max_gate_speed_m_s[static_cast<std::size_t>(g)], 0.0015 + 1e-12)
        << r.scenario << " gate " << g + 1;
    EXPECT_LE(r.max_gate_excursion_m[static_cast<std::size_t>(g)], 0.25 + 1e-12)
        << r.scenario << " gate " << g + 1;
  }
}
}  // namespace

TEST(ClosedLoop, TunedDesignMeetsTheStepTargets) {
  const auto s1 = run("s1_pool1_step.toml", Law::kGpcGpi);
  const auto s2 = run("s2_pool2_step.toml", Law::kGpcGpi);
  const auto s3 = run("s3_pool3_step.toml", Law::kGpcGpi);
  print(s1), print(s2), print(s3);
  EXPECT_LE(s1.metrics[0].settling_2pct_s, 180.0);
  EXPECT_LE(s1.metrics[0].overshoot_pct, 3.0);
  EXPECT_LE(s2.metrics[1].settling_2pct_s, 210.0);
  EXPECT_LE(s2.metrics[1].overshoot_pct, 3.0);
  EXPECT_LE(s3.metrics[2].settling_5pct_s, 420.0);
  for (const auto* r : {&s1, &s2, &s3}) expect_limits(*r);
}

// The paper's own weights: pools 1 and 2 settle in about 3 min (as the paper says); pool 3 takes far
// longer than the paper's 7 min (CONTROL-NOTES: the move weight on gate 3 is too heavy).
TEST(ClosedLoop, PaperWeightsAsAnalysed) {
  const auto s1 = run("s1_pool1_step.toml", Law::kGpcGpi, true);
  const auto s2 = run("s2_pool2_step.toml", Law::kGpcGpi, true);
  const auto s3 = run("s3_pool3_step.toml", Law::kGpcGpi, true);
  print(s1), print(s2), print(s3);
  EXPECT_NEAR(s1.metrics[0].settling_2pct_s, 180.0, 30.0);
  EXPECT_NEAR(s2.metrics[1].settling_2pct_s, 180.0, 40.0);
  EXPECT_GT(s3.metrics[2].settling_2pct_s, 600.0);
  // Coupling seen in the paper's Fig. 3: pool 2 moves by about 2 cm, pool 3 by millimetres.
  EXPECT_NEAR(s1.metrics[1].max_abs_dev_m, 0.02, 0.005);
  EXPECT_LT(s1.metrics[2].max_abs_dev_m, 0.01);
}

// With an exact model and no disturbance the observer has nothing to estimate.
TEST(ClosedLoop, GpiChangesNothingOnTheExactModelBeyondTheGateRamp) {
  const auto a = run("s1_pool1_step.toml", Law::kGpcGpi);
  const auto b = run("s1_pool1_step.toml", Law::kGpc);
  EXPECT_NEAR(a.metrics[0].settling_2pct_s, b.metrics[0].settling_2pct_s, 15.0);
  EXPECT_NEAR(a.metrics[0].overshoot_pct, b.metrics[0].overshoot_pct, 0.5);
}

// The ITSE-tuned PI on the integrating pools overshoots and settles far slower than the GPC.
TEST(ClosedLoop, PiBaselineOvershootsAndIsSlower) {
  for (auto [file, pool] : {std::pair{"s1_pool1_step.toml", 0}, std::pair{"s2_pool2_step.toml", 1}}) {
    const auto pi = run(file, Law::kPi);
    const auto gpc = run(file, Law::kGpcGpi);
    print(pi);
    const auto p = static_cast<std::size_t>(pool);
    EXPECT_GT(pi.metrics[p].overshoot_pct, 10.0) << file;
    EXPECT_GT(pi.metrics[p].overshoot_pct, 5.0 * gpc.metrics[p].overshoot_pct) << file;
    EXPECT_GT(pi.metrics[p].settling_2pct_s, 2.0 * gpc.metrics[p].settling_2pct_s) << file;
    expect_limits(pi);
  }
}

// S4: an unmeasured offtake (a ramp on an integrating pool). GPC + GPI removes the offset; plain
// GPC (constant output disturbance) keeps one.
TEST(ClosedLoop, OfftakeRejectedByGpiNotByPlainGpc) {
  const auto gpi = run("s4_pool2_offtake.toml", Law::kGpcGpi, false, true);
  const auto gpc = run("s4_pool2_offtake.toml", Law::kGpc);
  print(gpi), print(gpc);
  EXPECT_LT(gpi.final_abs_dev_m[1], 0.002);
  EXPECT_GT(gpc.final_abs_dev_m[1], 0.004);
  EXPECT_GT(gpc.final_abs_dev_m[1], 3.0 * gpi.final_abs_dev_m[1]);
  // The observer's rate estimate settles on the offtake's uncompensated rate, -1.6e-4 m/s.
  EXPECT_NEAR(gpi.trace.back().dist_rate_m_s[1], -1.6e-4, 0.2e-4);
  expect_limits(gpi);
}

// The reference trajectory ([gpc] reference_tau_s): the GPC approaches a new setpoint along a first-
// order path of that time constant instead of as fast as the weights allow. A setpoint prefilter only:
// with no setpoint change (S4, the offtake) the run is the same to the last bit, and after a step the
// level follows the path (within a few mm) without the overshoot, and settles later.
TEST(ClosedLoop, ReferenceTrajectoryShapesTheStepAndNothingElse) {
  control::Gains slow = *fx().tuned;
  for (int p = 0; p < 3; ++p) slow.reference_tau_s[static_cast<std::size_t>(p)] = 60.0;
  const auto sc1 = formats::load_scenario(test::site_file("scenarios/s1_pool1_step.toml"));
  const auto sc4 = formats::load_scenario(test::site_file("scenarios/s4_pool2_offtake.toml"));
  for (Law law : {Law::kGpcGpi, Law::kGpc}) {
    const auto step = sim::run_scenario(fx().site, *fx().tuned, sc1, law, false);
    const auto path = sim::run_scenario(fx().site, slow, sc1, law, true);
    print(step), print(path);
    EXPECT_GT(path.metrics[0].settling_2pct_s, step.metrics[0].settling_2pct_s + 30.0);
    EXPECT_LT(path.metrics[0].settling_2pct_s, 600.0);
    EXPECT_LE(path.metrics[0].overshoot_pct, 1.0);
    EXPECT_LT(path.final_abs_dev_m[0], 0.001);
    // The level follows w_f(t) = 0.1 (1 - exp(-(t - 60) / 60)), some tens of seconds behind it (the
    // gates' delay and rate), never ahead of it by more than 2 mm.
    double worst_ahead = -1.0;
    const double base = path.trace.front().setpoint_m[0];
    for (const auto& row : path.trace) {
      if (row.t_s < 60.0) continue;
      const double wf = 0.1 * -std::expm1(-(row.t_s - 60.0) / 60.0);
      worst_ahead = std::max(worst_ahead, row.level_m[0] - (base + wf));
    }
    EXPECT_LT(worst_ahead, 0.002) << control::law_name(law);
    expect_limits(path);
    const auto a = sim::run_scenario(fx().site, *fx().tuned, sc4, law, false);
    const auto b = sim::run_scenario(fx().site, slow, sc4, law, false);
    for (int p = 0; p < 3; ++p) {
      const auto i = static_cast<std::size_t>(p);
      EXPECT_EQ(a.metrics[i].max_abs_dev_m, b.metrics[i].max_abs_dev_m) << control::law_name(law) << p;
      EXPECT_EQ(a.final_abs_dev_m[i], b.final_abs_dev_m[i]) << control::law_name(law) << p;
    }
  }
}

// Plain GPC's disturbance model ([gpc] disturbance_tau_s): the residual's change continued over the
// horizon. S4's offtake on Eq. 10's integrating pool 2 makes the residual a ramp, which a residual
// held constant lags by a steady offset (about 7 mm); followed with a slow decay (600 s, T filter 20 s)
// the offset is a fraction of it. GPC+GPI, which has its observer instead, is the same to the last bit;
// and with no disturbance but the sensors' noise and quantum (S1 on its own model) plain GPC settles
// and deviates as without the model (within 10 s and 0.5 mm).
TEST(ClosedLoop, PlainGpcDisturbanceModelFollowsARampingResidual) {
  control::Gains dm = *fx().tuned;
  for (int p = 0; p < 3; ++p) {
    dm.disturbance_tau_s[static_cast<std::size_t>(p)] = 600.0;
    dm.disturbance_filter_tau_s[static_cast<std::size_t>(p)] = 20.0;
  }
  const auto sc4 = formats::load_scenario(test::site_file("scenarios/s4_pool2_offtake.toml"));
  const auto held = sim::run_scenario(fx().site, *fx().tuned, sc4, Law::kGpc, false);
  const auto followed = sim::run_scenario(fx().site, dm, sc4, Law::kGpc, false);
  print(held), print(followed);
  EXPECT_GT(held.final_abs_dev_m[1], 0.004);  // the offset the held residual leaves
  EXPECT_LT(followed.final_abs_dev_m[1], 0.25 * held.final_abs_dev_m[1]);
  for (int p = 0; p < 3; ++p) {
    const auto i = static_cast<std::size_t>(p);
    EXPECT_LT(followed.final_abs_dev_m[i], 0.002) << "pool " << p + 1;
    EXPECT_LT(followed.metrics[i].max_abs_dev_m, 0.01) << "pool " << p + 1;
  }
  expect_limits(followed);
  const auto a = sim::run_scenario(fx().site, *fx().tuned, sc4, Law::kGpcGpi, false);
  const auto b = sim::run_scenario(fx().site, dm, sc4, Law::kGpcGpi, false);
  for (int p = 0; p < 3; ++p) {
    const auto i = static_cast<std::size_t>(p);
    EXPECT_EQ(a.metrics[i].max_abs_dev_m, b.metrics[i].max_abs_dev_m) << p;
    EXPECT_EQ(a.final_abs_dev_m[i], b.final_abs_dev_m[i]) << p;
  }
  const auto sc1 = formats::load_scenario(test::site_file("scenarios/s1_pool1_step.toml"));
  const auto s1a = sim::run_scenario(fx().site, *fx().tuned, sc1, Law::kGpc, false);
  const auto s1b = sim::run_scenario(fx().site, dm, sc1, Law::kGpc, false);
  print(s1a), print(s1b);
  EXPECT_NEAR(s1a.metrics[0].settling_2pct_s, s1b.metrics[0].settling_2pct_s, 10.0);
  for (int p = 0; p < 3; ++p) {
    const auto i = static_cast<std::size_t>(p);
    EXPECT_NEAR(s1a.metrics[i].max_abs_dev_m, s1b.metrics[i].max_abs_dev_m, 0.0005) << p;
  }
}

// S5: gains +30 %, delays +20 % against the design model: every controller stays stable.
TEST(ClosedLoop, MismatchedPlantStaysStable) {
  for (const char* file : {"s5_1_pool1_step_mismatch.toml", "s5_2_pool2_step_mismatch.toml",
                           "s5_3_pool3_step_mismatch.toml", "s5_4_pool2_offtake_mismatch.toml"}) {
    for (Law law : {Law::kGpcGpi, Law::kGpc, Law::kPi}) {
      const auto r = run(file, law);
      print(r);
      for (int p = 0; p < r.n_pools; ++p) {
        const auto i = static_cast<std::size_t>(p);
        // Stable: back near the setpoint at the end, with bounded excursions on the way.
        const double tol =
            (law == Law::kGpc && std::string(file).find("offtake") != std::string::npos) ? 0.02 : 0.005;
        EXPECT_LT(r.final_abs_dev_m[i], tol) << file << " " << control::law_name(law) << " pool " << p + 1;
        EXPECT_LT(r.metrics[i].max_abs_dev_m, 0.2)
            << file << " " << control::law_name(law) << " pool " << p + 1;
      }
      expect_limits(r);
    }
  }
}
