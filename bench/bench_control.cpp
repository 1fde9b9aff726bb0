// Benchmarks (figures, not assertions): one control tick from the static gains against a naive
// online solve of the same GPC problem in the same process, and simulation speed as a multiple of
// real time. Run: ./build/bench/acequia-bench
#include <benchmark/benchmark.h>
#include <fmt/format.h>

#include <Eigen/Dense>
#include <algorithm>
#include <chrono>
#include <ctime>
#include <map>
#include <memory>
#include <vector>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/offline/design.hpp"
#include "acequia/offline/qp_baseline.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_link.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/sim/runner.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

using namespace acequia;

namespace {
const std::string kSite = ACEQUIA_SITE_DIR;
struct World {
  control::PlantModel site = formats::load_site(kSite + "/site.toml");
  std::unique_ptr<control::Gains> gains = formats::load_gains(kSite + "/gains.toml", site);
  control::DesignSettings settings = formats::load_design_settings(kSite + "/controller.toml", site);
};
World& world() {
  static World w;
  return w;
}
}  // namespace

// The runtime step: the 10 observer updates of one control period plus the GPC move and limits.
static void BM_ControlPeriod_StaticGains(benchmark::State& st) {
  World& w = world();
  auto ctl = std::make_unique<control::Controller>();
  std::string err;
  if (!ctl->init(w.site, *w.gains, &err)) st.SkipWithError(err.c_str());
  std::array<double, 8> y{}, u{}, wv{0.05, 0.0, 0.0};
  ctl->reset(y.data(), u.data());
  const int M = ctl->sensor_ticks_per_control();
  long k = 0;
  for (auto _ : st) {
    for (int i = 0; i < M; ++i) {
      y[0] = 0.001 * static_cast<double>(k % 17);
      ctl->on_sensor(y.data(), nullptr);
      ++k;
    }
    ctl->on_control(wv.data(), control::Law::kGpcGpi, u.data());
    benchmark::DoNotOptimize(u);
  }
}
BENCHMARK(BM_ControlPeriod_StaticGains);

// Only the GPC move (free response Phi z, K0 e): the part the naive solve replaces.
static void BM_GpcMove_StaticGains(benchmark::State& st) {
  World& w = world();
  const control::Gains& G = *w.gains;
  Eigen::VectorXd z = Eigen::VectorXd::Random(G.n_states);
  Eigen::VectorXd wv = Eigen::VectorXd::Constant(G.n_rows, 0.05);
  std::array<double, 8> du{};
  std::array<double, control::kMaxRows> e{};
  for (auto _ : st) {
    for (int r = 0; r < G.n_rows; ++r) {
      double f = 0.0;
      for (int s = 0; s < G.n_states; ++s) f += G.phi(r, s) * z(s);
      e[static_cast<std::size_t>(r)] = wv(r) - f;
    }
    for (int g = 0; g < G.n_gates; ++g) {
      double s = 0.0;
      for (int r = 0; r < G.n_rows; ++r) s += G.k0(g, r) * e[static_cast<std::size_t>(r)];
      du[static_cast<std::size_t>(g)] = s;
    }
    benchmark::DoNotOptimize(du);
    benchmark::ClobberMemory();
  }
}
BENCHMARK(BM_GpcMove_StaticGains);

// Baseline: the same unconstrained GPC problem solved online every period, as a textbook
// implementation would: form the Hessian G'QG + R, factorise it, solve for the whole move sequence.
static void BM_GpcMove_NaiveOnlineSolve(benchmark::State& st) {
  World& w = world();
  const control::TsModel tm = control::build_ts_model(w.site, w.settings.ts_s);
  std::string err;
  const control::GpcProblem pr = control::build_gpc_problem(tm, w.site, w.settings, &err);
  Eigen::VectorXd z = Eigen::VectorXd::Random(tm.A.rows());
  Eigen::VectorXd wv = Eigen::VectorXd::Constant(pr.G.rows(), 0.05);
  for (auto _ : st) {
    const Eigen::VectorXd f = pr.Phi * z;
    const Eigen::MatrixXd GtQ = pr.G.transpose() * pr.q.asDiagonal();
    Eigen::MatrixXd H = GtQ * pr.G;
    H.diagonal() += pr.r;
    const Eigen::VectorXd du = H.llt().solve(GtQ * (wv - f));
    benchmark::DoNotOptimize(du.data());
  }
}
BENCHMARK(BM_GpcMove_NaiveOnlineSolve);

// The control tick under binding limits (S6: an offtake on pool 3 beyond gate 3's travel while pool
// 1 steps +10 cm), per way of meeting the limits: clip, the constraint-aware law (constraint
// patterns) and the online constrained QP of the same cost. One iteration is one hour of closed loop
// on the Eq. 10 plant at the sensor rate; each control tick (the sensor update and the GPC move of
// that instant) is timed on its own, and the counters give its mean and its worst case [us] over
// every iteration. The figures, and the ratio to the QP, are in docs/BENCHMARKS.md.
namespace {
struct TickTimes {
  double sum_s = 0.0, max_cpu_s = 0.0;
  std::vector<double> wall_s;  // every control tick's wall time (percentiles)
  // Per control tick of the hour, the least wall time over the iterations: the computation is
  // deterministic (the same at tick k in every iteration), so the minimum is its cost without the
  // neighbours' preemptions and cache evictions, and the largest of those is the worst-case tick.
  std::vector<double> tick_min_s;
  long n = 0;
};
// The thread's CPU time: a tick's own cost, without the time the scheduler gave others (this
// machine is shared; wall-clock maxima there measure the neighbours).
double thread_cpu_s() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}
int limited_hour(control::LimitMode mode, control::MoveSolver* solver, TickTimes* tt) {
  World& w = world();
  std::string err;
  auto ctl = std::make_unique<control::Controller>();
  if (!ctl->init(w.site, *w.gains, &err)) return 0;
  ctl->set_limit_mode(mode);
  ctl->set_move_solver(solver);
  auto plant = std::make_unique<control::ChainSim>();
  if (!plant->configure(w.site, w.gains->sensor_period_s, &err)) return 0;
  std::array<double, 8> y{}, u{}, wv{}, q{};
  plant->reset_at_rest(u.data());
  ctl->reset(y.data(), u.data());
  const int M = ctl->sensor_ticks_per_control();
  if (tt->tick_min_s.empty()) tt->tick_min_s.assign(static_cast<std::size_t>((3600 + M - 1) / M), 1e9);
  std::array<control::GateDirective, 8> dir{};
  for (auto& d : dir) d.law = control::Law::kGpcGpi;
  for (int k = 0; k < 3600; ++k) {
    if (k == 60) q[2] = 0.25;
    if (k == 600) wv[0] = 0.10;
    for (int p = 0; p < w.site.n_pools; ++p) y[static_cast<std::size_t>(p)] = plant->level(p);
    const double c0 = thread_cpu_s();
    const auto t0 = std::chrono::steady_clock::now();
    ctl->on_sensor(y.data(), nullptr);
    if (k % M == 0) ctl->on_control(wv.data(), dir.data(), u.data());
    const double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    const double dc = thread_cpu_s() - c0;
    if (k % M == 0) {
      tt->sum_s += dt;
      tt->max_cpu_s = std::max(tt->max_cpu_s, dc);
      tt->wall_s.push_back(dt);
      double& m = tt->tick_min_s[static_cast<std::size_t>(k / M)];
      m = std::min(m, dt);
      ++tt->n;
    }
    plant->step(u.data(), q.data());
  }
  return ctl->max_passes();
}
void bm_limited(benchmark::State& st, control::LimitMode mode) {
  World& w = world();
  control::QpBaseline qp;
  std::string err;
  if (mode == control::LimitMode::kSolver && !qp.init(w.site, *w.gains, &err)) st.SkipWithError(err.c_str());
  TickTimes tt;
  int passes = 0;
  for (auto _ : st) passes = std::max(passes, limited_hour(mode, &qp, &tt));
  st.counters["max_passes"] = passes;
  st.counters["tick_mean_us"] = tt.n > 0 ? 1e6 * tt.sum_s / static_cast<double>(tt.n) : 0.0;
  st.counters["tick_max_cpu_us"] = 1e6 * tt.max_cpu_s;
  if (!tt.wall_s.empty()) {
    std::sort(tt.wall_s.begin(), tt.wall_s.end());
    st.counters["tick_p999_us"] = 1e6 * tt.wall_s[tt.wall_s.size() * 999 / 1000];
    st.counters["tick_max_wall_us"] = 1e6 * tt.wall_s.back();
    st.counters["tick_worst_us"] = 1e6 * *std::max_element(tt.tick_min_s.begin(), tt.tick_min_s.end());
  }
}
}  // namespace
static void BM_LimitedTick_Clip(benchmark::State& st) {
  bm_limited(st, control::LimitMode::kClip);
}
static void BM_LimitedTick_Patterns(benchmark::State& st) {
  bm_limited(st, control::LimitMode::kPatterns);
}
static void BM_LimitedTick_Qp(benchmark::State& st) {
  bm_limited(st, control::LimitMode::kSolver);
}
BENCHMARK(BM_LimitedTick_Clip)->Unit(benchmark::kMillisecond)->Iterations(30);
BENCHMARK(BM_LimitedTick_Patterns)->Unit(benchmark::kMillisecond)->Iterations(30);
BENCHMARK(BM_LimitedTick_Qp)->Unit(benchmark::kMillisecond)->Iterations(10);

// Simulation speed: one hour of S1 (fine step 0.1 s, sensor tick 1 s, GPC every 10 s) per iteration.
static void BM_SimulateOneHour(benchmark::State& st) {
  World& w = world();
  formats::Scenario sc = formats::load_scenario(kSite + "/scenarios/s1_pool1_step.toml");
  sc.duration_s = 3600.0;
  for (auto _ : st) {
    auto r = sim::run_scenario(w.site, *w.gains, sc, control::Law::kGpcGpi, false);
    benchmark::DoNotOptimize(r.metrics);
  }
  st.counters["x_real_time"] =
      benchmark::Counter(3600.0 * static_cast<double>(st.iterations()), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_SimulateOneHour)->Unit(benchmark::kMillisecond);

// The firmware's full tick (commands, read, supervision, estimate, control every 10th, limits,
// write, events) against the simulated canal, plus the canal's own 10 fine steps per tick;
// BM_CanalOnly measures those steps alone so the difference is the tick.
static void BM_FullTickPlusCanal(benchmark::State& st) {
  World& w = world();
  auto sim = std::make_unique<sim_hal::SimCanal>();
  auto lp = std::make_unique<loop::ControlLoop>();
  std::string err;
  if (!sim->configure(w.site, {}, {}, &err) ||
      !lp->init(w.site, *w.gains, *sim, control::Law::kGpcGpi, &err) || !lp->start(&err))
    st.SkipWithError(err.c_str());
  lp->set_setpoint_m(0, 0.85);
  loop::Event e;
  for (auto _ : st) {
    lp->tick();
    for (int k = 0; k < 10; ++k) sim->advance();
    while (lp->events().pop(&e)) benchmark::DoNotOptimize(e);
  }
}
BENCHMARK(BM_FullTickPlusCanal);

static void BM_CanalOnly(benchmark::State& st) {
  World& w = world();
  auto sim = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  if (!sim->configure(w.site, {}, {}, &err)) st.SkipWithError(err.c_str());
  for (auto _ : st)
    for (int k = 0; k < 10; ++k) sim->advance();
}
BENCHMARK(BM_CanalOnly);

// The same tick over the field HAL: the loop reads Modbus sensors and CAN gates from the I/O
// threads' seqlocks and leaves its commands in them. Fake buses; one I/O cycle of each backend
// per tick is included (Modbus: 3 sensor reads from the fake; CAN: drain, heartbeat, commands,
// the fake actuators' echoes), so the figure is an upper bound of the loop's side. Skipped with an
// error if any fault latched (the figure must be the healthy path).
namespace {
struct ConstIo final : hal::ModbusIo {
  std::uint16_t counter = 0;
  bool connect(std::string*) override { return true; }
  void close() override {}
  hal::MbError read_input_registers(int, int, int, std::uint16_t* out, int*) override {
    ++counter;  // a new measurement every read, with 0.1 mm of "noise" (a constant reading is stuck)
    hal::codec::put_f32(0.8f + 1e-4f * static_cast<float>(counter % 5), hal::codec::WordOrder::kHighFirst,
                        out);
    out[2] = 0;
    out[3] = counter;
    return hal::MbError::kOk;
  }
  hal::MbError write_registers(int, int, int, const std::uint16_t*, int*) override {
    return hal::MbError::kOk;
  }
  void flush() override {}
};
// Each actuator answers its command with a status at the target, echoing the sequence.
struct EchoPort final : hal::CanPort {
  std::array<hal::codec::Frame, 64> ring{};
  std::size_t head = 0, tail = 0;
  void push(const hal::codec::Frame& f) noexcept {
    if (head - tail < ring.size()) ring[head++ % ring.size()] = f;
  }
  bool send(const hal::codec::Frame& f) noexcept override {
    if (f.id > 0x200 && f.id <= 0x203) {
      hal::codec::Frame st = f;
      st.id = f.id - 0x200 + 0x180;
      st.data[4] = st.data[5] = st.data[7] = 0;
      push(st);
      push(hal::codec::encode_heartbeat(static_cast<int>(f.id - 0x200), hal::codec::kNmtOperational));
    }
    return true;
  }
  int receive(hal::codec::Frame* f, hal::codec::BusErrors*) noexcept override {
    if (tail == head) return 0;
    *f = ring[tail++ % ring.size()];
    return 1;
  }
};
std::int64_t g_bench_now = 1'000'000'000;  // the backends' clock: 1 s per tick, like the loop's
std::int64_t bench_clock() noexcept {
  return g_bench_now;
}
}  // namespace

static void BM_FullTick_FieldHal(benchmark::State& st) {
  World& w = world();
  hal::ModbusLinkConfig mc;
  mc.n_sensors = 3;
  mc.sensor_unit = {11, 12, 13};
  hal::ModbusLink link(mc, std::make_unique<ConstIo>());
  link.poll_once(bench_clock());
  hal::CanGatesConfig cc;
  cc.n_gates = 3;
  cc.node = {1, 2, 3};
  auto port = std::make_unique<EchoPort>();
  for (int n = 1; n <= 3; ++n) {  // each actuator's first status: at its operating opening
    hal::codec::Frame f;
    hal::codec::encode_command(n, w.site.gates[static_cast<std::size_t>(n - 1)].opening_op_m, 0, 0, 0.0, 1.0,
                               &f);
    port->send(f);
  }
  hal::CanGates can(cc, std::move(port));
  can.step(bench_clock());
  hal::FieldHal fh(3, 3, link, can, &bench_clock);
  auto lp = std::make_unique<loop::ControlLoop>();
  std::string err;
  if (!lp->init(w.site, *w.gains, fh, control::Law::kGpcGpi, &err) || !lp->start(1 + g_bench_now, &err))
    st.SkipWithError(err.c_str());
  loop::Event e;
  for (auto _ : st) {
    g_bench_now += 1'000'000'000;
    link.poll_once(bench_clock());
    can.step(bench_clock());
    lp->tick(1 + g_bench_now);  // FieldHal's time base: loop time = 1 + backend clock
    while (lp->events().pop(&e)) benchmark::DoNotOptimize(e);
  }
  const auto& sn = lp->snapshot();
  for (int i = 0; i < 3; ++i)
    if (sn.pools[static_cast<std::size_t>(i)].faults != 0 ||
        sn.gates[static_cast<std::size_t>(i)].faults != 0)
      st.SkipWithError(fmt::format("a fault latched (pool {} {:#x}, gate {:#x}): not the healthy path", i + 1,
                                   sn.pools[static_cast<std::size_t>(i)].faults,
                                   sn.gates[static_cast<std::size_t>(i)].faults)
                           .c_str());
}
BENCHMARK(BM_FullTick_FieldHal);

// Prints the ratio against the baseline measured in this same run.
class RatioReporter : public benchmark::ConsoleReporter {
 public:
  RatioReporter() : ConsoleReporter(OO_Tabular) {}
  void ReportRuns(const std::vector<Run>& runs) override {
    for (const auto& r : runs) {
      times_[r.benchmark_name()] = r.GetAdjustedRealTime();
      for (const auto& [k, c] : r.counters) counters_[r.benchmark_name() + "." + k] = c.value;
    }
    ConsoleReporter::ReportRuns(runs);
  }
  void Finalize() override {
    ConsoleReporter::Finalize();
    auto t = [&](const char* n) { return times_.count(n) ? times_[n] : 0.0; };
    const double naive = t("BM_GpcMove_NaiveOnlineSolve"), fast = t("BM_GpcMove_StaticGains");
    const double full = t("BM_FullTickPlusCanal"), canal = t("BM_CanalOnly");
    if (full > 0 && canal > 0) fmt::print("\nFull firmware tick (loop only): {:.3g} ns\n", full - canal);
    if (naive > 0 && fast > 0)
      fmt::print(
          "\nGPC move from static gains vs naive online solve (same process): {:.1f}x faster "
          "({:.3g} ns vs {:.3g} ns)\n",
          naive / fast, fast, naive);
    auto c = [&](const std::string& n) { return counters_.count(n) ? counters_[n] : 0.0; };
    const std::string pat = "BM_LimitedTick_Patterns/iterations:30", qp = "BM_LimitedTick_Qp/iterations:10",
                      clip = "BM_LimitedTick_Clip/iterations:30";
    if (c(pat + ".tick_worst_us") > 0 && c(qp + ".tick_worst_us") > 0)
      fmt::print(
          "\nControl tick with a gate on its limit (S6), worst case over the hour [us]: constraint-aware "
          "{:.3g}, "
          "clip {:.3g}, online QP {:.4g}: the constraint-aware law takes {:.3g}x the QP's worst case (mean "
          "{:.3g} "
          "vs {:.4g} us, {:.3g}x); most passes in one tick: {:.0f}\n",
          c(pat + ".tick_worst_us"), c(clip + ".tick_worst_us"), c(qp + ".tick_worst_us"),
          c(pat + ".tick_worst_us") / c(qp + ".tick_worst_us"), c(pat + ".tick_mean_us"),
          c(qp + ".tick_mean_us"), c(pat + ".tick_mean_us") / c(qp + ".tick_mean_us"),
          c(pat + ".max_passes"));
  }

 private:
  std::map<std::string, double> times_;
  std::map<std::string, double> counters_;
};

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  RatioReporter rep;
  benchmark::RunSpecifiedBenchmarks(&rep);
  benchmark::Shutdown();
  return 0;
}
