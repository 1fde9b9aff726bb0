// Verification of the Saint-Venant plant (sim_hal/saint_venant.hpp): structure laws, still water,
// mass balance, steady profiles against an independent gradually-varied-flow integration, wave
// travel time, grid convergence, refusal of garbage, and the PAC-UPC calibration against Eq. 10.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <new>
#include <string>
#include <vector>

#include "acequia/formats/toml_util.hpp"
#include "acequia/formats/hydraulics_file.hpp"
#include "acequia/sim_hal/saint_venant.hpp"
#include "gvf_profile.hpp"

// Allocation counter for the allocation-free check of step(): every operator new of this binary.
namespace {
std::atomic<long> g_allocs{0};
}
void* operator new(std::size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n == 0 ? 1 : n)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept {
  std::free(p);
}
void operator delete(void* p, std::size_t) noexcept {
  std::free(p);
}
#include "alloc_forms.hpp"  // the other new/delete forms, paired with the counting ones above

using namespace acequia::sim_hal;
using acequia::formats::load_hydraulics;
using acequia::formats::parse_hydraulics;

namespace {

const std::string kSite = ACEQUIA_SITE_DIR;

Hydraulics pac_upc() {
  return load_hydraulics(kSite + "/hydraulics.toml");
}

// One prismatic pool fed from a reservoir through a gate, ending in a spillway.
Hydraulics one_pool(double length_m, double width_m, double side_slope, double slope, double n,
                    double crest_m, double reservoir_m) {
  Hydraulics h;
  h.name = "one-pool";
  PoolSpec p;
  p.name = "pool-1";
  p.length_m = length_m;
  p.bottom_width_m = width_m;
  p.side_slope = side_slope;
  p.bed_slope = slope;
  p.manning_n = n;
  p.bed_elevation_m = slope * length_m;  // bed at 0 at the downstream end
  h.pools.push_back(p);
  GateSpec g;
  g.name = "gate-1";
  g.width_m = width_m;
  g.cd = 0.6;
  h.gates.push_back(g);
  h.spillway.crest_height_m = crest_m;
  h.spillway.width_m = width_m;
  h.reservoir.level_m = reservoir_m;
  return h;
}

SaintVenant make(const Hydraulics& h) {
  SaintVenant sv;
  std::string err;
  EXPECT_TRUE(sv.configure(h, &err)) << err;
  return sv;
}

// Immediate jump and delay read off a step response dh[k] = response at t = (k+1) dt, per unit input:
// the front is where |d dh/dt| peaks; it ends where the rate falls below a tenth of the peak; the
// jump is the change at that point and the delay the time the change first reaches half the jump
// (the midpoint of the front, which the scheme smears symmetrically about the characteristic).
struct ReadOff {
  double jump = 0.0;
  double delay_s = 0.0;
  int front_end = 0;  // sample index where the front ends
};
ReadOff read_off(const std::vector<double>& dh, double dt, double t_max) {
  const int n = std::min(static_cast<int>(dh.size()), static_cast<int>(t_max / dt));
  double smax = 0.0, prev = 0.0;
  int kmax = 0;
  for (int k = 0; k < n; ++k) {
    const double s = std::fabs(dh[static_cast<std::size_t>(k)] - prev);
    if (s > smax) {
      smax = s;
      kmax = k;
    }
    prev = dh[static_cast<std::size_t>(k)];
  }
  int kend = kmax;
  for (int k = kmax + 1; k < n; ++k)
    if (std::fabs(dh[static_cast<std::size_t>(k)] - dh[static_cast<std::size_t>(k - 1)]) < 0.1 * smax) {
      kend = k - 1;
      break;
    }
  ReadOff r;
  r.front_end = kend;
  r.jump = dh[static_cast<std::size_t>(kend)];
  prev = 0.0;
  for (int k = 0; k <= kend; ++k) {
    const double v = std::fabs(dh[static_cast<std::size_t>(k)]);
    if (v >= 0.5 * std::fabs(r.jump)) {
      const double f = (0.5 * std::fabs(r.jump) - prev) / (v - prev);
      r.delay_s = (k + f) * dt;
      break;
    }
    prev = v;
  }
  return r;
}

// A smooth ramp (smoothstep) from a0 to a1 starting at t0 whose peak rate is rate_m_s.
double smooth_move(double t, double t0, double a0, double a1, double rate_m_s) {
  const double dur = 1.5 * std::fabs(a1 - a0) / rate_m_s;
  if (t <= t0) return a0;
  if (t >= t0 + dur) return a1;
  const double u = (t - t0) / dur;
  return a0 + (a1 - a0) * u * u * (3.0 - 2.0 * u);
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Structure laws

TEST(GateLaw, FreeFlowIgnoresTailwaterSubmergedDoesNot) {
  GateSpec g;
  g.width_m = 0.44;
  g.cd = 0.6;
  g.cc = 0.61;
  const double a = 0.2, sill = 0.0, zu = 1.0;
  const StructureFlow f1 = gate_law(g, a, zu, 0.05, sill, 9.81, 1e-3);
  const StructureFlow f2 = gate_law(g, a, zu, 0.10, sill, 9.81, 1e-3);
  EXPECT_EQ(f1.regime, GateRegime::kFree);
  EXPECT_EQ(f2.regime, GateRegime::kFree);
  EXPECT_DOUBLE_EQ(f1.q_m3_s, f2.q_m3_s);
  EXPECT_NEAR(f1.q_m3_s, 0.6 * 0.44 * a * std::sqrt(2 * 9.81 * (zu - 0.61 * a)), 1e-12);
  EXPECT_EQ(f1.dq_dzd, 0.0);
  const StructureFlow s1 = gate_law(g, a, zu, 0.8, sill, 9.81, 1e-3);
  const StructureFlow s2 = gate_law(g, a, zu, 0.9, sill, 9.81, 1e-3);
  EXPECT_EQ(s1.regime, GateRegime::kSubmerged);
  EXPECT_NEAR(s1.q_m3_s, 0.6 * 0.44 * a * std::sqrt(2 * 9.81 * 0.2), 1e-12);
  EXPECT_GT(s1.q_m3_s, s2.q_m3_s);  // a higher tailwater passes less
  EXPECT_LT(s1.dq_dzd, 0.0);
}

TEST(GateLaw, ReversedHeadsAndClosedGiveZero) {
  GateSpec g;
  g.width_m = 0.44;
  const StructureFlow r = gate_law(g, 0.3, 0.8, 0.85, 0.0, 9.81, 1e-3);
  EXPECT_EQ(r.regime, GateRegime::kReversed);
  EXPECT_EQ(r.q_m3_s, 0.0);
  EXPECT_EQ(r.dq_dzu, 0.0);
  EXPECT_EQ(r.dq_dzd, 0.0);
  const StructureFlow c = gate_law(g, 0.0, 1.5, 0.5, 0.0, 9.81, 1e-3);
  EXPECT_EQ(c.regime, GateRegime::kClosed);
  EXPECT_EQ(c.q_m3_s, 0.0);
  EXPECT_EQ(gate_law(g, 0.3, 0.8, 0.8, 0.0, 9.81, 1e-3).q_m3_s, 0.0);  // equal heads
}

TEST(GateLaw, ContinuousAtFreeSubmergedTransitionAndAtZeroHead) {
  GateSpec g;
  g.width_m = 0.44;
  g.cd = 0.6;
  g.cc = 0.61;
  const double a = 0.2, zu = 1.0, zt = g.cc * a;  // transition tailwater
  const double below = gate_law(g, a, zu, zt - 1e-9, 0.0, 9.81, 1e-3).q_m3_s;
  const double above = gate_law(g, a, zu, zt + 1e-9, 0.0, 9.81, 1e-3).q_m3_s;
  EXPECT_EQ(gate_law(g, a, zu, zt + 1e-9, 0.0, 9.81, 1e-3).regime, GateRegime::kSubmerged);
  EXPECT_NEAR(below, above, 1e-8 * below);
  // Through zero head (submerged side): value and slope both go to 0, no jump.
  double prev = gate_law(g, a, 0.8 + 5e-3, 0.8, 0.0, 9.81, 1e-3).q_m3_s;
  for (int k = 0; k < 600; ++k) {  // dh from 5 mm down to -1 mm in 10 um steps
    const double dh = 5e-3 - 1e-5 * k;
    const double q = gate_law(g, a, 0.8 + dh, 0.8, 0.0, 9.81, 1e-3).q_m3_s;
    EXPECT_LE(q, prev + 1e-15);
    EXPECT_LT(std::fabs(q - prev), 2e-4);  // no step anywhere
    prev = q;
  }
  EXPECT_EQ(prev, 0.0);
}

TEST(GateLaw, DerivativesMatchFiniteDifferences) {
  GateSpec g;
  g.width_m = 0.44;
  g.cd = 0.55;
  const double e = 1e-7;
  // free, submerged, lifted clear of the water, within the smoothing band
  const double cases[][3] = {{0.2, 1.0, 0.05}, {0.3, 1.0, 0.8}, {0.9, 0.6, 0.1}, {0.3, 0.8004, 0.8}};
  for (const auto& c : cases) {
    const StructureFlow f = gate_law(g, c[0], c[1], c[2], 0.0, 9.81, 1e-3);
    const double du = (gate_law(g, c[0], c[1] + e, c[2], 0.0, 9.81, 1e-3).q_m3_s -
                       gate_law(g, c[0], c[1] - e, c[2], 0.0, 9.81, 1e-3).q_m3_s) /
                      (2 * e);
    const double dd = (gate_law(g, c[0], c[1], c[2] + e, 0.0, 9.81, 1e-3).q_m3_s -
                       gate_law(g, c[0], c[1], c[2] - e, 0.0, 9.81, 1e-3).q_m3_s) /
                      (2 * e);
    EXPECT_NEAR(f.dq_dzu, du, 1e-5 * std::max(1.0, std::fabs(du))) << c[0] << " " << c[1] << " " << c[2];
    EXPECT_NEAR(f.dq_dzd, dd, 1e-5 * std::max(1.0, std::fabs(dd))) << c[0] << " " << c[1] << " " << c[2];
  }
}

TEST(GateLaw, SmoothSqrtIsC1) {
  const double eps = 1e-3;
  double d = 0.0;
  EXPECT_EQ(smooth_sqrt(-1.0, eps, &d), 0.0);
  EXPECT_EQ(d, 0.0);
  EXPECT_EQ(smooth_sqrt(0.0, eps, &d), 0.0);
  double dl = 0.0, dr = 0.0;
  EXPECT_NEAR(smooth_sqrt(eps * (1 - 1e-12), eps, &dl), std::sqrt(eps), 1e-12);
  smooth_sqrt(eps * (1 + 1e-12), eps, &dr);
  EXPECT_NEAR(dl, dr, 1e-6 * dr);
  EXPECT_NEAR(smooth_sqrt(0.04, eps, &d), 0.2, 1e-15);
}

TEST(WeirLaw, ZeroBelowCrestPowerOneAndAHalfAbove) {
  SpillwaySpec w;
  w.width_m = 0.44;
  w.cd = 0.42;
  EXPECT_EQ(weir_law(w, 0.4, 0.5, 9.81).q_m3_s, 0.0);
  const double q1 = weir_law(w, 0.6, 0.5, 9.81).q_m3_s, q2 = weir_law(w, 0.7, 0.5, 9.81).q_m3_s;
  EXPECT_NEAR(q1, 0.42 * 0.44 * std::sqrt(2 * 9.81) * std::pow(0.1, 1.5), 1e-14);
  EXPECT_NEAR(q2 / q1, std::pow(2.0, 1.5), 1e-12);
}

// ---------------------------------------------------------------------------------------------
// The hydraulics file

TEST(HydraulicsFile, PacUpcLoadsAndMatchesThePaper) {
  const Hydraulics h = pac_upc();
  ASSERT_EQ(h.pools.size(), 3u);
  double total = 0.0;
  for (const PoolSpec& p : h.pools) {
    total += p.length_m;
    EXPECT_DOUBLE_EQ(p.bottom_width_m, 0.44);
    EXPECT_DOUBLE_EQ(p.side_slope, 0.0);  // rectangular
    EXPECT_DOUBLE_EQ(p.bed_slope, 0.0);   // zero slope
  }
  EXPECT_NEAR(total, 220.0, 1e-9);
  EXPECT_EQ(h.operating.gate_opening_m.size(), 3u);
}

namespace {
const char* kGood = R"(
[canal]
name = "t"
[reservoir]
level_m = 1.0
[[pools]]
length_m = 50.0
bottom_width_m = 0.44
manning_n = 0.016
bed_elevation_m = 0.0
[[gates]]
width_m = 0.44
cd = 0.6
[spillway]
crest_height_m = 0.5
width_m = 0.44
cd = 0.42
)";
std::string refused(const std::string& text) {
  try {
    (void)parse_hydraulics("hydraulics.toml", text);
  } catch (const acequia::formats::ConfigError& e) {
    return e.what();
  }
  return "(accepted)";
}
std::string with(const std::string& from, const std::string& to) {
  std::string s = kGood;
  const std::size_t at = s.find(from);
  EXPECT_NE(at, std::string::npos) << from;
  s.replace(at, from.size(), to);
  return s;
}
}  // namespace

TEST(HydraulicsFile, RefusesEachKindOfBadKeyNamingFileAndKey) {
  EXPECT_EQ(refused(kGood), "(accepted)");
  EXPECT_EQ(refused(with("length_m = 50.0", "length_m = -1")),
            "hydraulics.toml: pools[0].length_m must be in (0, 100000] m, got -1");
  EXPECT_NE(refused(with("length_m = 50.0", "length_m = 50.0\nlenght_m = 3"))
                .find("pools[0].lenght_m is not a known key"),
            std::string::npos);
  EXPECT_NE(refused(with("cd = 0.6", "cd = \"high\"")).find("hydraulics.toml: gates[0].cd must be a number"),
            std::string::npos);
  EXPECT_NE(refused(with("width_m = 0.44\ncd = 0.42", "cd = 0.42")).find("spillway.width_m is missing"),
            std::string::npos);
  EXPECT_NE(refused(with("manning_n = 0.016", "manning_n = 0.5"))
                .find("pools[0].manning_n must be in (0, 0.2]"),
            std::string::npos);
  EXPECT_NE(refused(with("[[gates]]", "[[gates]]\nwidth_m = 0.44\ncd = 0.6\n[[gates]]"))
                .find("hydraulics.toml: gates must list one gate per pool"),
            std::string::npos);
  EXPECT_NE(
      refused(with("level_m = 1.0", "level_m = 1.0\nschedule_t_s = [0, 10, 5]\nschedule_level_m = [1, 1, 1]"))
          .find("reservoir.schedule_t_s[2] must be greater than the previous time"),
      std::string::npos);
  EXPECT_NE(refused(with("level_m = 1.0", "level_m = 1.0\nschedule_t_s = [0, 10]"))
                .find("reservoir.schedule_level_m is missing"),
            std::string::npos);
  EXPECT_NE(refused(with("bed_elevation_m = 0.0", "bed_elevation_m = 0.0\nofftake = { mode = \"pipe\" }"))
                .find("pools[0].offtake.mode must be none, orifice or flow, got 'pipe'"),
            std::string::npos);
  EXPECT_NE(
      refused(with("bed_elevation_m = 0.0", "bed_elevation_m = 0.0\nofftake = { mode = \"flow\", cd = 0.6 }"))
          .find("pools[0].offtake.cd is only used with mode = \"orifice\""),
      std::string::npos);
  EXPECT_NE(refused(std::string(kGood) + "[solver]\ntheta = 0.4\n")
                .find("solver.theta must be in [0.5, 1], got 0.4"),
            std::string::npos);
  EXPECT_NE(refused(std::string(kGood) + "[solver]\nmax_iterations = 0\n")
                .find("solver.max_iterations must be in 1..1000"),
            std::string::npos);
  EXPECT_NE(refused(std::string(kGood) + "[solver]\ndx_m = 30\n")
                .find("pools[0].length_m must be at least 2 * solver.dx_m"),
            std::string::npos);
  EXPECT_NE(refused(std::string(kGood) + "[operating_point]\ngate_opening_m = [0.3, 0.3]\nlevel_m = [0.8]\n")
                .find("operating_point.gate_opening_m must list one opening per gate (1), got 2"),
            std::string::npos);
  EXPECT_NE(refused(std::string(kGood) + "[extra]\n").find("hydraulics.toml: extra is not a known key"),
            std::string::npos);
  EXPECT_NE(refused("[canal\n").find("hydraulics.toml:1:"), std::string::npos);  // syntax, with line
}

// ---------------------------------------------------------------------------------------------
// Operating point

TEST(OperatingPoint, PacUpcSteadyStateIsTheSitesOperatingPoint) {
  const Hydraulics h = pac_upc();
  SaintVenant sv = make(h);
  std::string err;
  ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  for (int p = 0; p < 3; ++p) {
    EXPECT_NEAR(sv.level_m(p), h.operating.level_m[static_cast<std::size_t>(p)], 1e-3) << "pool " << p + 1;
    EXPECT_EQ(sv.gate_regime(p), GateRegime::kSubmerged) << "gate " << p + 1;
    for (int j = 0; j < sv.n_nodes(p); ++j) EXPECT_LT(sv.froude(p, j), 0.2);
  }
  EXPECT_NEAR(sv.spill_flow_m3_s(), 0.150, 1e-3);
  // The steady state is a fixed point of the time stepping: an hour later nothing has moved.
  for (int k = 0; k < 3600; ++k)
    ASSERT_TRUE(sv.step(h.operating.gate_opening_m.data(), nullptr)) << sv.error();
  for (int p = 0; p < 3; ++p)
    EXPECT_NEAR(sv.level_m(p), h.operating.level_m[static_cast<std::size_t>(p)], 1e-3);
  EXPECT_LT(sv.total_iterations(), 2 * 3600 + 1);  // mostly one confirming iteration per step
}

// ---------------------------------------------------------------------------------------------
// Still water

TEST(StillWater, ClosedGatesStayStillForADay) {
  const Hydraulics h = pac_upc();
  SaintVenant sv = make(h);
  std::string err;
  const double depth[3] = {0.80, 0.80, 0.45};  // pool 3 below the crest (0.4774): no spill
  ASSERT_TRUE(sv.init_still(depth, &err)) << err;
  const double closed[3] = {0.0, 0.0, 0.0};
  const double v0 = sv.volume_m3();
  for (int k = 0; k < 86400; ++k) ASSERT_TRUE(sv.step(closed, nullptr)) << sv.error();
  std::printf("after a day: level changes %.1e %.1e %.1e m\n", sv.level_m(0) - depth[0],
              sv.level_m(1) - depth[1], sv.level_m(2) - depth[2]);
  for (int p = 0; p < 3; ++p) {
    EXPECT_NEAR(sv.level_m(p), depth[p], 1e-9);
    for (int j = 0; j < sv.n_nodes(p); ++j) EXPECT_EQ(sv.node_flow_m3_s(p, j), 0.0);
  }
  EXPECT_NEAR(sv.volume_m3(), v0, 1e-9 * v0);
  EXPECT_NEAR(sv.time_s(), 86400.0, 1e-6);
}

TEST(StillWater, OpenGatesAtEqualLevelsOnASlopedTrapezoidalBedStayStill) {
  // Three sloped trapezoidal pools with bed drops, every gate open, one still surface: zero head
  // across every gate (the smoothed root must give exactly zero there), the reservoir at the same
  // level, below the crest.
  Hydraulics h;
  h.name = "still";
  for (int p = 0; p < 3; ++p) {
    PoolSpec ps;
    ps.length_m = 80.0;
    ps.bottom_width_m = 0.6;
    ps.side_slope = 1.5;
    ps.bed_slope = 0.001;
    ps.manning_n = 0.02;
    ps.bed_elevation_m = 0.5 - 0.2 * p;
    h.pools.push_back(ps);
    GateSpec g;
    g.width_m = 0.6;
    h.gates.push_back(g);
  }
  h.spillway.crest_height_m = 1.2;
  h.spillway.width_m = 0.6;
  h.reservoir.level_m = 1.0;
  SaintVenant sv = make(h);
  // Surface at elevation 1.0 everywhere: depth at each pool end = 1.0 - the bed there.
  double depth[3];
  for (int p = 0; p < 3; ++p) depth[p] = 1.0 - (h.pools[static_cast<std::size_t>(p)].bed_elevation_m - 0.08);
  std::string err;
  ASSERT_TRUE(sv.init_still(depth, &err)) << err;
  const double open[3] = {0.3, 0.3, 0.3};
  for (int k = 0; k < 86400; ++k) ASSERT_TRUE(sv.step(open, nullptr)) << sv.error();
  double worst = 0.0;
  for (int p = 0; p < 3; ++p)
    for (int j = 0; j < sv.n_nodes(p); ++j) {
      EXPECT_NEAR(sv.node_surface_m(p, j), 1.0, 1e-9);
      worst = std::max(worst, std::fabs(sv.node_surface_m(p, j) - 1.0));
    }
  std::printf("after a day: worst surface change %.1e m\n", worst);
}

// ---------------------------------------------------------------------------------------------
// Mass balance

TEST(MassBalance, TwoHourRunWithGateMovesAndOfftakes) {
  const Hydraulics h = pac_upc();
  SaintVenant sv = make(h);
  std::string err;
  ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  const double v0 = sv.volume_m3();
  double open[3], off[3];
  for (int k = 0; k < 7200; ++k) {
    const double t = sv.time_s() + sv.dt_s();
    open[0] = 0.30 + 0.05 * std::sin(t / 300.0);
    open[1] = smooth_move(t, 600.0, 0.30, 0.22, 0.0015);
    open[2] = t < 3000.0 ? 0.30 : 0.36;  // a sudden move as well
    off[0] = t > 1800.0 && t < 4000.0 ? 0.02 : 0.0;
    off[1] = t > 2500.0 ? 0.03 : 0.0;
    off[2] = 0.01;
    ASSERT_TRUE(sv.step(open, off)) << sv.error();
  }
  const VolumeBalance& b = sv.balance();
  const double dv = sv.volume_m3() - v0;
  const double net = b.inflow_m3 - b.spill_m3 - b.offtake_m3;
  const double rel = std::fabs(dv - net) / b.inflow_m3;
  std::printf(
      "mass balance: dV %.6f m3, in %.3f, spill %.3f, offtakes %.3f, error %.3e m3 (%.2e of inflow)\n", dv,
      b.inflow_m3, b.spill_m3, b.offtake_m3, dv - net, rel);
  EXPECT_GT(b.offtake_m3, 10.0);
  EXPECT_GT(std::fabs(dv), 1.0);  // the run does move water in and out of storage
  EXPECT_LE(rel, 1e-6);
  EXPECT_LE(std::fabs(dv - net), 1e-6 * std::fabs(dv));  // also against the change itself
}

// ---------------------------------------------------------------------------------------------
// Steady state against the gradually-varied-flow equation

namespace {
// March from still water with fixed gates until steady, then compare every node with an RK4
// integration of dh/dx = (S0 - Sf)/(1 - Fr^2) from the pool's downstream depth.
void expect_converges_to_gvf(const Hydraulics& h, const double* open, const double* depth0, double run_s) {
  SaintVenant sv = make(h);
  std::string err;
  ASSERT_TRUE(sv.init_still(depth0, &err)) << err;
  const int steps = static_cast<int>(run_s / sv.dt_s());
  for (int k = 0; k < steps; ++k) ASSERT_TRUE(sv.step(open, nullptr)) << sv.error();
  // Steady: a further minute changes nothing measurable.
  std::vector<double> before;
  before.reserve(static_cast<std::size_t>(sv.n_pools()));
  for (int p = 0; p < sv.n_pools(); ++p) before.push_back(sv.level_m(p));
  for (int k = 0; k < 60; ++k) ASSERT_TRUE(sv.step(open, nullptr));
  double worst = 0.0;
  for (int p = 0; p < sv.n_pools(); ++p) {
    ASSERT_NEAR(sv.level_m(p), before[static_cast<std::size_t>(p)], 1e-6) << "not steady yet";
    std::vector<double> xs;
    xs.reserve(static_cast<std::size_t>(sv.n_nodes(p)));
    for (int j = 0; j < sv.n_nodes(p); ++j) xs.push_back(sv.node_x_m(p, j));
    const double q = sv.node_flow_m3_s(p, 0);
    ASSERT_GT(q, 0.01);
    const std::vector<double> ref =
        acequia::test::gvf_profile(h.pools[static_cast<std::size_t>(p)], q, sv.level_m(p), xs, h.g_m_s2);
    for (int j = 0; j < sv.n_nodes(p); ++j) {
      const double e = std::fabs(sv.node_depth_m(p, j) - ref[static_cast<std::size_t>(j)]);
      worst = std::max(worst, e);
      EXPECT_LT(e, 1e-3) << "pool " << p + 1 << " node " << j;
    }
    // And the depth really varies along the pool (the comparison is not trivial).
    EXPECT_GT(std::fabs(ref.front() - ref.back()), 0.01);
    std::printf("pool %d: Q %.4f m3/s, depth %.4f -> %.4f m\n", p + 1, q, ref.front(), ref.back());
  }
  // The direct steady solver finds the same state.
  SaintVenant direct = make(h);
  ASSERT_TRUE(direct.init_steady(open, nullptr, &err)) << err;
  for (int p = 0; p < sv.n_pools(); ++p) EXPECT_NEAR(direct.level_m(p), sv.level_m(p), 1e-6);
  std::printf("worst |h - h_gvf| = %.3e m\n", worst);
}
}  // namespace

TEST(Steady, ZeroSlopePacUpcConvergesToGvfProfile) {
  const Hydraulics h = pac_upc();
  const double open[3] = {0.30, 0.30, 0.30};
  const double depth0[3] = {0.70, 0.70, 0.70};
  expect_converges_to_gvf(h, open, depth0, 3.0 * 3600.0);
}

TEST(Steady, SlopedTrapezoidalPoolConvergesToGvfProfile) {
  // 800 m, 1 m bottom, 1.5:1 banks, S0 = 5e-4, n = 0.02: normal depth ~0.5 m at ~0.45 m3/s, and an
  // M1 curve from ~0.69 m at a 0.3 m weir back towards it: a profile set by friction and slope
  // together (a deep backwater would be nearly level and hide a wrong friction law).
  Hydraulics h = one_pool(800.0, 1.0, 1.5, 5e-4, 0.02, 0.3, 1.65);
  h.solver.dt_s = 2.0;
  h.solver.dx_m = 5.0;
  const double open[1] = {0.20};
  const double depth0[1] = {0.75};
  expect_converges_to_gvf(h, open, depth0, 4.0 * 3600.0);
}

// ---------------------------------------------------------------------------------------------
// Wave travel

TEST(WaveTravel, FlowStepReachesDownstreamEndAtCharacteristicSpeed) {
  Hydraulics h = one_pool(600.0, 0.44, 0.0, 0.0, 0.016, 0.5, 1.5);
  h.solver.dx_m = 1.0;
  h.solver.dt_s = 0.25;
  SaintVenant sv = make(h);
  std::string err;
  double open[1] = {0.20};
  ASSERT_TRUE(sv.init_steady(open, nullptr, &err)) << err;
  // Travel time of a small disturbance, integral of dx / (V + c) over the pool, c = sqrt(g A/B).
  double t_pred = 0.0, vc_mean = 0.0;
  const int n = sv.n_nodes(0);
  for (int j = 0; j + 1 < n; ++j) {
    double s = 0.0;
    for (int k = j; k <= j + 1; ++k) {
      const double hd = sv.node_depth_m(0, k);
      s += 0.5 * (sv.node_flow_m3_s(0, k) / (0.44 * hd) + std::sqrt(h.g_m_s2 * hd));
    }
    t_pred += (sv.node_x_m(0, j + 1) - sv.node_x_m(0, j)) / s;
    vc_mean += s / (n - 1);
  }
  const double t_simple = 600.0 / vc_mean;
  const double h0 = sv.level_m(0);
  open[0] = 0.205;  // a small flow step at the upstream end
  std::vector<double> dh;
  for (int k = 0; k < static_cast<int>(1.5 * t_pred / 0.25); ++k) {
    ASSERT_TRUE(sv.step(open, nullptr)) << sv.error();
    dh.push_back(sv.level_m(0) - h0);
  }
  const ReadOff r = read_off(dh, 0.25, 1.5 * t_pred);
  std::printf("wave: arrival %.2f s, L/(V+c) %.2f s (integral %.2f s), jump %.2f mm\n", r.delay_s, t_simple,
              t_pred, 1e3 * r.jump);
  EXPECT_GT(r.jump, 1e-4);
  EXPECT_NEAR(r.delay_s, t_simple, 0.05 * t_simple);
  EXPECT_NEAR(r.delay_s, t_pred, 0.05 * t_pred);
  // Nothing arrives before the characteristic: at 80 % of the travel time the end is untouched.
  EXPECT_LT(std::fabs(dh[static_cast<std::size_t>(0.8 * t_pred / 0.25)]), 0.01 * r.jump);
}

// ---------------------------------------------------------------------------------------------
// Grid convergence

namespace {
// S1-like open-loop trajectory: pool 1 raised ~10 cm by gate 1 opening and gate 2 closing at the
// motors' 1.5 mm/s, smoothly (smoothstep ramps), gate 3 following; levels sampled every second.
std::vector<std::vector<double>> s1_like(double dx_m, double dt_s, double* rise_m) {
  Hydraulics h = pac_upc();
  h.solver.dx_m = dx_m;
  h.solver.dt_s = dt_s;
  SaintVenant sv = make(h);
  std::string err;
  EXPECT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  std::vector<std::vector<double>> out(3);
  const double h1_0 = sv.level_m(0);
  const int per_s = static_cast<int>(std::lround(1.0 / dt_s));
  double open[3];
  for (int k = 0; k < 1800 * per_s; ++k) {
    const double t = sv.time_s() + dt_s;
    open[0] = smooth_move(t, 60.0, 0.30, 0.345, 0.0015);
    open[1] = smooth_move(t, 60.0, 0.30, 0.23, 0.0015);
    open[2] = smooth_move(t, 200.0, 0.30, 0.285, 0.0015);
    EXPECT_TRUE(sv.step(dt_s, open, nullptr)) << sv.error();
    if ((k + 1) % per_s == 0)
      for (int p = 0; p < 3; ++p) out[static_cast<std::size_t>(p)].push_back(sv.level_m(p));
  }
  *rise_m = sv.level_m(0) - h1_0;
  return out;
}
}  // namespace

TEST(Convergence, HalvingDxAndDtMovesS1LevelsByUnderOneMillimetre) {
  double rise = 0.0, rise_f = 0.0;
  const auto coarse = s1_like(2.0, 1.0, &rise);
  const auto fine = s1_like(1.0, 0.5, &rise_f);
  double worst = 0.0;
  for (int p = 0; p < 3; ++p)
    for (std::size_t k = 0; k < coarse[static_cast<std::size_t>(p)].size(); ++k)
      worst = std::max(
          worst, std::fabs(coarse[static_cast<std::size_t>(p)][k] - fine[static_cast<std::size_t>(p)][k]));
  std::printf("S1-like: pool 1 rise %.1f mm; max |coarse - fine| = %.3f mm\n", 1e3 * rise, 1e3 * worst);
  EXPECT_GT(rise, 0.08);
  EXPECT_LT(rise, 0.12);
  EXPECT_LT(worst, 1e-3);
}

// ---------------------------------------------------------------------------------------------
// Refusal: never a NaN level, and a message naming pool, node and time

TEST(Refusal, PoolRunningDryStopsWithPoolNodeAndTime) {
  Hydraulics h = pac_upc();
  h.pools[0].offtake.mode = OfftakeMode::kFlow;
  SaintVenant sv = make(h);
  std::string err;
  const double depth[3] = {0.80, 0.80, 0.45};
  ASSERT_TRUE(sv.init_still(depth, &err)) << err;
  const double closed[3] = {0.0, 0.0, 0.0};
  const double off[3] = {0.01, 0.0, 0.0};  // 10 l/s out of a closed pool of ~20 m3
  bool failed = false;
  double last_good = 0.0;
  for (int k = 0; k < 7200 && !failed; ++k) {
    failed = !sv.step(closed, off);
    if (!failed) last_good = sv.level_m(0);
  }
  ASSERT_TRUE(failed);
  const std::string msg = sv.error();
  std::printf("%s\n", msg.c_str());
  EXPECT_NE(msg.find("pool 1 node"), std::string::npos) << msg;
  EXPECT_NE(msg.find("t="), std::string::npos) << msg;
  EXPECT_NE(msg.find("depth"), std::string::npos) << msg;
  EXPECT_TRUE(std::isfinite(sv.level_m(0)));
  EXPECT_EQ(sv.level_m(0), last_good);  // the last good state stays
  EXPECT_GE(sv.level_m(0), h.solver.min_depth_m);
  EXPECT_FALSE(sv.step(closed, nullptr));  // and the plant stays failed
  EXPECT_EQ(msg, std::string(sv.error()));
}

TEST(Refusal, SupercriticalFlowStops) {
  // A high reservoir jetting into a shallow pool through a wide opening.
  Hydraulics h = one_pool(100.0, 0.44, 0.0, 0.0, 0.016, 0.5, 1.6);
  SaintVenant sv = make(h);
  std::string err;
  const double depth[1] = {0.12};
  ASSERT_TRUE(sv.init_still(depth, &err)) << err;
  const double open[1] = {0.5};
  bool failed = false;
  for (int k = 0; k < 60 && !failed; ++k) failed = !sv.step(open, nullptr);
  ASSERT_TRUE(failed);
  const std::string msg = sv.error();
  std::printf("%s\n", msg.c_str());
  EXPECT_NE(msg.find("Froude"), std::string::npos) << msg;
  EXPECT_NE(msg.find("pool 1 node"), std::string::npos) << msg;
  EXPECT_NE(msg.find("t="), std::string::npos) << msg;
  for (int j = 0; j < sv.n_nodes(0); ++j) EXPECT_TRUE(std::isfinite(sv.node_depth_m(0, j)));
}

TEST(Refusal, NewtonNotConvergingStops) {
  Hydraulics h = pac_upc();
  h.solver.max_iterations = 1;
  h.solver.newton_tol_m = 1e-14;
  h.solver.newton_tol_m3_s = 1e-14;
  SaintVenant sv = make(h);
  std::string err;
  ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  const double open[3] = {0.32, 0.30, 0.30};
  const double before = sv.level_m(0);
  ASSERT_FALSE(sv.step(open, nullptr));
  const std::string msg = sv.error();
  std::printf("%s\n", msg.c_str());
  EXPECT_NE(msg.find("Newton did not converge in 1 iterations"), std::string::npos) << msg;
  EXPECT_NE(msg.find("t=1.000 s: pool"), std::string::npos) << msg;
  EXPECT_NE(msg.find("node"), std::string::npos) << msg;
  EXPECT_EQ(sv.level_m(0), before);
  // The same run with the default iterations converges (the failure is the limit, not the step).
  SaintVenant ok = make(pac_upc());
  ASSERT_TRUE(ok.init_steady(h.operating.gate_opening_m.data(), nullptr, &err));
  EXPECT_TRUE(ok.step(open, nullptr)) << ok.error();
}

TEST(Refusal, NonFiniteInputsAndBadInitialisation) {
  const Hydraulics h = pac_upc();
  SaintVenant sv = make(h);
  std::string err;
  const double closed_one[3] = {0.3, 0.0, 0.3};
  EXPECT_FALSE(sv.init_steady(closed_one, nullptr, &err));
  EXPECT_NE(err.find("gate 2"), std::string::npos) << err;
  ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  const double nan_open[3] = {0.3, std::nan(""), 0.3};
  EXPECT_FALSE(sv.step(nan_open, nullptr));
  EXPECT_NE(std::string(sv.error()).find("gate 2 opening is not finite"), std::string::npos) << sv.error();
  EXPECT_TRUE(std::isfinite(sv.level_m(1)));
  Hydraulics bad = h;
  bad.gates.pop_back();
  SaintVenant b;
  EXPECT_FALSE(b.configure(bad, &err));
  EXPECT_NE(err.find("2 gates for 3 pools"), std::string::npos) << err;
}

// ---------------------------------------------------------------------------------------------
// Reversed heads are held at zero flow and reported

TEST(Gates, ReversedHeadsHoldZeroFlowAndRaiseANotice) {
  Hydraulics h = pac_upc();
  // The reservoir falls within a minute to 1.0 m, faster than pool 1 (surface 1.43 m) can drain:
  // gate 1's heads reverse until pool 1 has drained below the reservoir, then it flows again.
  h.reservoir.schedule_t_s = {0.0, 60.0, 120.0};
  h.reservoir.schedule_level_m = {1.693, 1.693, 1.0};
  SaintVenant sv = make(h);
  std::string err;
  ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
  int reversed_steps = 0;
  for (int k = 0; k < 900; ++k) {
    ASSERT_TRUE(sv.step(h.operating.gate_opening_m.data(), nullptr)) << sv.error();
    EXPECT_GE(sv.gate_flow_m3_s(0), 0.0) << "t=" << sv.time_s();  // never pumped back
    if (sv.gate_regime(0) == GateRegime::kReversed) {
      ++reversed_steps;
      EXPECT_EQ(sv.gate_flow_m3_s(0), 0.0) << "t=" << sv.time_s();
      EXPECT_GT(sv.node_surface_m(0, 0), sv.reservoir_level_m(sv.time_s()));
    }
  }
  std::printf("gate 1 reversed for %d s; notice: %s\n", reversed_steps, sv.notice());
  EXPECT_GT(reversed_steps, 30);
  EXPECT_EQ(sv.reversed_events(0), 1);
  EXPECT_EQ(sv.notices(), 1);
  EXPECT_NE(std::string(sv.notice()).find("gate 1: heads reversed, flow held at 0"), std::string::npos)
      << sv.notice();
  EXPECT_GT(sv.gate_flow_m3_s(0), 0.0);  // flowing again once pool 1 fell below the reservoir
}

// ---------------------------------------------------------------------------------------------
// Real-time properties

TEST(RealTime, StepAllocatesNothingAndIsDeterministic) {
  const Hydraulics h = pac_upc();
  SaintVenant a = make(h), b = make(h);
  std::string err;
  ASSERT_TRUE(a.init_steady(h.operating.gate_opening_m.data(), nullptr, &err));
  ASSERT_TRUE(b.init_steady(h.operating.gate_opening_m.data(), nullptr, &err));
  double open[3] = {0.3, 0.3, 0.3}, off[3] = {0.0, 0.01, 0.0};
  const long before = g_allocs.load();
  for (int k = 0; k < 600; ++k) {
    open[1] = 0.3 - 0.0001 * k;
    ASSERT_TRUE(a.step(open, off));
    ASSERT_TRUE(b.step(open, off));
  }
  EXPECT_EQ(g_allocs.load(), before);
  for (int p = 0; p < 3; ++p) EXPECT_EQ(a.level_m(p), b.level_m(p));  // bit for bit
}

// ---------------------------------------------------------------------------------------------
// Calibration of PAC-UPC against Eq. 10: open-loop +-1 cm gate steps from the operating point.

TEST(Calibration, PacUpcAgainstEq10) {
  const Hydraulics h = pac_upc();
  struct El {
    const char* name;
    int pool, gate;
    double b0, b1, tau_s;  // Eq. 10
  };
  const El els[] = {{"G11", 0, 0, 0.5, 0.0035, 24},
                    {"G12", 0, 1, -0.5, -0.0055, 4},
                    {"G22", 1, 1, 0.6, 0.012, 45},
                    {"G23", 1, 2, -0.4, -0.0016, 4},
                    {"G33", 2, 2, 0.0, 0.0012, 25}};
  const int n = 1500;
  // resp[sign][gate][pool]: level change per unit of opening change, sampled every second.
  std::vector<double> resp[2][3][3];
  for (int si = 0; si < 2; ++si)
    for (int g = 0; g < 3; ++g) {
      SaintVenant sv = make(h);
      std::string err;
      ASSERT_TRUE(sv.init_steady(h.operating.gate_opening_m.data(), nullptr, &err)) << err;
      const double du = si == 0 ? 0.01 : -0.01;
      double open[3] = {0.3, 0.3, 0.3};
      open[g] += du;
      double h0[3];
      for (int p = 0; p < 3; ++p) h0[p] = sv.level_m(p);
      for (int k = 0; k < n; ++k) {
        ASSERT_TRUE(sv.step(open, nullptr)) << sv.error();
        for (int p = 0; p < 3; ++p) resp[si][g][p].push_back((sv.level_m(p) - h0[p]) / du);
      }
    }
  std::printf(
      "element | b0 Eq.10 | jump +1cm / -1cm | ratio | tau Eq.10 | delay | diff | gain 300 s | gain 1500 s"
      " | T63 after front | slope after front (Eq.10 b1)\n");
  for (const El& e : els) {
    const ReadOff up = read_off(resp[0][e.gate][e.pool], 1.0, 150.0);
    const ReadOff dn = read_off(resp[1][e.gate][e.pool], 1.0, 150.0);
    const auto& v = resp[0][e.gate][e.pool];
    const std::size_t kf = static_cast<std::size_t>(up.front_end);
    // Time from the end of the front for the rest of the change to reach 63 % of its final value.
    const double fin = v.back();
    double t63 = 0.0;
    for (std::size_t k = kf; k < v.size(); ++k)
      if (std::fabs(v[k] - up.jump) >= 0.63 * std::fabs(fin - up.jump)) {
        t63 = static_cast<double>(k - kf);
        break;
      }
    // Slope over the 15 s after the front (before reflections return): the plant's counterpart of
    // the integrator gain b1 of Eq. 10.
    const double slope = (v[kf + 15] - v[kf]) / 15.0;
    std::printf(
        "%s | %+.2f | %+.3f / %+.3f | %.2f | %.0f s | %.1f s | %+.0f %% | %+.3f | %+.3f | %.0f s | %+.4f "
        "(%+.4f)\n",
        e.name, e.b0, up.jump, dn.jump, e.b0 != 0.0 ? up.jump / e.b0 : 0.0, e.tau_s, up.delay_s,
        100.0 * (up.delay_s / e.tau_s - 1.0), v[299], fin, t63, slope, e.b1);
    // +1 cm and -1 cm agree: the plant is close to linear at this amplitude.
    EXPECT_NEAR(up.jump, dn.jump, 0.05 * std::fabs(up.jump)) << e.name;
    if (e.gate == e.pool) {  // the delays of the travelling elements within 30 %
      EXPECT_NEAR(up.delay_s, e.tau_s, 0.30 * e.tau_s) << e.name;
    }
    if (e.b0 != 0.0) {  // immediate gains within a factor of two
      EXPECT_GT(up.jump / e.b0, 0.5) << e.name;
      EXPECT_LT(up.jump / e.b0, 2.0) << e.name;
    }
  }
}
