// Identification from step tests: the parameters of Eq. 10 come back from noisy open-loop steps of the
// linear plant, the structure is chosen by fit quality, bad records are refused naming what is wrong,
// and the identified site file is one the loader and the designer take as it is.
#include <gtest/gtest.h>
#include <unistd.h>
#include "acequia/control/index.hpp"
#include "acequia/formats/atomic_file.hpp"

#include <chrono>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/offline/design.hpp"
#include "acequia/offline/identify.hpp"
#include "identify_fixture.hpp"
#include "test_util.hpp"

using namespace acequia;
namespace fs = std::filesystem;
using control::IdentifyError;
using control::TraceError;

namespace {
std::string tmpdir() {
  static const std::string d = [] {
    auto p = fs::temp_directory_path() / ("acequia_identify_" + std::to_string(::getpid()));
    fs::create_directories(p);
    return p.string();
  }();
  return d;
}

const control::PlantModel& site() {
  static const control::PlantModel m = formats::load_site(test::site_path());
  return m;
}

// The PAC-UPC step test: each gate in turn stepped open loop, held 1200 s (every pool shows its slope),
// then 1200 s back at the operating opening; 1 mm sensor noise, fixed seed. Gates 1 and 2 by +2 cm;
// gate 3 by +5 cm, because pool 3 answers gate 3 with a steady gain of only 0.45 (9 mm for 2 cm): with
// 2 cm its pole's standard error is about 1.6 % and a 2 % check would be a coin toss (30 seeds: up to
// 3.3 % off); with 5 cm it is 0.6 % (30 seeds: at most 1.5 % off).
constexpr double kDuration = 100.0 + 3 * 2400.0;
std::vector<test::GateStep> pac_upc_plan() {
  auto plan = test::steps_in_turn(3, 100.0, 1200.0, 1200.0, 0.02);
  plan[2].step_m = 0.05;
  return plan;
}
const control::StepRecord& pac_upc_record() {
  static const control::StepRecord r = test::generate_step_test(site(), pac_upc_plan(), kDuration, 0.001, 42);
  return r;
}
struct Timed {
  control::Identification id;
  double seconds = 0.0;
};
const Timed& pac_upc_fit() {
  static const Timed t = [] {
    const auto c0 = std::chrono::steady_clock::now();
    Timed r{control::identify(site(), pac_upc_record(), control::IdentifyOptions{}), 0.0};
    r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - c0).count();
    return r;
  }();
  return t;
}

std::string refusal(const control::PlantModel& m, const control::StepRecord& r,
                    const control::IdentifyOptions& o = {}) {
  try {
    control::identify(m, r, o);
  } catch (const IdentifyError& e) {
    return e.what();
  }
  return "(not refused)";
}

// Within 2 % of the true value; a parameter that is zero in truth within 2 % of the element's
// largest gain (|b0| or the steady/ramp gain scale b1/a, b1 T_ref).
void expect_close(const char* what, double got, double want, double scale) {
  const double tol = want != 0.0 ? 0.02 * std::abs(want) : 0.02 * scale;
  EXPECT_NEAR(got, want, tol) << what;
}
}  // namespace

// The identification's simulation is ChainSim's: one element simulated both ways at the record's
// period, fractional delays and a pole included.
TEST(Identify, ZohSimulationIsChainSim) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> ud(-0.02, 0.02);
  std::vector<double> u(500);
  for (std::size_t k = 0; k < u.size(); ++k)
    u[k] = k < 20 ? 0.0 : (k % 37 == 0 ? ud(rng) : (k ? u[k - 1] : 0.0));
  for (const control::Element& e :
       {control::Element{0, 0.5, 0.0035, 0.0, 24.0}, control::Element{0, -0.4, -0.0016, 0.0, 3.3},
        control::Element{0, 0.0, 0.0012, 1.0 / 375.0, 25.7},
        control::Element{0, 0.6, 0.012, 1.0 / 60.0, 0.4}}) {
    control::ChainSim sim;
    std::string err;
    ASSERT_TRUE(sim.configure(test::single(e), 1.0, &err)) << err;
    const auto y = control::simulate_element(control::discretize(e, 1.0), u);
    double worst = 0.0;
    for (std::size_t k = 0; k < u.size(); ++k) {
      worst = std::max(worst, std::abs(y[k] - sim.level(0)));
      sim.step(&u[k], nullptr);
    }
    EXPECT_LT(worst, 1e-13) << "tau " << e.tau_s;
  }
}

// Every parameter of Eq. 10 within 2 % (delays within one sensor sample) from 1 mm noise.
TEST(Identify, RecoversEq10FromNoisyStepTest) {
  const Timed& t = pac_upc_fit();
  const auto& id = t.id;
  std::printf("%s", control::format_report(id, site()).c_str());
  std::printf("identification of 3 pools / %ld samples took %.2f s\n", id.n_samples, t.seconds);
  std::printf("%-5s %9s %11s %7s | %10s %11s %10s %8s | %7s %7s %7s %6s\n", "elem", "b0", "b1", "tau",
              "b0 id", "b1 id", "a id", "tau id", "db0 %", "db1 %", "da %", "dtau");
  ASSERT_EQ(id.pools.size(), 3u);
  for (int p = 0; p < 3; ++p) {
    const control::Pool& truth = site().pools[us(p)];
    const auto& pf = id.pools[us(p)];
    ASSERT_EQ(static_cast<int>(pf.elements.size()), truth.n_elements);
    EXPECT_NEAR(pf.rms_m, 0.001, 0.0001) << "residual RMS should be the sensor noise";
    for (int i = 0; i < truth.n_elements; ++i) {
      const control::Element& w = truth.elements[us(i)];
      const control::Element& g = pf.elements[us(i)].element;
      ASSERT_EQ(g.gate, w.gate);
      const double scale = w.a > 0.0 ? std::abs(w.b1 / w.a) : std::abs(w.b0);
      auto rel = [](double a, double b) { return b != 0.0 ? 100.0 * (a - b) / std::abs(b) : 0.0; };
      std::printf("G%d%d   %9.4g %11.5g %7.1f | %10.5g %11.6g %10.5g %8.3f | %7.2f %7.2f %7.2f %+6.2f\n",
                  p + 1, w.gate + 1, w.b0, w.b1, w.tau_s, g.b0, g.b1, g.a, g.tau_s, rel(g.b0, w.b0),
                  rel(g.b1, w.b1), rel(g.a, w.a), g.tau_s - w.tau_s);
      expect_close("b0", g.b0, w.b0, scale);
      expect_close("b1", g.b1, w.b1, scale);
      expect_close("a", g.a, w.a, 0.0);
      const auto& ef = pf.elements[us(i)];
      if (ef.has_b0) {
        // With a feed-through the samples fix the delay's whole-sample cell; its fraction is the
        // mid-cell convention, so "within one sample" means the right cell or its neighbour.
        EXPECT_TRUE(std::isnan(ef.se_tau_s));
        EXPECT_NEAR(g.tau_s, w.tau_s, 1.0) << "delay of G" << p + 1 << w.gate + 1;
      } else {
        // G33 (b0 = 0) starts with a slope of b1 du = 0.06 mm/s under 1 mm noise: its delay is known
        // to about 1.4 s only (30 seeds: up to 3.4 s off), and the report says so. Checked against the
        // reported standard error.
        EXPECT_GT(ef.se_tau_s, 0.3);
        EXPECT_LT(ef.se_tau_s, 3.0);
        EXPECT_NEAR(g.tau_s, w.tau_s, std::max(1.0, 3.0 * ef.se_tau_s))
            << "delay of G" << p + 1 << w.gate + 1;
      }
    }
  }
}

TEST(Identify, ChoosesIntegratorsForG11ToG23AndFirstOrderForG33) {
  const auto& id = pac_upc_fit().id;
  for (int p = 0; p < 2; ++p)
    for (const auto& ef : id.pools[us(p)].elements) {
      EXPECT_EQ(ef.element.a, 0.0) << ef.reason;
      EXPECT_NE(ef.structure.find("integrator"), std::string::npos) << ef.structure;
      EXPECT_NE(ef.reason.find("not clearly better"), std::string::npos) << ef.reason;
    }
  const auto& g33 = id.pools[2].elements[0];
  EXPECT_GT(g33.element.a, 0.0);
  EXPECT_NE(g33.structure.find("first order"), std::string::npos) << g33.structure;
  EXPECT_NE(g33.reason.find("clearly better"), std::string::npos) << g33.reason;
  // As an integrator G33 leaves a residual clearly above the noise; b0 = 0 is found too.
  EXPECT_GT(g33.rms_integrator_m, 1.2 * g33.rms_first_order_m);
  EXPECT_FALSE(g33.has_b0) << g33.reason;
  EXPECT_EQ(g33.element.b0, 0.0);
}

// A self-regulating pool (a hydraulic pool behind a submerged gate): first order with a zero, chosen
// and recovered.
TEST(Identify, ChoosesFirstOrderForSelfRegulatingElement) {
  // Immediate gain 0.5, steady gain b1/a = 1.5, time constant 100 s.
  const control::Element truth{0, 0.5, 0.015, 0.01, 30.0};
  control::PlantModel m = test::single(truth);
  m.gates[0].opening_op_m = 0.3;
  m.gates[0].max_rate_m_s = 0.0015;
  m.pools[0].level_op_m = 0.8;
  // Two cycles of +5 cm: with one 2 cm step the pole's standard error is 1.1 % under 1 mm noise, too
  // close to a 2 % check.
  const auto rec = test::generate_step_test(
      m, {test::GateStep{0, 100.0, 1300.0, 0.05}, test::GateStep{0, 2500.0, 3700.0, 0.05}}, 4900.0, 0.001, 3);
  const auto id = control::identify(m, rec, {});
  const auto& ef = id.pools[0].elements[0];
  std::printf("%s", control::format_report(id, m).c_str());
  EXPECT_NE(ef.structure.find("first order"), std::string::npos) << ef.reason;
  // A whole delay (30 s) sits on a cell boundary of the 1 s samples: which neighbouring cell the fit
  // takes is a coin toss, and b0 then shifts by up to |c| T (c = b1 - a b0), the part of b0 that ZOH
  // samples cannot tell from the delay's fraction (the report's standard error of b0 includes it).
  const double c = truth.b1 - truth.a * truth.b0;
  EXPECT_NEAR(ef.element.b0, truth.b0, 0.02 * truth.b0 + std::abs(c) * 1.0);
  expect_close("b1", ef.element.b1, truth.b1, 0.0);
  expect_close("a", ef.element.a, truth.a, 0.0);
  EXPECT_NEAR(ef.element.tau_s, truth.tau_s, 1.0);
}

// A level with two time scales for one gate (a fast first order with a jump, and a slow tail that
// comes later: a pool that answers its gate at once and again as the next pool refills). Listed once,
// the gate gets one pole and the tail stays in the residual; listed twice, the second element takes
// the tail and every parameter comes back.
control::PlantModel two_time_scales() {
  // Jumps by 0.3 after 10 s and rises to 0.5 in about 50 s, then falls back by 0.4 over about 500 s.
  control::PlantModel m = test::single(control::Element{0, 0.3, 0.01, 0.02, 10.0});
  m.pools[0].n_elements = 2;
  m.pools[0].elements[1] = control::Element{0, 0.0, -0.0008, 0.002, 60.0};
  m.gates[0].opening_op_m = 0.3;
  m.gates[0].max_rate_m_s = 0.01;  // a 5 cm move in 5 s: the fast answer is not hidden in the ramp
  m.pools[0].level_op_m = 0.8;
  return m;
}
control::StepRecord two_time_scales_record() {
  return test::generate_step_test(
      two_time_scales(), {test::GateStep{0, 100.0, 3100.0, 0.05}, test::GateStep{0, 6100.0, 9100.0, -0.05}},
      12100.0, 0.001, 8);
}

TEST(Identify, FitsASecondTimeScaleForAGateListedTwice) {
  const control::PlantModel m = two_time_scales();
  const auto rec = two_time_scales_record();
  control::IdentifyOptions once;
  once.pool_gates = {{0}};
  const auto id1 = control::identify(m, rec, once);
  control::IdentifyOptions twice;
  twice.pool_gates = {{0, 0}};
  const auto id2 = control::identify(m, rec, twice);
  std::printf("%s", control::format_report(id2, m).c_str());
  ASSERT_EQ(id2.pools[0].elements.size(), 2U);
  // One pole leaves the tail in the residual, above the 1 mm noise; two reach the noise.
  EXPECT_GT(id1.pools[0].rms_m, 1.15e-3) << "one pole per gate fits this record: the test proves nothing";
  EXPECT_LT(id2.pools[0].rms_m, 1.02e-3);
  const auto& slow = id2.pools[0].elements[1].element;
  EXPECT_EQ(slow.gate, 0);
  EXPECT_EQ(slow.b0, 0.0);  // the feed-through is the first element's
  EXPECT_NE(id2.pools[0].elements[1].reason.find("second time scale of gate 1"), std::string::npos)
      << id2.pools[0].elements[1].reason;
  // Which element takes which pole is not determined by the record (a jump, a fast rise and a slow fall
  // sum the same way from either split, within the noise): the answer that counts is the sum's. The
  // identified pool's response to a 5 cm step follows the truth's within 0.5 mm at every second over an
  // hour from 20 s on (the response peaks at 22 mm; in the first seconds the jump's whole-sample cell is
  // all the samples fix); one pole misses it by several.
  auto step_response = [](const control::Pool& pl) {
    std::vector<double> y(3600, 0.0), u(3600, 0.05);
    for (int i = 0; i < pl.n_elements; ++i) {
      const auto yi = control::simulate_element(control::discretize(pl.elements[us(i)], 1.0), u);
      for (std::size_t k = 0; k < y.size(); ++k) y[k] += yi[k];
    }
    return y;
  };
  const auto truth = step_response(m.pools[0]);
  const auto two = step_response(id2.model.pools[0]);
  const auto one = step_response(id1.model.pools[0]);
  double err2 = 0.0, err1 = 0.0;
  for (std::size_t k = 20; k < truth.size(); ++k) {
    err2 = std::max(err2, std::abs(two[k] - truth[k]));
    err1 = std::max(err1, std::abs(one[k] - truth[k]));
  }
  std::printf("largest step-response error: two poles %.3f mm, one pole %.3f mm\n", 1e3 * err2, 1e3 * err1);

  EXPECT_LT(err2, 0.5e-3);
  EXPECT_GT(err1, 3.0e-3);
  // The site file names the second element G11' and the loader takes it back.
  const std::string text = control::site_toml(id2.model, "two time scales", "test");
  EXPECT_NE(text.find("# G11' = "), std::string::npos) << text;
  const std::string path = tmpdir() + "/two.toml";
  formats::write_file_atomic_or_throw(path, text);
  const control::PlantModel back = formats::load_site(path);
  ASSERT_EQ(back.pools[0].n_elements, 2);
  EXPECT_EQ(back.pools[0].elements[1].a, slow.a);
  // ... and the designer's Ts model keeps the two poles as two states of the level.
  const control::TsModel tm = control::build_ts_model(back, 10.0);
  EXPECT_EQ(tm.n_groups, 2);
}

// Where one pole per gate is the truth, a second one is refused: it does not pay for its parameters.
TEST(Identify, RefusesASecondTimeScaleTheRecordDoesNotNeed) {
  control::PlantModel m = two_time_scales();
  m.pools[0].n_elements = 1;
  const auto rec = test::generate_step_test(
      m, {test::GateStep{0, 100.0, 3100.0, 0.05}, test::GateStep{0, 6100.0, 9100.0, -0.05}}, 12100.0, 0.001,
      8);
  control::IdentifyOptions twice;
  twice.pool_gates = {{0, 0}};
  const std::string msg = refusal(m, rec, twice);
  EXPECT_NE(msg.find("pool 1: a second element of gate 1 does not improve the fit clearly"),
            std::string::npos)
      << msg;
  EXPECT_NE(msg.find("list the gate once"), std::string::npos) << msg;
  control::IdentifyOptions thrice;
  thrice.pool_gates = {{0, 0, 0}};
  const std::string msg3 = refusal(m, rec, thrice);
  EXPECT_NE(msg3.find("pool 1: gate 1 listed three times"), std::string::npos) << msg3;
}

// ---- refusals: each names what is wrong ----

TEST(Identify, RefusesAGateThatNeverMoves) {
  auto plan = pac_upc_plan();
  plan.erase(plan.begin() + 1);  // gate 2 stays at its operating opening
  const std::string msg = refusal(site(), test::generate_step_test(site(), plan, kDuration, 0.001, 5));
  EXPECT_NE(msg.find("gate 2 ('gate-2', column u2_pos_m) moves at most 0 m"), std::string::npos) << msg;
  EXPECT_NE(msg.find("does not excite G12, G22"), std::string::npos) << msg;
  EXPECT_EQ(msg.find("gate 1"), std::string::npos) << msg;
}

TEST(Identify, RefusesAMoveBelowTheThreshold) {
  auto plan = pac_upc_plan();
  plan[2].step_m = 0.001;
  const std::string msg = refusal(site(), test::generate_step_test(site(), plan, kDuration, 0.001, 5));
  EXPECT_NE(msg.find("gate 3 ('gate-3', column u3_pos_m) moves at most 0.001 m"), std::string::npos) << msg;
  EXPECT_NE(msg.find("does not excite G23, G33"), std::string::npos) << msg;
}

TEST(Identify, RefusesAMoveLostInTheOpeningsNoise) {
  auto plan = pac_upc_plan();
  plan[0].step_m = 0.004;
  auto rec = test::generate_step_test(site(), plan, kDuration, 0.001, 5);
  std::mt19937_64 rng(11);
  std::normal_distribution<double> nd(0.0, 0.001);
  for (double& u : rec.opening_m[0]) u += nd(rng);  // a position sensor with 1 mm noise
  const std::string msg = refusal(site(), rec);
  EXPECT_NE(msg.find("gate 1"), std::string::npos) << msg;
  EXPECT_NE(msg.find("10x its sample noise"), std::string::npos) << msg;
}

// Told that gate 2 acts on pool 3 too (it does not): the element's fitted response stays in the noise.
TEST(Identify, RefusesAnElementTheRecordDoesNotShow) {
  control::IdentifyOptions o;
  o.pool_gates = {{0, 1}, {1, 2}, {1, 2}};
  const std::string msg = refusal(site(), pac_upc_record(), o);
  EXPECT_NE(msg.find("G32 (gate 2 on pool 3): its response peaks at"), std::string::npos) << msg;
  EXPECT_NE(msg.find("does not excite it enough to identify it"), std::string::npos) << msg;
  EXPECT_EQ(msg.find("G33"), std::string::npos) << msg;
}

TEST(Identify, RefusesATooShortRecord) {
  control::IdentifyOptions o;
  o.window_t1_s = 400.0;
  const std::string msg = refusal(site(), pac_upc_record(), o);
  EXPECT_NE(msg.find("the record is too short: the window 0 .. 400 s is 400 s (401 samples)"),
            std::string::npos)
      << msg;
}

// Cut 800 s after gate 3 moved: long enough for G23 (tau + 3 |b0/b1| = 754 s), not for G33
// (tau + 3 x 375 s).
TEST(Identify, RefusesARecordTooShortForASlowElement) {
  control::IdentifyOptions o;
  o.window_t1_s = 4900.0 + 800.0;
  const std::string msg = refusal(site(), pac_upc_record(), o);
  EXPECT_NE(msg.find("too short for G33 (gate 3 on pool 3)"), std::string::npos) << msg;
  EXPECT_EQ(msg.find("G23"), std::string::npos) << msg;
}

TEST(Identify, RefusesNaNRowsNamingLineAndColumn) {
  auto rec = pac_upc_record();
  rec.level_m[1][1000] = std::numeric_limits<double>::quiet_NaN();
  rec.controller = "hold";
  std::istringstream csv(test::trace_csv({rec}, 3));
  const auto parsed = control::parse_trace_csv(csv, "trace.csv", site(), "");
  const std::string msg = refusal(site(), parsed);
  EXPECT_NE(msg.find("trace.csv (controller 'hold'): cannot identify"), std::string::npos) << msg;
  EXPECT_NE(msg.find("line 1002 (t_s = 1000): h2_m is NaN or missing"), std::string::npos) << msg;
  // Outside the window it does not matter.
  control::IdentifyOptions o;
  o.window_t0_s = 1100.0;
  EXPECT_NE(refusal(site(), parsed, o).find("(not refused)"), std::string::npos);
}

TEST(Identify, RefusesTimeThatDoesNotIncrease) {
  auto rec = pac_upc_record();
  rec.t_s[500] = rec.t_s[499];
  const std::string msg = refusal(site(), rec);
  EXPECT_NE(msg.find("time does not increase at line 502: t_s = 499 after 499 on line 501"),
            std::string::npos)
      << msg;
}

TEST(Identify, RefusesNonUniformTime) {
  auto rec = pac_upc_record();
  auto drop = [](std::vector<double>& v) { v.erase(v.begin() + 500); };
  drop(rec.t_s);
  for (auto& v : rec.level_m) drop(v);
  for (auto& v : rec.opening_m) drop(v);
  const std::string msg = refusal(site(), rec);
  EXPECT_NE(msg.find("non-uniform time at line 502: step 2 s from t_s = 499 to 501"), std::string::npos)
      << msg;
}

TEST(Identify, RefusesATraceThatDoesNotMatchTheSite) {
  const std::string text = test::trace_csv({pac_upc_record()}, 3);
  auto parse_error = [&](const std::string& t, const control::PlantModel& m) {
    std::istringstream in(t);
    try {
      control::parse_trace_csv(in, "trace.csv", m, "");
    } catch (const TraceError& e) {
      return std::string(e.what());
    }
    return std::string("(accepted)");
  };
  // A pool of the site without its level column.
  std::string missing = text;
  missing.replace(missing.find("h3_m"), 4, "x3_m");
  std::string msg = parse_error(missing, site());
  EXPECT_NE(msg.find("does not match the site 'pac-upc'"), std::string::npos) << msg;
  EXPECT_NE(msg.find("no column h3_m (the level of pool 3 'pool-3')"), std::string::npos) << msg;
  // A pool the site does not have (the trace is of a three-pool canal, the site has two).
  control::PlantModel two = site();
  two.n_pools = 2;
  msg = parse_error(text, two);
  EXPECT_NE(msg.find("column h3_m is the level of pool 3, but the site 'pac-upc' has 2 pools"),
            std::string::npos)
      << msg;
  // Not acequia-sim's format at all.
  msg = parse_error("time,level\n0,1\n", site());
  EXPECT_NE(msg.find("the header must start with 'controller,t_s'"), std::string::npos) << msg;
  // A cell that is not a number names line and column.
  std::string bad = text;
  const auto at = bad.find('\n', bad.find('\n') + 1) + 1;  // third line: controller,t_s,h1_m,...
  const auto h1 = bad.find(',', bad.find(',', at) + 1) + 1;
  bad.insert(h1, "x");
  msg = parse_error(bad, site());
  EXPECT_NE(msg.find("trace.csv line 3, column h1_m: "), std::string::npos) << msg;
}

TEST(Identify, TakesTheNamedControllersRows) {
  auto a = pac_upc_record();
  auto b = pac_upc_record();
  a.controller = "gpc+gpi";
  b.controller = "hold";
  b.t_s.resize(700);
  for (auto& v : b.level_m) v.resize(700);
  for (auto& v : b.opening_m) v.resize(700);
  const std::string text = test::trace_csv({a, b}, 3);
  std::istringstream in1(text), in2(text), in3(text);
  const auto first = control::parse_trace_csv(in1, "t.csv", site(), "");
  EXPECT_EQ(first.controller, "gpc+gpi");
  EXPECT_EQ(first.t_s.size(), a.t_s.size());
  const auto hold = control::parse_trace_csv(in2, "t.csv", site(), "hold");
  EXPECT_EQ(hold.t_s.size(), 700u);
  EXPECT_EQ(hold.line.front(), static_cast<long>(a.t_s.size()) + 2);
  try {
    control::parse_trace_csv(in3, "t.csv", site(), "pi");
    ADD_FAILURE() << "accepted an unknown controller";
  } catch (const TraceError& e) {
    EXPECT_NE(std::string(e.what()).find("no rows for controller 'pi' (the trace has: gpc+gpi, hold)"),
              std::string::npos)
        << e.what();
  }
}

// ---- the output: a site file the loader and the designer take as it is ----

TEST(Identify, WritesASiteFileTheLoaderAndTheDesignerTake) {
  const auto& id = pac_upc_fit().id;
  const std::string path = tmpdir() + "/model.toml";
  formats::write_file_atomic_or_throw(path, control::site_toml(id.model, "identified", "provenance line 1\nline 2"));
  for (const auto& f : fs::directory_iterator(tmpdir()))
    EXPECT_EQ(f.path().filename().string().find(".tmp"), std::string::npos) << "temporary file left behind";
  const control::PlantModel m = formats::load_site(path);
  ASSERT_EQ(m.n_pools, site().n_pools);
  ASSERT_EQ(m.n_gates, site().n_gates);
  EXPECT_EQ(m.site_name, site().site_name);
  for (int g = 0; g < m.n_gates; ++g) {
    EXPECT_EQ(m.gates[us(g)].name, site().gates[us(g)].name);
    EXPECT_EQ(m.gates[us(g)].opening_op_m, site().gates[us(g)].opening_op_m);
    EXPECT_EQ(m.gates[us(g)].max_rate_m_s, site().gates[us(g)].max_rate_m_s);
  }
  for (int p = 0; p < m.n_pools; ++p) {
    const auto& got = m.pools[us(p)];
    const auto& want = id.model.pools[us(p)];
    EXPECT_EQ(got.name, site().pools[us(p)].name);
    EXPECT_EQ(got.level_op_m, site().pools[us(p)].level_op_m);
    // The sensor declarations too (the supervision's allowances follow them): 1 mm and 1 mm here.
    EXPECT_EQ(got.sensor_noise_std_m, site().pools[us(p)].sensor_noise_std_m);
    EXPECT_EQ(got.sensor_quantum_m, site().pools[us(p)].sensor_quantum_m);
    EXPECT_GT(got.sensor_noise_std_m, 0.0);
    EXPECT_EQ(got.sensor_min_m, site().pools[us(p)].sensor_min_m);
    EXPECT_EQ(got.sensor_max_m, site().pools[us(p)].sensor_max_m);
    EXPECT_EQ(got.has_offtake, site().pools[us(p)].has_offtake);
    EXPECT_EQ(got.offtake.b1, site().pools[us(p)].offtake.b1);
    EXPECT_EQ(got.offtake.a, site().pools[us(p)].offtake.a);
    ASSERT_EQ(got.n_elements, want.n_elements);
    for (int i = 0; i < got.n_elements; ++i) {
      // Full precision: the values round-trip exactly.
      EXPECT_EQ(got.elements[us(i)].gate, want.elements[us(i)].gate);
      EXPECT_EQ(got.elements[us(i)].b0, want.elements[us(i)].b0);
      EXPECT_EQ(got.elements[us(i)].b1, want.elements[us(i)].b1);
      EXPECT_EQ(got.elements[us(i)].a, want.elements[us(i)].a);
      EXPECT_EQ(got.elements[us(i)].tau_s, want.elements[us(i)].tau_s);
    }
  }
  // The designer's settings and its Ts-rate model take it (the full design, 15 s, runs in the CLI test
  // cli_identify_design).
  EXPECT_NO_THROW(formats::load_design_settings(test::site_file("controller.toml"), m));
  const control::TsModel tm = control::build_ts_model(m, 10.0);
  EXPECT_EQ(tm.n_elements, 5);
  control::ChainSim sim;
  std::string err;
  EXPECT_TRUE(sim.configure(m, 0.1, &err)) << err;
}

// Not run by default: the spread over seeds of what RecoversEq10FromNoisyStepTest checks for one seed
// (G3=<gate 3 step [m]>, NOISE=<m>, SEEDS=<n> in the environment).
TEST(Identify, DISABLED_Seeds) {
  auto env = [](const char* name, double def) {
    const char* v = std::getenv(name);
    return v != nullptr ? std::strtod(v, nullptr) : def;
  };
  const double g3 = env("G3", 0.05);
  const double noise = env("NOISE", 0.001);
  const int seeds = static_cast<int>(env("SEEDS", 8.0));
  std::vector<double> worst(20, 0.0);
  int fails = 0;
  for (int seed = 1; seed <= seeds; ++seed) {
    auto plan = pac_upc_plan();
    plan[2].step_m = g3;
    const auto rec =
        test::generate_step_test(site(), plan, kDuration, noise, static_cast<std::uint64_t>(seed));
    const auto id = control::identify(site(), rec, {});
    bool ok = true;
    std::printf("seed %d (%.2f s):", seed, id.seconds);
    int j = 0;
    for (int p = 0; p < 3; ++p)
      for (int i = 0; i < site().pools[us(p)].n_elements; ++i, j += 4) {
        const auto& w = site().pools[us(p)].elements[us(i)];
        const auto& ef = id.pools[us(p)].elements[us(i)];
        const auto& g = ef.element;
        const double scale = w.a > 0.0 ? std::abs(w.b1 / w.a) : std::abs(w.b0);
        const double e0 = w.b0 != 0.0 ? (g.b0 - w.b0) / std::abs(w.b0) : g.b0 / scale;
        const double e1 = (g.b1 - w.b1) / std::abs(w.b1);
        const double ea = w.a != 0.0 ? (g.a - w.a) / w.a : g.a;
        const double et = g.tau_s - w.tau_s;
        const double ttol = std::isnan(ef.se_tau_s) ? 1.0 : std::max(1.0, 3.0 * ef.se_tau_s);
        ok = ok && std::abs(e0) <= 0.02 && std::abs(e1) <= 0.02 && std::abs(ea) <= 0.02 &&
             std::abs(et) <= ttol;
        for (int q = 0; q < 4; ++q) {
          const double v = std::abs(q == 0 ? e0 : q == 1 ? e1 : q == 2 ? ea : et);
          worst[us(j + q)] = std::max(worst[us(j + q)], v);
        }
        std::printf(" G%d%d %+.2f%% %+.2f%% %+.2f%% %+.2fs(%.2g)", p + 1, w.gate + 1, 100 * e0, 100 * e1,
                    100 * ea, et, ef.se_tau_s);
      }
    fails += ok ? 0 : 1;
    std::printf("%s\n", ok ? "" : "  FAIL");
  }
  std::printf("worst |error| over %d seeds (b0 %%, b1 %%, a %%, tau s):\n", seeds);
  for (int e = 0; e < 5; ++e)
    std::printf("  element %d: %.2f %.2f %.2f %.2f\n", e, 100 * worst[us(4 * e)], 100 * worst[us(4 * e + 1)],
                100 * worst[us(4 * e + 2)], worst[us(4 * e + 3)]);
  std::printf("%d of %d seeds fail the checks\n", fails, seeds);
}
