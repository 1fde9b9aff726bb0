// Identification from step tests: the parameters of Eq. 10 come back from noisy open-loop steps of the
// linear plant, the structure is chosen by fit quality, bad records are refused naming what is wrong,
// and the identified site file is one the loader and the designer take as it is.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "acequia/config/site.hpp"
#include "acequia/config/toml_util.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/control/design.hpp"
#include "acequia/control/identify.hpp"
#include "identify_fixture.hpp"
#include "test_util.hpp"

using namespace acequia;
namespace fs = std::filesystem;
using control::IdentifyError;
using control::TraceError;

namespace {
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
std::string tmpdir() {
  static const std::string d = [] {
    auto p = fs::temp_directory_path() / ("acequia_identify_" + std::to_string(::getpid()));
    fs::create_directories(p);
    return p.string();
  }();
  return d;
}

const control::PlantModel& site() {
  static const control::PlantModel m = config::load_site(test::site_path());
  return m;
}

// The PAC-UPC step test: +2 cm on each gate in turn, held 1200 s, then 1200 s back at the operating
// opening; 1 mm sensor noise, fixed seed.
constexpr double kDuration = 100.0 + 3 * 2400.0;
const control::StepRecord& pac_upc_record() {
  static const control::StepRecord r =
      test::generate_step_test(site(), test::steps_in_turn(3, 100.0, 1200.0, 1200.0, 0.02), kDuration, 0.001, 42);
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

std::string refusal(const control::PlantModel& m, const control::StepRecord& r, const control::IdentifyOptions& o = {}) {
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
  for (std::size_t k = 0; k < u.size(); ++k) u[k] = k < 20 ? 0.0 : (k % 37 == 0 ? ud(rng) : (k ? u[k - 1] : 0.0));
  for (const control::Element& e : {control::Element{0, 0.5, 0.0035, 0.0, 24.0}, control::Element{0, -0.4, -0.0016, 0.0, 3.3},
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
  std::printf("%-5s %9s %11s %7s | %10s %11s %10s %8s | %7s %7s %7s %6s\n", "elem", "b0", "b1", "tau", "b0 id", "b1 id",
              "a id", "tau id", "db0 %", "db1 %", "da %", "dtau");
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
      std::printf("G%d%d   %9.4g %11.5g %7.1f | %10.5g %11.6g %10.5g %8.3f | %7.2f %7.2f %7.2f %+6.2f\n", p + 1,
                  w.gate + 1, w.b0, w.b1, w.tau_s, g.b0, g.b1, g.a, g.tau_s, rel(g.b0, w.b0), rel(g.b1, w.b1),
                  rel(g.a, w.a), g.tau_s - w.tau_s);
      expect_close("b0", g.b0, w.b0, scale);
      expect_close("b1", g.b1, w.b1, scale);
      expect_close("a", g.a, w.a, 0.0);
      EXPECT_NEAR(g.tau_s, w.tau_s, 1.0) << "delay of G" << p + 1 << w.gate + 1;
    }
  }
  // The check is meant to be fast: a few seconds for the whole PAC-UPC fit in RelWithDebInfo.
  EXPECT_LT(t.seconds, 10.0);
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
  // As an integrator G33 leaves a residual many times the noise.
  EXPECT_GT(g33.rms_integrator_m, 3.0 * g33.rms_first_order_m);
}

// A self-regulating pool (a hydraulic pool behind a submerged gate): first order with a zero, chosen
// and recovered.
TEST(Identify, ChoosesFirstOrderForSelfRegulatingElement) {
  // Immediate gain 0.2, steady gain b1/a = 1, time constant 100 s.
  const control::Element truth{0, 0.2, 0.01, 0.01, 30.0};
  control::PlantModel m = test::single(truth);
  m.gates[0].opening_op_m = 0.3;
  m.gates[0].max_rate_m_s = 0.0015;
  m.pools[0].level_op_m = 0.8;
  const auto rec = test::generate_step_test(m, {test::GateStep{0, 100.0, 1300.0, 0.02}}, 2500.0, 0.001, 3);
  const auto id = control::identify(m, rec, {});
  const auto& ef = id.pools[0].elements[0];
  std::printf("%s", control::format_report(id, m).c_str());
  EXPECT_NE(ef.structure.find("first order"), std::string::npos) << ef.reason;
  expect_close("b0", ef.element.b0, truth.b0, 0.0);
  expect_close("b1", ef.element.b1, truth.b1, 0.0);
  expect_close("a", ef.element.a, truth.a, 0.0);
  EXPECT_NEAR(ef.element.tau_s, truth.tau_s, 1.0);
}

// Not run by default: the spread over seeds of what RecoversEq10FromNoisyStepTest checks for one seed
// (G3=<gate 3 step [m]>, NOISE=<m>, SEEDS=<n> in the environment).
TEST(Identify, DISABLED_Seeds) {
  const double g3 = std::getenv("G3") ? std::atof(std::getenv("G3")) : 0.05;
  const double noise = std::getenv("NOISE") ? std::atof(std::getenv("NOISE")) : 0.001;
  const int seeds = std::getenv("SEEDS") ? std::atoi(std::getenv("SEEDS")) : 8;
  std::vector<double> worst(20, 0.0);
  int fails = 0;
  for (int seed = 1; seed <= seeds; ++seed) {
    auto plan = test::steps_in_turn(3, 100.0, 1200.0, 1200.0, 0.02);
    plan[2].step_m = g3;
    const auto rec = test::generate_step_test(site(), plan, kDuration, noise, static_cast<std::uint64_t>(seed));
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
        ok = ok && std::abs(e0) <= 0.02 && std::abs(e1) <= 0.02 && std::abs(ea) <= 0.02 && std::abs(et) <= ttol;
        for (int q = 0; q < 4; ++q) {
          const double v = std::abs(q == 0 ? e0 : q == 1 ? e1 : q == 2 ? ea : et);
          worst[us(j + q)] = std::max(worst[us(j + q)], v);
        }
        std::printf(" G%d%d %+.2f%% %+.2f%% %+.2f%% %+.2fs(%.2g)", p + 1, w.gate + 1, 100 * e0, 100 * e1, 100 * ea, et,
                    ef.se_tau_s);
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
