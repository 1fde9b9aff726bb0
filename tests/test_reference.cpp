// The plant model and its discretisation against independent reference data (tests/data, see its README):
// open-loop unit steps on a 1 s grid, the sampled response to a test sequence at Ts = 10 s, and the
// exact sampled transfer functions. Tolerance 1e-9, as the reference asks.
#include <gtest/gtest.h>

#include <cmath>

#include "acequia/formats/site.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/offline/design.hpp"
#include "acequia/control/discretize.hpp"
#include "test_util.hpp"

using namespace acequia;

namespace {
struct Named {
  const char* name;
  int pool, element;
};
constexpr Named kElements[] = {{"G11", 0, 0}, {"G12", 0, 1}, {"G22", 1, 0}, {"G23", 1, 1}, {"G33", 2, 0}};

control::Element from_site(const Named& n) {
  static const control::PlantModel site = formats::load_site(test::site_path());
  return site.pools[static_cast<std::size_t>(n.pool)].elements[static_cast<std::size_t>(n.element)];
}
const std::string kRef = ACEQUIA_REFERENCE_DIR;
}  // namespace

class StepReference : public ::testing::TestWithParam<double> {};

// ChainSim at 1 s and at the simulator's default 0.1 s reproduce the unit steps of every element.
TEST_P(StepReference, UnitStepsMatchReference) {
  const double h = GetParam();
  const test::Csv ref = test::read_csv(kRef + "/open_loop_steps.csv");
  ASSERT_EQ(ref.rows.size(), 3601u);
  const long per = std::lround(1.0 / h);
  for (const Named& n : kElements) {
    const int col = ref.col(n.name);
    ASSERT_GE(col, 0) << n.name;
    control::ChainSim sim;
    std::string err;
    ASSERT_TRUE(sim.configure(test::single(from_site(n)), h, &err)) << err;
    const double u = 1.0;
    double max_err = 0.0;
    for (std::size_t k = 0; k < ref.rows.size(); ++k) {
      const double y = sim.level(0);
      max_err = std::max(max_err, std::abs(y - ref.rows[k][static_cast<std::size_t>(col)]));
      for (long i = 0; i < per; ++i) sim.step(&u, nullptr);
    }
    EXPECT_LT(max_err, 1e-9) << n.name << " at h = " << h;
  }
}
INSTANTIATE_TEST_SUITE_P(FineSteps, StepReference, ::testing::Values(1.0, 0.1));

// The sampled response at Ts = 10 s to the reference's piecewise-constant sequence, both through the
// ZOH element (ChainSim at 10 s) and through the controller's Ts state-space model.
TEST(ZohReference, SampledTestResponseMatches) {
  const test::Csv ref = test::read_csv(kRef + "/zoh_test_response.csv");
  const int cu = ref.col("u");
  ASSERT_GE(cu, 0);
  for (const Named& n : kElements) {
    const int col = ref.col(n.name);
    ASSERT_GE(col, 0);
    const control::PlantModel m = test::single(from_site(n));
    control::ChainSim sim;
    std::string err;
    ASSERT_TRUE(sim.configure(m, 10.0, &err)) << err;
    const control::TsModel tm = control::build_ts_model(m, 10.0);
    Eigen::VectorXd z = Eigen::VectorXd::Zero(tm.A.rows());
    double e_sim = 0.0, e_ss = 0.0;
    for (const auto& row : ref.rows) {
      const double want = row[static_cast<std::size_t>(col)];
      const double u = row[static_cast<std::size_t>(cu)];
      e_sim = std::max(e_sim, std::abs(sim.level(0) - want));
      e_ss = std::max(e_ss, std::abs((tm.C * z)(0) - want));
      sim.step(&u, nullptr);
      z = tm.A * z + tm.B * u;
    }
    EXPECT_LT(e_sim, 1e-9) << n.name << " (ZOH element)";
    EXPECT_LT(e_ss, 1e-9) << n.name << " (controller state-space model)";
  }
}

// Sampled transfer functions: the coefficients the reference prints (G33 to 12 digits).
TEST(ZohReference, TransferFunctionCoefficients) {
  struct Want {
    Named n;
    std::vector<double> num;
    double den1;
    double tol;
  };
  const std::vector<Want> want = {
      {kElements[0], {0, 0, 0, 0.521, -0.486}, -1.0, 1e-12},
      {kElements[1], {0, -0.533, 0.478}, -1.0, 1e-12},
      {kElements[2], {0, 0, 0, 0, 0, 0.66, -0.54}, -1.0, 1e-12},
      {kElements[3], {0, -0.4096, 0.3936}, -1.0, 1e-12},
      {kElements[4], {0, 0, 0, 0.005960177187, 0.005881235604}, -0.973685749353, 1e-12},
  };
  for (const auto& w : want) {
    const control::SampledTf tf = control::to_transfer_function(control::discretize(from_site(w.n), 10.0));
    ASSERT_EQ(tf.num_len, static_cast<int>(w.num.size())) << w.n.name;
    for (std::size_t i = 0; i < w.num.size(); ++i)
      EXPECT_NEAR(tf.num[i], w.num[i], w.tol) << w.n.name << " num[" << i << "]";
    EXPECT_NEAR(tf.den[1], w.den1, w.tol) << w.n.name;
  }
  // Gd2: the offtake element of pool 2, no delay.
  const control::PlantModel site = formats::load_site(test::site_path());
  const auto tf = control::to_transfer_function(control::discretize(site.pools[1].offtake, 10.0));
  ASSERT_EQ(tf.num_len, 2);
  EXPECT_NEAR(tf.num[0], 0.0, 1e-15);
  EXPECT_NEAR(tf.num[1], -0.016, 1e-15);
}

// Fractional delays are split as the reference says (24 = 2 Ts + 4, 45 = 4 Ts + 5, 25 = 2 Ts + 5).
TEST(Discretise, DelaySplit) {
  control::Element e;
  e.b1 = 1;
  e.tau_s = 45.0;
  auto z = control::discretize(e, 10.0);
  EXPECT_EQ(z.d, 4);
  EXPECT_TRUE(z.fractional);
  EXPECT_DOUBLE_EQ(z.gamma1, 5.0);
  EXPECT_DOUBLE_EQ(z.gamma2, 5.0);
  e.tau_s = 20.0;  // whole samples: no fractional part
  z = control::discretize(e, 10.0);
  EXPECT_EQ(z.d, 2);
  EXPECT_FALSE(z.fractional);
  EXPECT_DOUBLE_EQ(z.gamma1, 0.0);
  EXPECT_DOUBLE_EQ(z.gamma2, 10.0);
}
