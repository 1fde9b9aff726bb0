// The plants behind the simulated HAL (sim_hal/plant.hpp): the registry, the linear plant bit for bit
// against the simulated HAL as it was before plants existed, both plants behind the same motors,
// sensors and device faults, the Saint-Venant plant's multi-rate stepping, offtake mapping, operating
// flows and refusals, the scenario events for open-loop step tests, and closed-loop runs on the
// hydraulic plant (grid convergence of S1, id_steps on both plants). Virtual time throughout.
#include <gtest/gtest.h>
#include "acequia/control/index.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <new>
#include <random>
#include <string>
#include <vector>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/sim/runner.hpp"
#include "acequia/formats/scenario.hpp"
#include "acequia/formats/hydraulics_file.hpp"
#include "acequia/sim_hal/plant.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "acequia/formats/sim_setup.hpp"
#include "gvf_profile.hpp"
#include "test_util.hpp"

// Allocation counter (this binary only) for the real-time check of the hydraulic canal.
namespace {
std::atomic<bool> g_counting{false};
std::atomic<long> g_allocs{0};
}  // namespace
void* operator new(std::size_t n) {
  if (g_counting.load(std::memory_order_relaxed)) g_allocs.fetch_add(1, std::memory_order_relaxed);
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

using namespace acequia;
using sim_hal::EventKind;
using sim_hal::PlantKind;

namespace {
using acequia::us;
const std::string kSite = ACEQUIA_SITE_DIR;

const control::PlantModel& site() {
  static const control::PlantModel s = formats::load_site(test::site_path());
  return s;
}
const control::Gains& gains() {
  static const std::unique_ptr<control::Gains> g = formats::load_gains(test::site_file("gains.toml"), site());
  return *g;
}
sim_hal::Hydraulics hydraulics() {
  return formats::load_hydraulics(kSite + "/hydraulics.toml");
}
std::string slurp(const std::string& p) {
  return formats::read_file(p);
}
std::string write_tmp(const std::string& name, const std::string& text) {
  std::string p = ::testing::TempDir() + "plant_" + name;
  std::ofstream(p) << text;
  return p;
}
std::string replace_all(std::string s, const std::string& from, const std::string& to) {
  for (std::size_t i = s.find(from); i != std::string::npos; i = s.find(from, i + to.size()))
    s.replace(i, from.size(), to);
  return s;
}

std::unique_ptr<sim_hal::SimCanal> canal(PlantKind kind, const sim_hal::SimSettings& st = {},
                                         const std::vector<sim_hal::PlantEvent>& ev = {},
                                         const sim_hal::Hydraulics* h = nullptr, double flow_scale = 1.0) {
  sim_hal::PlantSettings ps;
  ps.fine_step_s = st.fine_step_s;
  ps.flow_scale = flow_scale;
  const sim_hal::Hydraulics hyd = h != nullptr ? *h : hydraulics();
  std::string err;
  auto plant = sim_hal::make_plant(kind, site(), &hyd, ps, &err);
  EXPECT_TRUE(plant) << err;
  if (!plant) return nullptr;
  auto c = std::make_unique<sim_hal::SimCanal>();
  EXPECT_TRUE(c->configure(site(), std::move(plant), st, ev, &err)) << err;
  return c;
}
const sim_hal::SaintVenantPlant& sv_of(const sim_hal::SimCanal& c) {
  return dynamic_cast<const sim_hal::SaintVenantPlant&>(c.plant());
}
void run_for(sim_hal::SimCanal& s, double seconds) {
  const long n = std::lround(seconds / s.step_s());
  for (long i = 0; i < n; ++i) s.advance();
}
void command_all(sim_hal::SimCanal& s, const std::vector<double>& target) {
  hal::OutputFrame out;
  for (std::size_t g = 0; g < target.size(); ++g) out.gates[g] = {target[g], true};
  ASSERT_EQ(s.write_outputs(out), hal::Status::kOk);
}
// Stored volume of one pool from the solver's node depths (trapezoidal rule, as the solver's own).
double pool_volume_m3(const sim_hal::SaintVenantPlant& p, int pool) {
  const sim_hal::SaintVenant& sv = p.solver();
  const sim_hal::PoolSpec& ps = p.hydraulics().pools[us(pool)];
  const auto area = [&](double h) { return (ps.bottom_width_m + ps.side_slope * h) * h; };
  double v = 0.0;
  for (int j = 0; j + 1 < sv.n_nodes(pool); ++j)
    v += 0.5 * (sv.node_x_m(pool, j + 1) - sv.node_x_m(pool, j)) *
         (area(sv.node_depth_m(pool, j)) + area(sv.node_depth_m(pool, j + 1)));
  return v;
}

// ---------------------------------------------------------------------------------------------
// The simulated HAL exactly as it was before plants existed (sim_hal/src/sim_canal.cpp at d589e06..
// 8ae9f36): ChainSim at the fine step inside the HAL. The reference for bit-identity.
class LegacyCanal final : public hal::Hal {
 public:
  bool configure(const control::PlantModel& plant, const sim_hal::SimSettings& s,
                 const std::vector<sim_hal::PlantEvent>& events, std::string* err) {
    plant_ = plant;
    s_ = s;
    h_ = s.fine_step_s;
    h_ns_ = std::llround(h_ * 1e9);
    if (!sim_.configure(plant, h_, err)) return false;
    ev_ = events;
    std::stable_sort(ev_.begin(), ev_.end(), [](const auto& a, const auto& b) { return a.t_s < b.t_s; });
    for (int g = 0; g < plant.n_gates; ++g) pos_[us(g)] = target_[us(g)] = plant.gates[us(g)].opening_op_m;
    rng_.seed(s.seed);
    return true;
  }
  void advance() noexcept {
    const double t = static_cast<double>(k_) * h_;
    while (next_ < ev_.size() && ev_[next_].t_s <= t + 1e-9) {
      const auto& e = ev_[next_++];
      if (e.kind == EventKind::kOfftake) q_[us(e.index)] = e.value;
      if (e.kind == EventKind::kGateStall) stalled_[us(e.index)] = true;
      if (e.kind == EventKind::kGateOk) stalled_[us(e.index)] = false;
    }
    std::array<double, hal::kMaxGates> u{};
    for (int g = 0; g < plant_.n_gates; ++g) {
      const std::size_t i = us(g);
      const control::Gate& gt = plant_.gates[i];
      u[i] = pos_[i] - gt.opening_op_m;
      if (enabled_[i] && !stalled_[i]) {
        const double step = gt.max_rate_m_s * h_;
        pos_[i] += std::clamp(target_[i] - pos_[i], -step, step);
      }
      pos_[i] = std::clamp(pos_[i], gt.min_opening_m, gt.max_opening_m);
    }
    sim_.step(u.data(), q_.data());
    ++k_;
  }
  double true_level_m(int p) const noexcept { return plant_.pools[us(p)].level_op_m + sim_.level(p); }
  double gate_position_m(int g) const noexcept { return pos_[us(g)]; }
  std::int64_t time_ns() const noexcept { return k_ * h_ns_; }
  int n_pools() const noexcept override { return plant_.n_pools; }
  int n_gates() const noexcept override { return plant_.n_gates; }
  hal::Status read_inputs(hal::InputFrame& in) noexcept override {
    in.stamp_ns = time_ns();
    for (int p = 0; p < plant_.n_pools; ++p) {
      double v = true_level_m(p);
      if (s_.noise_std_m > 0.0) v += s_.noise_std_m * noise_(rng_);
      if (s_.quantum_m > 0.0) v = s_.quantum_m * std::round(v / s_.quantum_m);
      in.levels[us(p)].level_m = v;
      in.levels[us(p)].counter = ++counter_[us(p)];
      in.levels[us(p)].stamp_ns = in.stamp_ns;
      in.levels[us(p)].quality = hal::Quality::kGood;
    }
    for (int g = 0; g < plant_.n_gates; ++g) {
      const std::size_t i = us(g);
      in.gates[i].opening_m = pos_[i];
      in.gates[i].stamp_ns = in.stamp_ns;
      in.gates[i].moving = enabled_[i] && !stalled_[i] && std::abs(target_[i] - pos_[i]) > 1e-9;
      in.gates[i].fault = false;
      in.gates[i].local = false;
      in.gates[i].quality = hal::Quality::kGood;
    }
    return hal::Status::kOk;
  }
  hal::Status write_outputs(const hal::OutputFrame& out) noexcept override {
    for (int g = 0; g < plant_.n_gates; ++g) {
      const std::size_t i = us(g);
      enabled_[i] = out.gates[i].enable;
      if (enabled_[i]) target_[i] = out.gates[i].target_m;
    }
    return hal::Status::kOk;
  }
  void enter_safe_state() noexcept override { enabled_.fill(false); }
  hal::Health health() const noexcept override { return {}; }

 private:
  control::PlantModel plant_;
  control::ChainSim sim_;
  sim_hal::SimSettings s_;
  double h_ = 0.1;
  std::int64_t h_ns_ = 0, k_ = 0;
  std::vector<sim_hal::PlantEvent> ev_;
  std::size_t next_ = 0;
  std::array<double, hal::kMaxGates> pos_{}, target_{};
  std::array<bool, hal::kMaxGates> enabled_{}, stalled_{};
  std::array<double, hal::kMaxPools> q_{};
  std::array<std::uint32_t, hal::kMaxPools> counter_{};
  std::mt19937_64 rng_;
  std::normal_distribution<double> noise_{0.0, 1.0};
};
}  // namespace

// ---------------------------------------------------------------------------------------------
// The registry

TEST(PlantRegistry, NamesKindsAndRefusals) {
  PlantKind k = PlantKind::kSaintVenant;
  ASSERT_TRUE(sim_hal::parse_plant_kind("linear", &k));
  EXPECT_EQ(k, PlantKind::kLinear);
  ASSERT_TRUE(sim_hal::parse_plant_kind("saint-venant", &k));
  EXPECT_EQ(k, PlantKind::kSaintVenant);
  EXPECT_FALSE(sim_hal::parse_plant_kind("saint_venant", &k));
  EXPECT_EQ(sim_hal::plant_kind_names(), "linear, saint-venant");
  EXPECT_STREQ(sim_hal::plant_kind_name(PlantKind::kLinear), "linear");
  EXPECT_FALSE(sim_hal::plant_needs_hydraulics(PlantKind::kLinear));
  EXPECT_TRUE(sim_hal::plant_needs_hydraulics(PlantKind::kSaintVenant));

  const sim_hal::Hydraulics h = hydraulics();
  std::string err;
  sim_hal::PlantSettings ps;
  auto lin = sim_hal::make_plant(PlantKind::kLinear, site(), nullptr, ps, &err);
  ASSERT_TRUE(lin) << err;
  EXPECT_EQ(lin->kind(), PlantKind::kLinear);
  EXPECT_DOUBLE_EQ(lin->step_s(), 0.1);
  auto sv = sim_hal::make_plant(PlantKind::kSaintVenant, site(), &h, ps, &err);
  ASSERT_TRUE(sv) << err;
  EXPECT_EQ(sv->kind(), PlantKind::kSaintVenant);
  EXPECT_DOUBLE_EQ(sv->step_s(), 1.0);
  EXPECT_EQ(sv->error(), nullptr);
  for (int p = 0; p < 3; ++p) EXPECT_NEAR(sv->level_m(p), 0.80, 1e-9);  // at the setpoints

  const auto refused = [&](PlantKind kind, const sim_hal::Hydraulics* hy, sim_hal::PlantSettings s,
                           const control::PlantModel& st = site()) {
    std::string e;
    EXPECT_FALSE(sim_hal::make_plant(kind, st, hy, s, &e));
    return e;
  };
  sim_hal::PlantSettings fs = ps;
  fs.flow_scale = 0.7;
  EXPECT_NE(refused(PlantKind::kLinear, nullptr, fs).find("the linear plant has one operating point"),
            std::string::npos);
  EXPECT_NE(refused(PlantKind::kSaintVenant, nullptr, ps).find("needs a hydraulics file"), std::string::npos);
  sim_hal::PlantSettings gs = ps;
  gs.gain_scale = 1.3;
  EXPECT_NE(refused(PlantKind::kSaintVenant, &h, gs).find("perturb the linear plant"), std::string::npos);
  sim_hal::Hydraulics odd = h;
  odd.solver.dt_s = 0.25;
  EXPECT_NE(refused(PlantKind::kSaintVenant, &odd, ps).find("solver.dt_s = 0.25 s must be a whole multiple"),
            std::string::npos);
  control::PlantModel two = site();
  two.n_pools = two.n_gates = 2;
  EXPECT_NE(refused(PlantKind::kSaintVenant, &h, ps, two).find("has 3 pools and 3 gates"), std::string::npos);
  sim_hal::PlantSettings far = ps;
  far.flow_scale = 2.5;  // gate 1 would have to open beyond its travel
  EXPECT_NE(refused(PlantKind::kSaintVenant, &h, far).find("flow_scale = 2.5"), std::string::npos);
}

TEST(PlantRegistry, MakeSimCanalNamesTheFileAndKey) {
  formats::PlantSpec spec;
  spec.kind = PlantKind::kSaintVenant;
  std::string err;
  EXPECT_FALSE(formats::make_sim_canal(site(), spec, {}, {}, &err));
  EXPECT_NE(err.find("needs a hydraulics file"), std::string::npos) << err;
  spec.hydraulics_path = "/nonexistent/hydraulics.toml";
  EXPECT_FALSE(formats::make_sim_canal(site(), spec, {}, {}, &err));
  EXPECT_NE(err.find("/nonexistent/hydraulics.toml"), std::string::npos) << err;
  spec.hydraulics_path = write_tmp(
      "bad_event.toml",
      replace_all(slurp(kSite + "/hydraulics.toml"), "offtake_event = \"flow\"", "offtake_event = \"pipe\""));
  EXPECT_FALSE(formats::make_sim_canal(site(), spec, {}, {}, &err));
  EXPECT_NE(err.find("pools[0].offtake_event must be flow or orifice, got 'pipe'"), std::string::npos)
      << err;
  spec.hydraulics_path = write_tmp(
      "no_orifice.toml",
      replace_all(replace_all(slurp(kSite + "/hydraulics.toml"), "offtake_event = \"flow\"",
                              "offtake_event = \"orifice\""),
                  "offtake = { mode = \"orifice\", width_m = 0.10, cd = 0.6, outlet_height_m = 0.0 }",
                  "offtake = { mode = \"none\" }"));
  EXPECT_FALSE(formats::make_sim_canal(site(), spec, {}, {}, &err));
  EXPECT_NE(
      err.find(
          "pools[0].offtake_event = \"orifice\" opens the pool's offtake orifice, but offtake.mode is not"),
      std::string::npos)
      << err;
  spec.hydraulics_path = formats::default_hydraulics_path(test::site_path());
  EXPECT_EQ(spec.hydraulics_path, kSite + "/hydraulics.toml");
  auto c = formats::make_sim_canal(site(), spec, {}, {}, &err);
  ASSERT_TRUE(c) << err;
  EXPECT_EQ(c->plant_substeps(), 10);
  EXPECT_EQ(c->fatal_error(), nullptr);
  // The linear plant from the same call is the one the simulated HAL always had.
  spec.kind = PlantKind::kLinear;
  spec.gain_scale = 1.3;
  auto l = formats::make_sim_canal(site(), spec, {}, {}, &err);
  ASSERT_TRUE(l) << err;
  EXPECT_EQ(l->plant_substeps(), 1);
  EXPECT_NE(l->plant().describe().find("gains x1.3"), std::string::npos);
}

// ---------------------------------------------------------------------------------------------
// The linear plant, bit for bit

namespace {
// The scenario through two loops in lockstep, one on the legacy HAL and one on make_sim_canal's
// linear plant: every fine-step level and gate position, and every tick's snapshot, identical.
void expect_bit_identical(const std::string& file, control::Law law, bool noisy = false) {
  formats::Scenario sc = formats::load_scenario(test::site_file("scenarios/" + file));
  if (noisy) {
    sc.sim.noise_std_m = 0.001;
    sc.sim.quantum_m = 0.0005;
    sc.sim.seed = 7;
  }
  const control::PlantModel truth = control::perturbed(site(), sc.gain_scale, sc.delay_scale);
  std::string err;
  LegacyCanal old;
  ASSERT_TRUE(old.configure(truth, sc.sim, sc.plant_events, &err)) << err;
  auto neu = formats::make_sim_canal(site(), sc.plant_spec(test::site_path()), sc.sim, sc.plant_events, &err);
  ASSERT_TRUE(neu) << err;
  auto la = std::make_unique<loop::ControlLoop>(), lb = std::make_unique<loop::ControlLoop>();
  ASSERT_TRUE(la->init(site(), gains(), old, law, &err)) << err;
  ASSERT_TRUE(lb->init(site(), gains(), *neu, law, &err)) << err;
  ASSERT_TRUE(la->start(&err)) << err;
  ASSERT_TRUE(lb->start(&err)) << err;
  const long n = std::lround(sc.duration_s / 0.1);
  long diffs = 0;
  double moved = 0.0;
  std::size_t next_sp = 0;
  for (long k = 0; k <= n; ++k) {
    const double t = static_cast<double>(k) * 0.1;
    if (k % 10 == 0) {
      while (next_sp < sc.setpoints.size() && sc.setpoints[next_sp].t_s <= t + 1e-9) {
        const auto& e = sc.setpoints[next_sp++];
        la->set_setpoint_m(e.pool, site().pools[us(e.pool)].level_op_m + e.step_m);
        lb->set_setpoint_m(e.pool, site().pools[us(e.pool)].level_op_m + e.step_m);
      }
      la->tick();
      lb->tick();
      const loop::Snapshot &a = la->snapshot(), &b = lb->snapshot();
      for (int p = 0; p < 3; ++p)
        diffs += (a.pools[us(p)].level_m != b.pools[us(p)].level_m) +
                 (a.pools[us(p)].disturbance_rate_m_s != b.pools[us(p)].disturbance_rate_m_s);
      for (int g = 0; g < 3; ++g) diffs += a.gates[us(g)].command_m != b.gates[us(g)].command_m;
    }
    for (int p = 0; p < 3; ++p) {
      diffs += old.true_level_m(p) != neu->true_level_m(p);
      moved = std::max(moved, std::abs(neu->true_level_m(p) - 0.8));
    }
    for (int g = 0; g < 3; ++g) diffs += old.gate_position_m(g) != neu->gate_position_m(g);
    if (k < n) {
      old.advance();
      neu->advance();
    }
  }
  EXPECT_EQ(diffs, 0) << file << " " << control::law_name(law);
  EXPECT_GT(moved, 0.005) << "the run moved nothing";
}
}  // namespace

TEST(LinearPlant, BitIdenticalToTheSimulatedHalBeforePlants) {
  for (const char* f :
       {"s1_pool1_step.toml", "s3_pool3_step.toml", "s4_pool2_offtake.toml", "s5_1_pool1_step_mismatch.toml"})
    for (control::Law law : {control::Law::kGpcGpi, control::Law::kPi}) expect_bit_identical(f, law);
  expect_bit_identical("s2_pool2_step.toml", control::Law::kGpc, true);  // noise and quantisation too
}

// ---------------------------------------------------------------------------------------------
// Both plants behind the same devices

namespace acequia::sim_hal {
void PrintTo(PlantKind k, std::ostream* os) {  // gtest's name for a case, not the enum's byte
  *os << plant_kind_name(k);
}
}  // namespace acequia::sim_hal

class BothPlants : public ::testing::TestWithParam<PlantKind> {};
INSTANTIATE_TEST_SUITE_P(Plant, BothPlants, ::testing::Values(PlantKind::kLinear, PlantKind::kSaintVenant),
                         [](const auto& info) {
                           return std::string(info.param == PlantKind::kLinear ? "Linear" : "SaintVenant");
                         });

TEST_P(BothPlants, GateMotorsTravelAtTheirRateAndStopAtTheirLimits) {
  auto s = canal(GetParam(), {}, {{30.0, EventKind::kGateStall, 1, 0.0}, {50.0, EventKind::kGateOk, 1, 0.0}});
  ASSERT_TRUE(s);
  const double a0 = s->gate_position_m(0), b0 = s->gate_position_m(1);
  EXPECT_NEAR(a0, 0.30, 1e-3);
  command_all(*s, {0.40, 0.36, s->gate_position_m(2)});
  run_for(*s, 10.0);
  EXPECT_NEAR(s->gate_position_m(0), a0 + 0.015, 1e-12);  // 1.5 cm in 10 s
  run_for(*s, 30.0);                                      // t = 40: gate 2 stalled since 30 s
  EXPECT_NEAR(s->gate_position_m(1), b0 + 0.045, 1e-12);
  hal::InputFrame in;
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_FALSE(in.gates[1].moving);
  EXPECT_TRUE(in.gates[0].moving);
  run_for(*s, 80.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.40, 1e-12);
  EXPECT_NEAR(s->gate_position_m(1), 0.36, 1e-12);
  command_all(*s, {0.90, 0.36, s->gate_position_m(2)});  // beyond travel: stops at the limit
  run_for(*s, 120.0);
  EXPECT_NEAR(s->gate_position_m(0), 0.55, 1e-12);
  EXPECT_EQ(s->fatal_error(), nullptr);
}

TEST_P(BothPlants, GateFaultsComeFromTheActuator) {
  auto s = canal(GetParam(), {},
                 {{0.0, EventKind::kGateDrift, 0, 0.001},
                  {10.0, EventKind::kGateOk, 0, 0.0},
                  {0.0, EventKind::kGateLocal, 1, 0.0},
                  {0.0, EventKind::kGateFault, 2, 0.0}});
  ASSERT_TRUE(s);
  const double a0 = s->gate_position_m(0), b0 = s->gate_position_m(1), c0 = s->gate_position_m(2);
  command_all(*s, {a0, b0 + 0.05, c0 + 0.05});
  run_for(*s, 5.0);
  EXPECT_NEAR(s->gate_position_m(0), a0 + 1e-4, 1e-12);  // slips 0.1 mm per fine step, driven back
  run_for(*s, 15.0);
  EXPECT_NEAR(s->gate_position_m(0), a0, 1e-12);  // brake fixed
  EXPECT_EQ(s->gate_position_m(1), b0);           // local: ignores commands
  EXPECT_EQ(s->gate_position_m(2), c0);           // faulted: stops
  hal::InputFrame in;
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_TRUE(in.gates[1].local);
  EXPECT_TRUE(in.gates[2].fault);
}

TEST_P(BothPlants, NoiseAndQuantisationOnTheTrueLevel) {
  sim_hal::SimSettings st;
  st.noise_std_m = 0.001;
  st.quantum_m = 0.0005;
  auto s = canal(GetParam(), st);
  ASSERT_TRUE(s);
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
  // Without noise the sensor reads the true level exactly, at rest at the operating level.
  auto q = canal(GetParam());
  ASSERT_TRUE(q);
  run_for(*q, 60.0);
  ASSERT_EQ(q->read_inputs(in), hal::Status::kOk);
  for (int p = 0; p < 3; ++p) {
    EXPECT_EQ(in.levels[us(p)].level_m, q->true_level_m(p));
    EXPECT_NEAR(in.levels[us(p)].level_m, 0.80, 1e-7);
  }
}

TEST_P(BothPlants, SensorFaultsComeFromTheDevice) {
  auto s = canal(GetParam(), {},
                 {{1.0, EventKind::kSensorNan, 0, 0.0},
                  {2.0, EventKind::kSensorOk, 0, 0.0},
                  {3.0, EventKind::kSensorStale, 1, 0.0},
                  {5.0, EventKind::kSensorSpike, 2, 0.3},
                  {6.0, EventKind::kSensorStuck, 1, 0.0}});
  ASSERT_TRUE(s);
  hal::InputFrame in;
  run_for(*s, 1.5);
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_TRUE(std::isnan(in.levels[0].level_m));
  EXPECT_EQ(in.levels[0].quality, hal::Quality::kGood);  // the device does not know it is wrong
  run_for(*s, 2.0);                                      // t = 3.5: NaN cleared, sensor 2 stale
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_FALSE(std::isnan(in.levels[0].level_m));
  const auto c = in.levels[1].counter;
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_EQ(in.levels[1].counter, c);
  run_for(*s, 2.0);  // t = 5.5: one spike on sensor 3
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_NEAR(in.levels[2].level_m, s->true_level_m(2) + 0.3, 1e-12);
  ASSERT_EQ(s->read_inputs(in), hal::Status::kOk);
  EXPECT_EQ(in.levels[2].level_m, s->true_level_m(2));
}

// ---------------------------------------------------------------------------------------------
// The Saint-Venant plant behind the HAL: its own step, offtakes, operating flows, refusals

namespace {
// Open loop: gate 2 ramps +3 cm at its motor rate from t = 20 s and back from t = 120 s; the
// fine-step true levels over 300 s.
std::vector<std::array<double, 3>> ramp_levels(const sim_hal::Hydraulics& h) {
  auto s = canal(PlantKind::kSaintVenant, {}, {}, &h);
  std::vector<std::array<double, 3>> out;
  if (!s) return out;
  const double b0 = s->gate_position_m(1);
  const std::vector<double> hold = {s->gate_position_m(0), b0, s->gate_position_m(2)};
  command_all(*s, hold);
  for (int k = 0; k < 3000; ++k) {
    if (k == 200) command_all(*s, {hold[0], b0 + 0.03, hold[2]});
    if (k == 1200) command_all(*s, hold);
    out.push_back({s->true_level_m(0), s->true_level_m(1), s->true_level_m(2)});
    s->advance();
  }
  return out;
}
}  // namespace

// The plant steps at its dt (1 s) while the motors run at 0.1 s: openings reached at the end of each
// plant step, levels continued linearly in between. Against the same plant stepped at the fine step
// itself, the fine-step levels of a ramping gate agree to a fraction of a millimetre (most of which is
// the scheme's own first-order time error at theta = 0.6).
// S3 at 130 % flow (docs/RESULTS.md) ends with gates 2 and 3 on their upper limit short of the +5 cm,
// with every law. Not the controllers: no openings within the travel hold pool 3 at 0.85 m with pools 1
// and 2 at 0.80 m at that flow. In that steady state every gate passes the spill Q = W(pool 3's depth),
// and a gate passes at most its orifice law at its largest opening with the highest upstream and the
// lowest downstream water the state allows: upstream the held pool's depth at its downstream end (+2 mm),
// downstream the next pool's depth at its upstream end, which the gradually-varied profile carrying Q
// raises above its downstream depth (-2 mm; pool 3 at the band's lower edge, 0.849 m, which also makes
// Q the least). A bound below Q for one gate: out of reach. At the nominal flow the same bound leaves
// every gate room (S3 settles there), so the bound is not one no state could pass.
TEST(SaintVenantPlant, PoolThreeAtPlusFiveCmIsOutOfReachAtOneThirtyPercentFlow) {
  const sim_hal::Hydraulics h0 = hydraulics();
  std::array<double, 2> worst{};  // the tightest gate's bound / Q, per flow
  for (const double fs : {1.0, 1.3}) {
    sim_hal::PlantSettings ps;
    ps.flow_scale = fs;
    std::string err;
    auto plant = sim_hal::make_plant(PlantKind::kSaintVenant, site(), &h0, ps, &err);
    ASSERT_TRUE(plant) << err;
    const auto& sv = dynamic_cast<const sim_hal::SaintVenantPlant&>(*plant);
    const sim_hal::Hydraulics& h = sv.hydraulics();  // as run: the crest set for this flow
    const int n = static_cast<int>(h.pools.size());
    ASSERT_EQ(n, 3);
    auto bed_down = [&](int p) {
      return h.pools[us(p)].bed_elevation_m - h.pools[us(p)].bed_slope * h.pools[us(p)].length_m;
    };
    const std::array<double, 3> depth{0.80, 0.80, 0.85};  // the setpoints of S3
    const double slack = 0.002, band = 0.001;
    const double q = sim_hal::weir_law(h.spillway, bed_down(2) + depth[2] - band,
                                       bed_down(2) + h.spillway.crest_height_m, h.g_m_s2)
                         .q_m3_s;
    ASSERT_GT(q, 0.0);
    double tight = 1e9;
    for (int g = 0; g < n; ++g) {
      const double z_up = g == 0 ? h.reservoir.level_m : bed_down(g - 1) + depth[us(g - 1)] + slack;
      const double sill = g == 0 ? h.pools[0].bed_elevation_m : bed_down(g - 1);
      const double h_end = depth[us(g)] - (g == 2 ? band : slack);
      const double h_up = test::gvf_profile(h.pools[us(g)], q, h_end, {0.0}, h.g_m_s2)[0];
      ASSERT_GE(h_up, h_end);  // the profile rises upstream (friction on a flat bed)
      const double z_down = h.pools[us(g)].bed_elevation_m + h_up;
      const double q_max = sim_hal::gate_law(h.gates[us(g)], site().gates[us(g)].max_opening_m, z_up, z_down,
                                             sill, h.g_m_s2, 1e-3)
                               .q_m3_s;
      std::printf(
          "flow %.1f: gate %d passes at most %.4f m3/s at %.2f m open; the spill at 0.849 m is %.4f\n", fs,
          g + 1, q_max, site().gates[us(g)].max_opening_m, q);
      tight = std::min(tight, q_max / q);
    }
    worst[fs > 1.1 ? 1 : 0] = tight;
  }
  EXPECT_GT(worst[0], 1.0);  // nominal flow: within reach
  EXPECT_LT(worst[1], 1.0);  // 130 %: beyond it
}

TEST(SaintVenantPlant, OwnStepAgainstTheFineStep) {
  sim_hal::Hydraulics fine = hydraulics();
  fine.solver.dt_s = 0.1;
  const auto ref = ramp_levels(fine);
  const auto run = ramp_levels(hydraulics());
  ASSERT_EQ(ref.size(), run.size());
  double at_steps = 0.0, between = 0.0, moved = 0.0;
  for (std::size_t k = 0; k < ref.size(); ++k)
    for (std::size_t p = 0; p < 3; ++p) {
      double& w = k % 10 == 0 ? at_steps : between;
      w = std::max(w, std::abs(run[k][p] - ref[k][p]));
      moved = std::max(moved, std::abs(ref[k][p] - ref[0][p]));
    }
  std::printf(
      "gate 2 ramp +3 cm: levels moved up to %.2f mm; dt 1 s against 0.1 s: worst %.3f mm at the plant "
      "steps, %.3f mm between them\n",
      1e3 * moved, 1e3 * at_steps, 1e3 * between);
  EXPECT_GT(moved, 0.015);
  // Measured 0.33 / 0.44 mm. The alternatives fail: the mean of the held openings fed as the end value
  // gives 0.48 mm at the steps (it lags by (1 - theta) dt), holding the level between steps 0.66 mm.
  EXPECT_LT(at_steps, 0.40e-3);
  EXPECT_LT(between, 0.55e-3);
}

TEST(SaintVenantPlant, LevelsBetweenPlantStepsContinueTheLastStep) {
  auto s = canal(PlantKind::kSaintVenant);
  ASSERT_TRUE(s);
  command_all(*s, {0.33, 0.30, 0.30});
  run_for(*s, 20.0);
  const sim_hal::SaintVenant& sv = sv_of(*s).solver();
  const double l1 = sv.level_m(0);
  EXPECT_EQ(s->true_level_m(0), l1);  // at a plant step: the solver's own level
  run_for(*s, 1.0);
  const double l2 = sv.level_m(0);
  EXPECT_NE(l1, l2);
  for (int k = 1; k < 10; ++k) {
    s->advance();
    EXPECT_NEAR(s->true_level_m(0), l2 + 0.1 * k * (l2 - l1), 1e-15);
    EXPECT_EQ(sv.level_m(0), l2);  // the solver has not stepped
  }
  s->advance();
  EXPECT_EQ(s->true_level_m(0), sv.level_m(0));
  EXPECT_NE(sv.level_m(0), l2);
}

namespace {
// The first plant step opens the offtake at the scheme's theta weight (0.6 of q): over the first
// 15 s the volume taken is (14 + 0.6) / 15 of q.
constexpr double kOnset = 14.6 / 15.0;
struct OfftakeRun {
  double q_expected = 0, q_first = 0, q_end = 0, rate_mean = 0, rate_total = 0, rate_sensor = 0, share = 0;
  double dv = 0, net = 0, off_m3 = 0, inflow_m3 = 0, opening_unit = 0;
};
// Offtake 0.1 on pool 2 at t = 60 s, gates held: what the plant does with it.
OfftakeRun offtake_run(const sim_hal::Hydraulics& h) {
  OfftakeRun r;
  auto s = canal(PlantKind::kSaintVenant, {}, {{60.0, EventKind::kOfftake, 1, 0.1}}, &h);
  if (!s) return r;
  const auto& plant = sv_of(*s);
  const sim_hal::SaintVenant& sv = plant.solver();
  r.q_expected = 0.1 * 0.0016 * plant.surface_area_m2(1);
  r.opening_unit = plant.offtake_opening_per_unit_m(1);
  // Where the offtake's water comes from at first: the drawdown at the end of pool 2 draws a wave up
  // the pool (flow B2 (c2 - V2) per metre of drop) and cuts the flow through the submerged gate 3
  // below it, by dQ3/dZu per metre less what the negative wave it sends down pool 3 gives back
  // (dQ3/dZd times that wave's drop, dQ3 / (B3 (c3 + V3))). Pool 2 supplies the share
  // B2 (c2 - V2) / (B2 (c2 - V2) + k3), k3 = dQ3/dZu / (1 - dQ3/dZd / (B3 (c3 + V3))).
  const auto wave = [&](int pool, int node, double sign) {
    const double d = sv.node_depth_m(pool, node), w = plant.hydraulics().pools[us(pool)].bottom_width_m;
    return w * (std::sqrt(9.81 * d) + sign * sv.node_flow_m3_s(pool, node) / (w * d));
  };
  const int end = sv.n_nodes(1) - 1;
  const sim_hal::StructureFlow g3 =
      sim_hal::gate_law(plant.hydraulics().gates[2], s->gate_position_m(2), sv.node_surface_m(1, end),
                        sv.node_surface_m(2, 0), sv.node_bed_m(1, end), 9.81, 1e-3);
  const double up = wave(1, end, -1.0);
  const double k3 = g3.dq_dzu / (1.0 - g3.dq_dzd / wave(2, 0, 1.0));
  r.share = up / (up + k3);
  command_all(*s, {s->gate_position_m(0), s->gate_position_m(1), s->gate_position_m(2)});
  run_for(*s, 60.0);
  const double v0_total = sv.volume_m3();
  const double v0 = pool_volume_m3(plant, 1), h0 = s->true_level_m(1);
  const sim_hal::VolumeBalance b0 = sv.balance();
  run_for(*s, 2.0);
  r.q_first = sv.offtake_flow_m3_s(1);
  run_for(*s, 13.0);  // 15 s: no wave has reached gate 2 or the spillway yet
  r.rate_mean = -(v0 - pool_volume_m3(plant, 1)) / plant.surface_area_m2(1) / 15.0;
  r.rate_total = (sv.volume_m3() - v0_total) / 15.0;
  run_for(*s, 60.0);  // 75 s: about one round trip of the wave in pool 2 (2 L / c)
  r.rate_sensor = (s->true_level_m(1) - h0) / 75.0;
  run_for(*s, 1800.0 - 75.0);  // 30 min after the offtake opened
  r.q_end = sv.offtake_flow_m3_s(1);
  const sim_hal::VolumeBalance& bl = sv.balance();
  r.dv = sv.volume_m3() - v0_total;
  r.net = (bl.inflow_m3 - b0.inflow_m3) - (bl.spill_m3 - b0.spill_m3) - (bl.offtake_m3 - b0.offtake_m3);
  r.off_m3 = bl.offtake_m3 - b0.offtake_m3;
  r.inflow_m3 = bl.inflow_m3 - b0.inflow_m3;
  return r;
}
}  // namespace

// The scenario's offtake as a prescribed flow: q = v |b1| A, so the canal loses the volume rate that
// lowers an uncontrolled pool at the linear plant's -1.6e-4 m/s (v = 0.1). The pool itself falls
// slower at first: the submerged gate below it passes less at once and so feeds part of the offtake
// from the next pool -- self-regulation that Eq. 10 does not have. Its share is predicted from the
// hydraulics and checked.
TEST(SaintVenantPlant, OfftakeAsPrescribedFlow) {
  const OfftakeRun r = offtake_run(hydraulics());
  std::printf(
      "offtake as flow: q %.3f l/s; canal volume rate %.4g l/s; pool 2 mean dh/dt over 15 s %.4g m/s = %.3f "
      "of the linear -1.6e-4 (predicted share %.3f); sensor over 75 s %.4g m/s; balance error %.2e m3\n",
      1e3 * r.q_expected, 1e3 * r.rate_total, r.rate_mean, r.rate_mean / (-1.6e-4 * kOnset), r.share,
      r.rate_sensor, r.dv - r.net);
  EXPECT_NEAR(r.q_expected, 0.1 * 0.0016 * 0.44 * 105.5, 1e-12);
  EXPECT_NEAR(r.q_first, r.q_expected, 1e-15);
  EXPECT_NEAR(r.q_end, r.q_expected, 1e-15);
  EXPECT_NEAR(r.rate_total, -r.q_expected * kOnset, 0.005 * r.q_expected);
  EXPECT_NEAR(r.rate_mean / (-1.6e-4 * kOnset), r.share, 0.03 * r.share);
  EXPECT_NEAR(r.off_m3, r.q_expected * (1800.0 - 0.4), 1e-9);
  EXPECT_LE(std::abs(r.dv - r.net), 1e-9 * r.inflow_m3);
}

// The same value as the opening of the pool's offtake orifice: the same flow at the operating level,
// falling with the level afterwards.
TEST(SaintVenantPlant, OfftakeAsOrificeOpening) {
  const sim_hal::Hydraulics h = formats::parse_hydraulics(
      "orifice.toml", replace_all(slurp(kSite + "/hydraulics.toml"), "offtake_event = \"flow\"",
                                  "offtake_event = \"orifice\""));
  const OfftakeRun r = offtake_run(h);
  std::printf(
      "offtake as orifice: opening %.4f m per unit; q %.3f l/s at first (%.3f asked), %.3f l/s after 30 min; "
      "pool 2 mean dh/dt over 15 s %.4g m/s; balance error %.2e m3\n",
      r.opening_unit, 1e3 * r.q_first, 1e3 * r.q_expected, 1e3 * r.q_end, r.rate_mean, r.dv - r.net);
  const auto& o = h.pools[1].offtake;
  EXPECT_NEAR(r.opening_unit * 0.1 * o.cd * o.width_m * std::sqrt(2.0 * 9.81 * 0.80), r.q_expected, 1e-12);
  EXPECT_NEAR(r.q_first, r.q_expected, 0.01 * r.q_expected);
  EXPECT_LT(r.q_end, r.q_first);  // the level fell, so did the flow
  EXPECT_NEAR(r.rate_total, -r.q_expected * kOnset, 0.01 * r.q_expected);
  EXPECT_NEAR(r.rate_mean / (-1.6e-4 * kOnset), r.share, 0.03 * r.share);
  EXPECT_LE(std::abs(r.dv - r.net), 1e-9 * r.inflow_m3);
  // An inflow cannot be an orifice opening.
  std::string err;
  sim_hal::PlantSettings ps;
  auto plant = sim_hal::make_plant(PlantKind::kSaintVenant, site(), &h, ps, &err);
  ASSERT_TRUE(plant) << err;
  sim_hal::SimCanal c;
  EXPECT_FALSE(c.configure(site(), std::move(plant), {}, {{60.0, EventKind::kOfftake, 1, -0.1}}, &err));
  EXPECT_NE(err.find("cannot open an orifice"), std::string::npos) << err;
}

// flow_scale sets the operating point: the flow scaled, every pool at its setpoint, a true steady
// state (it stays there with the gates held).
TEST(SaintVenantPlant, FlowScaleSetsTheOperatingPoint) {
  double q_nom = 0.0, prev_open = 0.0;
  for (double fs : {0.7, 1.0, 1.3}) {
    auto s = canal(PlantKind::kSaintVenant, {}, {}, nullptr, fs);
    ASSERT_TRUE(s);
    const auto& p = sv_of(*s);
    if (q_nom == 0.0) q_nom = p.nominal_flow_m3_s();
    EXPECT_NEAR(q_nom, 0.150, 0.002);
    EXPECT_NEAR(p.operating_flow_m3_s(), fs * q_nom, 1e-12);
    EXPECT_NEAR(p.solver().spill_flow_m3_s(), fs * q_nom, 1e-9);
    for (int g = 0; g < 3; ++g) EXPECT_NEAR(p.solver().gate_flow_m3_s(g), fs * q_nom, 1e-9);
    for (int pool = 0; pool < 3; ++pool) EXPECT_NEAR(s->true_level_m(pool), 0.80, 1e-9) << fs;
    EXPECT_GT(s->gate_position_m(0), prev_open);  // more flow, wider gates (the reservoir is fixed)
    prev_open = s->gate_position_m(0);
    if (fs == 1.0) {
      EXPECT_NEAR(p.hydraulics().spillway.crest_height_m, hydraulics().spillway.crest_height_m, 1e-3);
      for (int g = 0; g < 3; ++g) EXPECT_NEAR(s->gate_position_m(g), 0.30, 1e-3);
    }
    std::printf("flow_scale %.1f: %s\n", fs, p.describe().c_str());
    command_all(*s, {s->gate_position_m(0), s->gate_position_m(1), s->gate_position_m(2)});
    run_for(*s, 600.0);
    for (int pool = 0; pool < 3; ++pool) EXPECT_NEAR(s->true_level_m(pool), 0.80, 1e-6) << fs;
  }
}

// A refused step stops the canal: the plant's message, no more time, levels bad (never NaN), and a
// loop on top never sees a NaN level as usable.
TEST(SaintVenantPlant, RefusalStopsTheCanalAndNoNanReachesTheLoop) {
  auto s = canal(PlantKind::kSaintVenant, {}, {{60.0, EventKind::kOfftake, 1, 40.0}});  // 3 m3/s out
  ASSERT_TRUE(s);
  auto lp = std::make_unique<loop::ControlLoop>();
  std::string err;
  ASSERT_TRUE(lp->init(site(), gains(), *s, control::Law::kGpcGpi, &err)) << err;
  ASSERT_TRUE(lp->start(&err)) << err;
  int ticks_after = 0;
  for (int k = 0; k < 3000 && ticks_after < 30; ++k) {
    lp->tick();
    const loop::Snapshot& snap = lp->snapshot();
    for (int p = 0; p < 3; ++p) {
      EXPECT_TRUE(std::isfinite(snap.pools[us(p)].level_m));
      if (s->fatal_error() != nullptr) EXPECT_FALSE(snap.pools[us(p)].valid);
    }
    for (int g = 0; g < 3; ++g) EXPECT_TRUE(std::isfinite(snap.gates[us(g)].command_m));
    if (s->fatal_error() != nullptr) ++ticks_after;
    for (int f = 0; f < 10; ++f) s->advance();
  }
  ASSERT_NE(s->fatal_error(), nullptr) << "the pool did not run dry";
  const std::string why = s->fatal_error();
  std::printf("refused: %s\n", why.c_str());
  EXPECT_NE(why.find("pool 2 node"), std::string::npos) << why;
  EXPECT_NE(why.find("t="), std::string::npos) << why;
  const double t = s->time_s();
  s->advance();
  EXPECT_EQ(s->time_s(), t);  // the canal stands still
  hal::InputFrame in;
  EXPECT_EQ(s->read_inputs(in), hal::Status::kError);
  for (int p = 0; p < 3; ++p) {
    EXPECT_TRUE(std::isfinite(in.levels[us(p)].level_m));
    EXPECT_EQ(in.levels[us(p)].quality, hal::Quality::kBad);
  }
  EXPECT_GT(lp->snapshot().hal_errors, 0U);
}

// Real time: advancing the hydraulic canal and reading and writing it allocate nothing.
TEST(SaintVenantPlant, NoAllocationInAdvanceReadWrite) {
  auto s = canal(PlantKind::kSaintVenant);
  ASSERT_TRUE(s);
  hal::InputFrame in;
  hal::OutputFrame out;
  for (int g = 0; g < 3; ++g) out.gates[us(g)] = {0.31, true};
  g_allocs = 0;
  g_counting = true;
  for (int k = 0; k < 2000; ++k) {
    if (k % 10 == 0) {
      (void)s->read_inputs(in);
      (void)s->write_outputs(out);
    }
    s->advance();
  }
  g_counting = false;
  EXPECT_EQ(g_allocs.load(), 0);
  EXPECT_EQ(s->fatal_error(), nullptr);
}

// ---------------------------------------------------------------------------------------------
// Scenarios and the runner on either plant

namespace {
formats::Scenario scenario(const std::string& file, PlantKind kind = PlantKind::kLinear) {
  formats::Scenario sc = formats::load_scenario(test::site_file("scenarios/" + file));
  sc.plant_kind = kind;
  return sc;
}
}  // namespace

TEST(PlantScenario, PlantTableAndGateCommandsParsedAndChecked) {
  const std::string base = slurp(test::site_file("scenarios/s1_pool1_step.toml"));
  const std::string ok = write_tmp("sc_plant.toml", base + R"(
[plant]
kind = "saint-venant"
hydraulics = "/x/h.toml"
flow_scale = 0.7

[[events]]
t_s = 10.0
kind = "gate_opening"
gate = 2
value = 0.33

[[events]]
t_s = 20.0
kind = "gate_auto"
gate = 2
)");
  const formats::Scenario sc = formats::load_scenario(ok);
  EXPECT_EQ(sc.plant_kind, PlantKind::kSaintVenant);
  EXPECT_EQ(sc.hydraulics_path, "/x/h.toml");
  EXPECT_EQ(sc.flow_scale, 0.7);
  ASSERT_EQ(sc.gate_commands.size(), 2U);
  EXPECT_EQ(sc.gate_commands[0].gate, 1);
  EXPECT_EQ(sc.gate_commands[0].opening_m, 0.33);
  EXPECT_EQ(sc.gate_commands[1].kind, formats::GateCommandEvent::Kind::kAuto);
  EXPECT_NO_THROW(formats::check_scenario(sc, site()));
  const formats::PlantSpec spec = sc.plant_spec(test::site_path());
  EXPECT_EQ(spec.hydraulics_path, "/x/h.toml");
  EXPECT_EQ(spec.flow_scale, 0.7);
  formats::Scenario dflt = formats::load_scenario(test::site_file("scenarios/s1_pool1_step.toml"));
  EXPECT_EQ(dflt.plant_kind, PlantKind::kLinear);
  EXPECT_EQ(dflt.plant_spec(test::site_path()).hydraulics_path, kSite + "/hydraulics.toml");

  const auto refused = [&](const std::string& name, const std::string& text, const std::string& what,
                           bool at_check) {
    const std::string p = write_tmp(name, text);
    try {
      const formats::Scenario s2 = formats::load_scenario(p);
      if (at_check) formats::check_scenario(s2, site());
      ADD_FAILURE() << name << " accepted";
    } catch (const formats::ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
  };
  refused("sc_kind.toml", base + "[plant]\nkind = \"hydraulic\"\n",
          "plant.kind must be linear or saint-venant, got 'hydraulic'", false);
  refused("sc_fs.toml", base + "[plant]\nflow_scale = 0\n", "plant.flow_scale must be in (0, 3]", false);
  refused("sc_auto.toml", base + "[[events]]\nt_s = 1.0\nkind = \"gate_auto\"\ngate = 1\nvalue = 0.3\n",
          "value is not used by gate_auto", false);
  refused("sc_range.toml", base + "[[events]]\nt_s = 1.0\nkind = \"gate_opening\"\ngate = 1\nvalue = 0.7\n",
          "gate_opening at t_s = 1: 0.7 m is outside gate 1's travel [0.05, 0.55] m", true);
  refused("sc_gate.toml", base + "[[events]]\nt_s = 1.0\nkind = \"gate_opening\"\ngate = 4\nvalue = 0.3\n",
          "gate 4 does not exist", true);
}

// gate_opening puts the gate in MANUAL through the loop's operator command; gate_auto gives it back to
// the run's own law (PI runs: the PI mode).
TEST(PlantScenario, GateCommandsDriveTheLoop) {
  formats::Scenario sc = scenario("s1_pool1_step.toml");
  sc.duration_s = 400.0;
  sc.setpoints.clear();
  sc.gate_commands = {{10.0, formats::GateCommandEvent::Kind::kOpening, 1, 0.33},
                      {200.0, formats::GateCommandEvent::Kind::kAuto, 1, 0.0}};
  for (control::Law law : {control::Law::kGpcGpi, control::Law::kPi}) {
    const sim::RunResult r = sim::run_scenario(site(), gains(), sc, law, true);
    std::string before, during, after;
    double pos_during = 0.0;
    for (const auto& row : r.trace) {
      if (row.t_s == 5.0) before = row.mode[1];
      if (row.t_s == 150.0) {
        during = row.mode[1];
        pos_during = row.position_m[1];
      }
      if (row.t_s == 300.0) after = row.mode[1];
    }
    EXPECT_EQ(before, control::law_name(law));
    EXPECT_EQ(during, "manual");
    EXPECT_NEAR(pos_during, 0.33, 1e-12);  // 3 cm at 1.5 mm/s: there after 20 s
    EXPECT_EQ(after, control::law_name(law));
  }
}

// The step test runs on either plant: every gate MANUAL from t = 0, stepped in turn, and the pools
// answer. (The linear plant's integrators drift; the hydraulic plant's pools settle.)
TEST(PlantScenario, IdStepsRunOnBothPlants) {
  for (PlantKind kind : {PlantKind::kLinear, PlantKind::kSaintVenant}) {
    const sim::RunResult r =
        sim::run_scenario(site(), gains(), scenario("id_steps.toml", kind), control::Law::kGpcGpi, true);
    ASSERT_FALSE(r.trace.empty());
    const auto at = [&](double t) -> const sim::TraceRow& {
      return r.trace[static_cast<std::size_t>(std::lround(t))];
    };
    for (const auto& row : r.trace)
      for (int g = 0; g < 3; ++g) ASSERT_STREQ(row.mode[us(g)], "manual") << row.t_s;
    EXPECT_NEAR(at(1400).position_m[0], 0.32, 1e-9);
    EXPECT_NEAR(at(2600).position_m[0], 0.30, 1e-9);
    EXPECT_NEAR(at(3800).position_m[1], 0.32, 1e-9);
    EXPECT_NEAR(at(6200).position_m[2], 0.35, 1e-9);
    EXPECT_NEAR(at(7400).position_m[2], 0.30, 1e-9);
    // Gate 1 up raises pool 1; gate 2 up raises pool 2 and lowers pool 1; gate 3 up lowers pool 2.
    EXPECT_GT(at(1400).true_level_m[0] - at(290).true_level_m[0], 0.005) << sim_hal::plant_kind_name(kind);
    EXPECT_GT(at(3800).true_level_m[1] - at(2690).true_level_m[1], 0.005) << sim_hal::plant_kind_name(kind);
    EXPECT_LT(at(3800).true_level_m[0] - at(2690).true_level_m[0], -0.005) << sim_hal::plant_kind_name(kind);
    EXPECT_LT(at(6200).true_level_m[1] - at(5090).true_level_m[1], -0.005) << sim_hal::plant_kind_name(kind);
    EXPECT_GT(at(6200).true_level_m[2] - at(5090).true_level_m[2], 0.001) << sim_hal::plant_kind_name(kind);
  }
}

// A refusal of the plant stops the run with its message.
TEST(PlantScenario, PlantRefusalStopsTheRun) {
  formats::Scenario sc = scenario("s4_pool2_offtake.toml", PlantKind::kSaintVenant);
  sc.plant_events[0].value = 40.0;
  try {
    (void)sim::run_scenario(site(), gains(), sc, control::Law::kGpcGpi, false);
    ADD_FAILURE() << "the run went on";
  } catch (const sim::PlantFailure& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("the saint-venant plant stopped the run (S4, gpc-gpi): t="), std::string::npos) << m;
    EXPECT_NE(m.find("pool 2 node"), std::string::npos) << m;
  }
  // And a plant that cannot be made is a configuration error naming the setting.
  formats::Scenario lin = scenario("s1_pool1_step.toml");
  lin.flow_scale = 1.3;
  try {
    (void)sim::run_scenario(site(), gains(), lin, control::Law::kGpcGpi, false);
    ADD_FAILURE() << "flow_scale accepted on the linear plant";
  } catch (const sim::PlantFailure&) {
    ADD_FAILURE() << "not a plant failure";
  } catch (const formats::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("the linear plant has one operating point"), std::string::npos)
        << e.what();
  }
}

// Issue 9's convergence test, closed loop: S1 on the Saint-Venant plant at the shipped grid (2 m, 1 s)
// and at half of both (1 m, 0.5 s). GPC and PI settle, and their levels differ by at most 1 mm
// throughout (measured 0.23 and 0.77 mm). GPC+GPI with the shipped gains ends in a limit cycle
// (docs/RESULTS.md): its step differs by at most 1 mm (0.31 mm over the first 300 s), then the cycle's
// phase drifts with the grid (4.9 mm apart pointwise after 30 min; below 1 mm only from (1 m, 0.2 s)
// against (0.5 m, 0.1 s)), while its size -- what the results report -- is the same on both grids.
// The solver's convergence seen through the closed loop: S1 on the Saint-Venant plant at (2 m, 1 s)
// and at (1 m, 0.5 s), with the gains designed from the model identified on this plant (they hold it
// without a limit cycle; the shipped Eq. 10 gains limit-cycle on it, and a limit cycle's amplitude
// is a property of the loop's nonlinearity, not a measure of the grid). Every level, every second.
TEST(SaintVenantClosedLoop, S1ConvergesInNodeSpacingAndTimeStep) {
  const control::PlantModel id_site = formats::load_site(kSite + "/identified/site.toml");
  const auto id_gains = formats::load_gains(kSite + "/identified/gains.toml", id_site);
  formats::Scenario sc = scenario("s1_pool1_step.toml", PlantKind::kSaintVenant);
  const std::string half = write_tmp(
      "half.toml", replace_all(replace_all(slurp(kSite + "/hydraulics.toml"), "dx_m = 2.0", "dx_m = 1.0"),
                               "dt_s = 1.0", "dt_s = 0.5"));
  for (control::Law law : {control::Law::kGpc, control::Law::kPi, control::Law::kGpcGpi}) {
    sc.hydraulics_path.clear();
    const sim::RunResult coarse = sim::run_scenario(id_site, *id_gains, sc, law, true);
    sc.hydraulics_path = half;
    const sim::RunResult fine = sim::run_scenario(id_site, *id_gains, sc, law, true);
    EXPECT_NE(fine.plant.find("dx 1 m, dt 0.5 s"), std::string::npos) << fine.plant;
    ASSERT_EQ(coarse.trace.size(), fine.trace.size());
    double worst = 0.0, moved = 0.0;
    for (std::size_t k = 0; k < coarse.trace.size(); ++k) {
      const sim::TraceRow &c = coarse.trace[k], &f = fine.trace[k];
      for (std::size_t p = 0; p < 3; ++p) {
        worst = std::max(worst, std::abs(c.true_level_m[p] - f.true_level_m[p]));
        moved = std::max(moved, std::abs(c.true_level_m[p] - 0.80));
      }
    }
    std::printf(
        "S1 %s on the Saint-Venant plant (identified gains): levels moved %.1f mm; (2 m, 1 s) vs "
        "(1 m, 0.5 s): %.3f mm at worst\n",
        control::law_name(law), 1e3 * moved, 1e3 * worst);
    EXPECT_GT(moved, 0.09);
    EXPECT_LE(worst, 1e-3) << control::law_name(law);
  }
}
