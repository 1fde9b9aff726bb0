// Control under real conditions (issue 10), through the firmware's loop in virtual time with the
// shipped gains: a gate on its limit or unavailable must not cost the free pools their setpoints,
// measured against the online constrained QP of the same cost (control::QpBaseline) in the same
// process. Figures go to docs/RESULTS.md ("Control under real conditions").
#include <gtest/gtest.h>
#include "acequia/control/index.hpp"

#include <array>
#include <cmath>
#include <cstdio>
#include <string>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/sim/runner.hpp"
#include "test_util.hpp"

using namespace acequia;
using control::Law;
using control::LimitMode;

namespace {
using acequia::us;
struct Fixture {
  control::PlantModel site = formats::load_site(test::site_path());
  std::unique_ptr<control::Gains> tuned = formats::load_gains(test::site_file("gains.toml"), site);
};
Fixture& fx() {
  static Fixture f;
  return f;
}
formats::Scenario scenario(const char* file) {
  return formats::load_scenario(test::site_file(std::string("scenarios/") + file));
}
sim::RunResult run(const formats::Scenario& sc, Law law, LimitMode lim, bool trace = false) {
  sim::RunOptions o;
  o.limits = lim;
  o.keep_trace = trace;
  return sim::run_scenario(fx().site, *fx().tuned, sc, law, o);
}
double itae(const sim::RunResult& r, unsigned pools = ~0U) {
  double s = 0.0;
  for (int p = 0; p < r.n_pools; ++p)
    if ((pools >> p) & 1U) s += r.metrics[us(p)].itae;
  return s;
}
std::string fmt_case(int pool, const char* sensors) {
  return "late step pool " + std::to_string(pool + 1) + ", " + sensors;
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
  formats::Scenario manual = local;
  manual.name = "S7m";
  manual.plant_events.clear();
  formats::GateCommandEvent hold;
  hold.t_s = 60.0;
  hold.gate = 1;
  hold.opening_m = fx().site.gates[1].opening_op_m;
  manual.gate_commands.push_back(hold);
  hold.t_s = 160.0;
  hold.kind = formats::GateCommandEvent::Kind::kAuto;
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

// A gate working close to its travel limit must not limit-cycle. S2 (+10 cm on pool 2) on the
// Saint-Venant plant at 130 % flow with the gains designed from the identified model: gate 2 ends at
// 0.54 m of its 0.55 m. The law used to plan gate 2 as a full-rate ramp to its limit whenever its plan
// ended beyond it, also when the unconstrained first move was small; with a reference trajectory of
// 90 s on every pool that switching between a ramp and the free plan was a limit cycle of 200 s
// (gates travelling 0.4-1.1 m in 30 min) where the QP and the clip law are still. Now a ramp is
// planned only for a gate pushed at its rate (S6 above keeps that case).
TEST(Limits, NoLimitCycleCloseToATravelLimit) {
  const std::string dir = test::site_file("identified/");
  const auto site = formats::load_site(dir + "site.toml");
  auto gains = formats::load_gains(dir + "gains.toml", site);
  for (int p = 0; p < 3; ++p) gains->reference_tau_s[us(p)] = 90.0;
  auto sc = scenario("s2_pool2_step.toml");
  sc.duration_s = 3600.0;
  sc.plant_kind = sim_hal::PlantKind::kSaintVenant;
  sc.hydraulics_path = test::site_file("hydraulics.toml");
  sc.flow_scale = 1.3;
  for (LimitMode lim : {LimitMode::kPatterns, LimitMode::kSolver}) {
    sim::RunOptions o;
    o.limits = lim;
    o.keep_trace = true;
    const auto r = sim::run_scenario(site, *gains, sc, Law::kGpcGpi, o);
    print(r);
    std::array<double, 3> travel{};
    for (std::size_t k = 1; k < r.trace.size(); ++k)
      if (r.trace[k].t_s > 1800.0)
        for (int g = 0; g < 3; ++g)
          travel[us(g)] += std::fabs(r.trace[k].position_m[us(g)] - r.trace[k - 1].position_m[us(g)]);
    std::printf("  %s: gate travel over the last 30 min %.4f / %.4f / %.4f m, gate 2 up to %.4f m\n",
                control::limit_mode_name(lim), travel[0], travel[1], travel[2], r.max_opening_m[1]);
    for (int g = 0; g < 3; ++g)
      EXPECT_LT(travel[us(g)], 0.005) << control::limit_mode_name(lim) << " gate " << g + 1;
    EXPECT_GT(r.max_opening_m[1], site.gates[1].max_opening_m - 0.02);  // the case is near the limit
    EXPECT_LT(r.final_abs_dev_m[1], 0.001) << control::limit_mode_name(lim);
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

// Noise: with sigma = 3 mm on every level sensor (the site declares 1 mm; the observers are the
// steady-state Kalman filters designed for the declared sensors, controller.toml [observer]), GPC+GPI
// must not turn noise into gate wear: its gates travel at most 1.5x as far as plain GPC's, the true
// levels stay at least as close to their setpoints, and it keeps its zero-offset advantage under the
// S4 offtake.
TEST(Noise, TheObserverKeepsSensorNoiseOffTheGates) {
  for (const char* f : {"s1_pool1_step.toml", "s4_pool2_offtake.toml"}) {
    auto sc = scenario(f);
    sc.sim.noise_std_m = 0.003;
    sc.duration_s = 3600.0;
    const auto gpi = run(sc, Law::kGpcGpi, LimitMode::kPatterns);
    const auto gpc = run(sc, Law::kGpc, LimitMode::kPatterns);
    double ss_gpi = 0.0, ss_gpc = 0.0;
    for (int p = 0; p < gpi.n_pools; ++p) {
      std::printf("  %s sigma 3 mm pool %d: rms %.2f / %.2f mm, end %.2f / %.2f mm (gpc-gpi / gpc)\n", f,
                  p + 1, 1e3 * gpi.metrics[us(p)].rms_m, 1e3 * gpc.metrics[us(p)].rms_m,
                  1e3 * gpi.final_abs_dev_m[us(p)], 1e3 * gpc.final_abs_dev_m[us(p)]);
      ss_gpi += gpi.metrics[us(p)].rms_m * gpi.metrics[us(p)].rms_m;
      ss_gpc += gpc.metrics[us(p)].rms_m * gpc.metrics[us(p)].rms_m;
    }
    for (int g = 0; g < gpi.n_gates; ++g) {
      std::printf("  %s sigma 3 mm gate %d: travel %.3f / %.3f m/h, reversals %ld / %ld\n", f, g + 1,
                  gpi.gate_travel_m_per_h[us(g)], gpc.gate_travel_m_per_h[us(g)], gpi.gate_reversals[us(g)],
                  gpc.gate_reversals[us(g)]);
      EXPECT_LE(gpi.gate_travel_m_per_h[us(g)], 1.5 * gpc.gate_travel_m_per_h[us(g)])
          << f << " gate " << g + 1;
      EXPECT_GT(gpi.gate_travel_m_per_h[us(g)], 0.0);
    }
    // True-level RMS error over all pools (the stepped pool's transient is the same for both laws).
    EXPECT_LE(ss_gpi, ss_gpc) << f;
    // Per pool, over many noise sequences: on S1's stepped pool the 2-minute step transient
    // dominates the RMS, and one noise sequence can favour either law there (seed 1, the tables'
    // run, favours GPC by 0.04 mm while GPC+GPI regulates better before and after the step), so the
    // per-pool target is judged on the mean square over 20 seeds.
    constexpr int kSeeds = 20;
    std::array<double, control::kMaxPools> ms_gpi{}, ms_gpc{};
    std::array<int, control::kMaxPools> gpc_better{};
    for (int seed = 1; seed <= kSeeds; ++seed) {
      auto ss = sc;
      ss.sim.seed = static_cast<std::uint64_t>(seed);
      const auto a = run(ss, Law::kGpcGpi, LimitMode::kPatterns);
      const auto b = run(ss, Law::kGpc, LimitMode::kPatterns);
      for (int p = 0; p < a.n_pools; ++p) {
        ms_gpi[us(p)] += a.metrics[us(p)].rms_m * a.metrics[us(p)].rms_m / kSeeds;
        ms_gpc[us(p)] += b.metrics[us(p)].rms_m * b.metrics[us(p)].rms_m / kSeeds;
        if (b.metrics[us(p)].rms_m < a.metrics[us(p)].rms_m) ++gpc_better[us(p)];
      }
    }
    for (int p = 0; p < gpi.n_pools; ++p) {
      std::printf(
          "  %s sigma 3 mm pool %d: rms over %d seeds %.2f / %.2f mm (gpc-gpi / gpc), gpc better in %d\n", f,
          p + 1, kSeeds, 1e3 * std::sqrt(ms_gpi[us(p)]), 1e3 * std::sqrt(ms_gpc[us(p)]), gpc_better[us(p)]);
      EXPECT_LE(ms_gpi[us(p)], ms_gpc[us(p)]) << f << " pool " << p + 1;
    }
    if (std::string(f) == "s4_pool2_offtake.toml") {
      for (int p = 0; p < gpi.n_pools; ++p)
        EXPECT_LE(gpi.metrics[us(p)].rms_m, gpc.metrics[us(p)].rms_m) << p + 1;
      EXPECT_LT(gpi.final_abs_dev_m[1], 0.3 * gpc.final_abs_dev_m[1]);
      EXPECT_LT(gpi.final_abs_dev_m[1], 1.5e-3);
    }
  }
}

// The case grid (virtual time): a setpoint step on each pool after the canal has rested for 10 min
// (longer than the stuck-sensor window, so the level has not changed for minutes when the gates
// start to move), with clean, quantised (0.5, 1, 5 mm), noisy (sigma 1, 3 mm) and noisy quantised
// sensors, for every law. No fault may latch on a healthy canal, and the stepped pool must reach its
// setpoint: its true level within what the sensor can resolve (half a quantum plus the noise's share)
// over the last 5 min (GPC+GPI and GPC; the PI baseline, which has no noise filter, is held only to
// "no false fault"). Figures: docs/RESULTS.md ("Late steps, quantisation and noise").
namespace {
struct SensorCase {
  const char* name;
  double noise_m, quantum_m;
};
constexpr SensorCase kSensorCases[] = {
    {"clean", 0.0, 0.0},           {"q 0.5 mm", 0.0, 0.0005},     {"q 1 mm", 0.0, 0.001},
    {"q 5 mm", 0.0, 0.005},        {"sigma 1 mm", 0.001, 0.0},    {"sigma 3 mm", 0.003, 0.0},
    {"sigma 1 q 1", 0.001, 0.001}, {"sigma 3 q 5", 0.003, 0.005},
};
}  // namespace

TEST(Grid, LateStepsOnEveryPoolWithEverySensorAndLaw) {
  const double rest_s = 600.0;
  for (int pool = 0; pool < 3; ++pool)
    for (const auto& sc_case : kSensorCases)
      for (Law law : {Law::kGpcGpi, Law::kGpc, Law::kPi}) {
        formats::Scenario sc;
        sc.path = "grid";
        sc.name = fmt_case(pool, sc_case.name);
        sc.duration_s = rest_s + 2400.0;
        sc.sim.noise_std_m = sc_case.noise_m;
        sc.sim.quantum_m = sc_case.quantum_m;
        sc.sim.seed = 7;
        const double step = pool == 2 ? 0.05 : 0.10;
        sc.setpoints.push_back(formats::SetpointEvent{rest_s, pool, step});
        const auto r = run(sc, law, LimitMode::kPatterns, true);
        // A latched fault (a level's or a gate's) hands the gate to its fault action: never here.
        unsigned faulted = 0;
        for (const auto& row : r.trace)
          for (int g = 0; g < r.n_gates; ++g)
            if (row.mode[us(g)] != nullptr && std::string(row.mode[us(g)]).find("fault") != std::string::npos)
              faulted |= 1U << g;
        const double tol = 1e-3 + 0.5 * sc_case.quantum_m + 0.5 * sc_case.noise_m;
        std::printf(
            "  pool %d %-12s %-8s: end %.2f mm (tol %.2f), settle5 %.0f s, gates under a fault action %x\n",
            pool + 1, sc_case.name, control::law_name(law), 1e3 * r.final_abs_dev_m[us(pool)], 1e3 * tol,
            r.metrics[us(pool)].settling_5pct_s, faulted);
        EXPECT_EQ(faulted, 0u) << sc.name << " " << control::law_name(law)
                               << ": a gate went to its fault action";
        // The PI baseline has no filter for noise: its figures are reported, not held to the tolerance.
        if (law != Law::kPi)
          EXPECT_LE(r.final_abs_dev_m[us(pool)], tol) << sc.name << " " << control::law_name(law);
      }
}
