// The simulated canal as a HAL: gate motors, sensor noise and quantisation, and faults injected by
// the simulated devices themselves; and the loop's basic guard against bad values.
#include <gtest/gtest.h>

#include <cmath>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "test_util.hpp"

using namespace acequia;
using sim_hal::EventKind;

namespace {
control::PlantModel site() {
  return formats::load_site(test::site_path());
}
void run_for(sim_hal::SimCanal& s, double seconds) {
  const long n = std::lround(seconds / s.step_s());
  for (long i = 0; i < n; ++i) s.advance();
}
}  // namespace

TEST(SimCanal, GateTravelsAtItsRateLimit) {
  auto s = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(s->configure(site(), {}, {}, &err)) << err;
  hal::OutputFrame out;
  out.gates[0] = {0.40, true};
  out.gates[1] = {0.30, true};
  out.gates[2] = {0.30, true};
  ASSERT_EQ(s->write_outputs(out), hal::Status::kOk);
  run_for(*s, 10.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.30 + 0.015, 1e-12);  // 1.5 cm in 10 s
  run_for(*s, 100.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.40, 1e-12);
  out.gates[0] = {0.90, true};  // beyond travel: stops at the limit
  ASSERT_EQ(s->write_outputs(out), hal::Status::kOk);
  run_for(*s, 1000.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.55, 1e-12);
}

TEST(SimCanal, NoiseAndQuantisation) {
  sim_hal::SimSettings st;
  st.noise_std_m = 0.001;
  st.quantum_m = 0.0005;
  auto s = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(s->configure(site(), st, {}, &err));
  hal::InputFrame in;
  double sum = 0, sum2 = 0;
  const int n = 4000;
  for (int i = 0; i < n; ++i) {
    ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
    const double v = in.levels[0].level_m;
    EXPECT_NEAR(std::remainder(v, 0.0005), 0.0, 1e-12);
    sum += v - 0.8;
    sum2 += (v - 0.8) * (v - 0.8);
  }
  EXPECT_NEAR(sum / n, 0.0, 1e-4);
  EXPECT_NEAR(std::sqrt(sum2 / n), std::sqrt(0.001 * 0.001 + 0.0005 * 0.0005 / 12), 1e-4);
}

TEST(SimCanal, SensorFaultsComeFromTheDevice) {
  std::vector<sim_hal::PlantEvent> ev = {
      {1.0, EventKind::kSensorNan, 0, 0.0},   {2.0, EventKind::kSensorOk, 0, 0.0},
      {3.0, EventKind::kSensorStale, 1, 0.0}, {5.0, EventKind::kSensorSpike, 2, 0.3},
      {6.0, EventKind::kOfftake, 0, 0.1},     {6.0, EventKind::kSensorStuck, 1, 0.0},
  };
  auto s = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(s->configure(site(), {}, ev, &err));
  hal::InputFrame in;
  run_for(*s, 1.5);
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_TRUE(std::isnan(in.levels[0].level_m));
  run_for(*s, 2.0);  // t = 3.5: NaN cleared, sensor 2 stale
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_FALSE(std::isnan(in.levels[0].level_m));
  const auto c = in.levels[1].counter;
  const auto st = in.levels[1].stamp_ns;
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_EQ(in.levels[1].counter, c);  // silent device: no new measurement
  EXPECT_EQ(in.levels[1].stamp_ns, st);
  run_for(*s, 2.0);  // t = 5.5: one spike on sensor 3
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_NEAR(in.levels[2].level_m, 0.8 + 0.3, 1e-9);
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_NEAR(in.levels[2].level_m, 0.8, 1e-9);
  run_for(*s, 100.0);  // offtake drains pool 1 at 1.6e-4 m/s
  EXPECT_NEAR(s->true_level_m(0), 0.8 - 1.6e-4 * (s->time_s() - 6.0), 1e-3 * 0.1);
}

TEST(SimCanal, StalledGateDoesNotMove) {
  auto s = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(s->configure(site(), {}, {{0.0, EventKind::kGateStall, 1, 0.0}}, &err));
  hal::OutputFrame out;
  for (int g = 0; g < 3; ++g) out.gates[static_cast<std::size_t>(g)] = {0.35, true};
  ASSERT_EQ(s->write_outputs(out), hal::Status::kOk);
  run_for(*s, 20.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.33, 1e-12);
  EXPECT_NEAR(s->gate_position_m(1), 0.30, 1e-12);
  hal::InputFrame in;
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_FALSE(in.gates[1].moving);
}

// Start-up is bumpless: the first commands are the measured openings, and with the canal at rest
// nothing moves.
TEST(Loop, StartMovesNoGate) {
  const auto st = site();
  auto gains = formats::load_gains(test::site_file("gains.toml"), st);
  auto s = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(s->configure(st, {}, {}, &err));
  auto lp = std::make_unique<loop::ControlLoop>();
  ASSERT_TRUE(lp->init(st, *gains, *s, control::Law::kGpcGpi, &err));
  ASSERT_TRUE(lp->start(&err));
  for (int i = 0; i < 300; ++i) {
    lp->tick();
    for (int g = 0; g < 3; ++g)
      EXPECT_NEAR(lp->snapshot().gates[static_cast<std::size_t>(g)].command_m, 0.30, 1e-12);
    for (int k = 0; k < 10; ++k) s->advance();
  }
}
