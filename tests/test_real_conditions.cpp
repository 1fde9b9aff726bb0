// Control under real conditions (issue 10), through the firmware's loop in virtual time with the
// shipped gains: a gate on its limit or unavailable must not cost the free pools their setpoints,
// measured against the online constrained QP of the same cost (control::QpBaseline) in the same
// process. Figures go to docs/RESULTS.md ("Control under real conditions").
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>

#include "acequia/config/gains_file.hpp"
#include "acequia/config/site.hpp"
#include "acequia/sim/runner.hpp"
#include "test_util.hpp"

using namespace acequia;
using control::Law;
using control::LimitMode;

namespace {
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
struct Fixture {
  control::PlantModel site = config::load_site(test::site_path());
  std::unique_ptr<control::Gains> tuned = config::load_gains(test::site_file("gains.toml"), site);
};
Fixture& fx() {
  static Fixture f;
  return f;
}
sim::Scenario scenario(const char* file) {
  return sim::load_scenario(test::site_file(std::string("scenarios/") + file));
}
sim::RunResult run(const sim::Scenario& sc, Law law, LimitMode lim) {
  sim::RunOptions o;
  o.limits = lim;
  return sim::run_scenario(fx().site, *fx().tuned, sc, law, o);
}
double itae(const sim::RunResult& r, unsigned pools = ~0U) {
  double s = 0.0;
  for (int p = 0; p < r.n_pools; ++p)
    if ((pools >> p) & 1U) s += r.metrics[us(p)].itae;
  return s;
}
void print(const sim::RunResult& r) {
  std::printf("  %-4s %-8s %-8s ITAE all %10.1f |", r.scenario.c_str(), control::law_name(r.law),
              control::limit_mode_name(r.limits), itae(r));
  for (int p = 0; p < r.n_pools; ++p)
    std::printf(" pool %d end %6.2f mm ovs %5.1f %% max %5.1f mm |", p + 1, 1e3 * r.final_abs_dev_m[us(p)],
                r.metrics[us(p)].stepped ? r.metrics[us(p)].overshoot_pct : 0.0,
                1e3 * r.metrics[us(p)].max_abs_dev_m);
  std::printf("\n");
}
}  // namespace

// S6: an offtake on pool 3 that needs more than gate 3's travel while pool 1 steps. Pool 3 cannot
// reach its setpoint; pools 1 and 2 can, and with the constraint-aware law they do, as with the QP.
// Clipping the unconstrained move leaves offsets on them (the behaviour the issue reports).
TEST(Limits, AGateOnItsLimitCostsTheFreePoolsNothing) {
  const auto sc = scenario("s6_pool3_saturated.toml");
  for (Law law : {Law::kGpcGpi, Law::kGpc}) {
    const auto clip = run(sc, law, LimitMode::kClip);
    const auto pat = run(sc, law, LimitMode::kPatterns);
    const auto qp = run(sc, law, LimitMode::kSolver);
    print(clip), print(pat), print(qp);
    // Gate 3 is on its limit for the whole run after the offtake (+0.25 m from the operating point).
    EXPECT_NEAR(pat.max_opening_m[2], fx().site.gates[2].max_opening_m, 1e-9);
    for (int p : {0, 1}) {
      EXPECT_LT(pat.final_abs_dev_m[us(p)], 1e-4) << control::law_name(law) << " pool " << p + 1;
      EXPECT_LT(qp.final_abs_dev_m[us(p)], 1e-4) << control::law_name(law) << " pool " << p + 1;
    }
    EXPECT_GT(std::max(clip.final_abs_dev_m[0], clip.final_abs_dev_m[1]), 5e-3) << control::law_name(law);
    // Pool 3's offset is what gate 3's travel leaves, the same for every law.
    EXPECT_NEAR(pat.final_abs_dev_m[2], qp.final_abs_dev_m[2], 1e-4);
    EXPECT_LE(itae(pat), 1.10 * itae(qp)) << control::law_name(law);
    EXPECT_LE(itae(pat, 0b011), 1.10 * itae(qp, 0b011)) << control::law_name(law);
    EXPECT_LT(itae(pat, 0b011), itae(clip, 0b011)) << control::law_name(law);
    EXPECT_LE(pat.metrics[0].settling_2pct_s, 180.0) << control::law_name(law);
  }
}

// S7: S1 with gate 2 in local for 100 s from the step, and the same with gate 2 in manual at its
// opening: the law plans around the gate it cannot move, and every pool ends on its setpoint.
TEST(Limits, AnUnavailableGateIsPlannedAround) {
  auto local = scenario("s7_gate2_local.toml");
  sim::Scenario manual = local;
  manual.name = "S7m";
  manual.plant_events.clear();
  sim::GateCommandEvent hold;
  hold.t_s = 60.0;
  hold.gate = 1;
  hold.opening_m = fx().site.gates[1].opening_op_m;
  manual.gate_commands.push_back(hold);
  hold.t_s = 160.0;
  hold.kind = sim::GateCommandEvent::Kind::kAuto;
  manual.gate_commands.push_back(hold);
  for (const auto* sc : {&local, &manual})
    for (Law law : {Law::kGpcGpi, Law::kGpc}) {
      const auto clip = run(*sc, law, LimitMode::kClip);
      const auto pat = run(*sc, law, LimitMode::kPatterns);
      const auto qp = run(*sc, law, LimitMode::kSolver);
      print(clip), print(pat), print(qp);
      for (int p = 0; p < pat.n_pools; ++p)
        EXPECT_LT(pat.final_abs_dev_m[us(p)], 1e-4) << sc->name << " pool " << p + 1;
      EXPECT_LE(itae(pat), 1.10 * itae(qp)) << sc->name << " " << control::law_name(law);
      EXPECT_LE(itae(pat), itae(clip)) << sc->name << " " << control::law_name(law);
      EXPECT_LE(pat.metrics[0].overshoot_pct, clip.metrics[0].overshoot_pct + 0.5) << sc->name;
      EXPECT_LE(pat.metrics[1].max_abs_dev_m, clip.metrics[1].max_abs_dev_m) << sc->name;
      EXPECT_LE(pat.metrics[0].settling_2pct_s, 180.0) << sc->name;
    }
}

// With no limit binding (S1, S2, S3) the constraint-aware law is the unconstrained law: the same runs.
TEST(Limits, NothingChangesWhenNoLimitBinds) {
  for (const char* f : {"s2_pool2_step.toml", "s4_pool2_offtake.toml"}) {
    const auto sc = scenario(f);
    const auto clip = run(sc, Law::kGpcGpi, LimitMode::kClip);
    const auto pat = run(sc, Law::kGpcGpi, LimitMode::kPatterns);
    for (int p = 0; p < pat.n_pools; ++p)
      EXPECT_NEAR(pat.metrics[us(p)].itae, clip.metrics[us(p)].itae, 1e-9 * (1 + clip.metrics[us(p)].itae))
          << f;
  }
}
