// Benchmarks (figures, not assertions): the Saint-Venant plant of PAC-UPC at the node spacing and
// time step of deploy/sites/pac-upc/hydraulics.toml, against the linear Eq. 10 plant (ChainSim at
// the simulated HAL's 0.1 s fine step) in the same process, with the ratios printed at the end; and
// one sensor period (1 s: read, write, ten fine steps) of the simulated HAL over either plant.
// Run: ./build/bench/acequia-bench-hydraulics
#include <benchmark/benchmark.h>
#include <fmt/format.h>

#include <cmath>
#include <map>
#include <memory>
#include <string>

#include "acequia/formats/site.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/formats/hydraulics_file.hpp"
#include "acequia/sim_hal/plant.hpp"
#include "acequia/sim_hal/saint_venant.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

using namespace acequia;

namespace {
const std::string kSite = ACEQUIA_SITE_DIR;

struct World {
  sim_hal::Hydraulics hyd = formats::load_hydraulics(kSite + "/hydraulics.toml");
  control::PlantModel site = formats::load_site(kSite + "/site.toml");
};
World& world() {
  static World w;
  return w;
}

// Gate openings of an S1-like move: gate 1 opening and gate 2 closing at 1.5 mm/s over 30 s, then
// back, repeating every 10 minutes, so that Newton does the work of a moving canal (not of a steady
// one, which converges in one iteration).
void moving_gates(double t, double* open) {
  const double ph = std::fmod(t, 600.0);
  const double d = ph < 300.0 ? std::min(ph, 30.0) : std::max(0.0, 330.0 - ph);
  open[0] = 0.30 + 0.0015 * d;
  open[1] = 0.30 - 0.0015 * d;
  open[2] = 0.30;
}
}  // namespace

// One plant step of the Saint-Venant plant (dt = the file's dt_s).
static void BM_SaintVenant_PacUpc_Step(benchmark::State& st) {
  const World& w = world();
  auto sv = std::make_unique<sim_hal::SaintVenant>();
  std::string err;
  if (!sv->configure(w.hyd, &err) || !sv->init_steady(w.hyd.operating.gate_opening_m.data(), nullptr, &err)) {
    st.SkipWithError(err.c_str());
    return;
  }
  double open[3];
  const long it0 = sv->total_iterations();
  long steps = 0;
  for (auto _ : st) {
    moving_gates(sv->time_s(), open);
    if (!sv->step(open, nullptr)) {
      st.SkipWithError(sv->error());
      break;
    }
    ++steps;
    benchmark::DoNotOptimize(sv->level_m(0));
  }
  const double dt = sv->dt_s();
  const double nodes = sv->n_nodes_total();
  st.counters["x_realtime"] = benchmark::Counter(dt, benchmark::Counter::kIsIterationInvariantRate);
  st.counters["s_per_node_step"] =
      benchmark::Counter(nodes, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
  st.counters["newton_per_step"] =
      steps > 0 ? static_cast<double>(sv->total_iterations() - it0) / static_cast<double>(steps) : 0.0;
  st.counters["nodes"] = nodes;
  st.counters["dt_s"] = dt;
}
BENCHMARK(BM_SaintVenant_PacUpc_Step);

// The steady canal (the common case between moves): one confirming Newton iteration a step.
static void BM_SaintVenant_PacUpc_StepSteady(benchmark::State& st) {
  const World& w = world();
  auto sv = std::make_unique<sim_hal::SaintVenant>();
  std::string err;
  if (!sv->configure(w.hyd, &err) || !sv->init_steady(w.hyd.operating.gate_opening_m.data(), nullptr, &err)) {
    st.SkipWithError(err.c_str());
    return;
  }
  for (auto _ : st) {
    if (!sv->step(w.hyd.operating.gate_opening_m.data(), nullptr)) {
      st.SkipWithError(sv->error());
      break;
    }
    benchmark::DoNotOptimize(sv->level_m(0));
  }
  st.counters["x_realtime"] = benchmark::Counter(sv->dt_s(), benchmark::Counter::kIsIterationInvariantRate);
  st.counters["s_per_node_step"] = benchmark::Counter(
      sv->n_nodes_total(), benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_SaintVenant_PacUpc_StepSteady);

// The baseline: one 0.1 s step of the linear Eq. 10 plant the simulated HAL runs today.
static void BM_ChainSim_Eq10_Step(benchmark::State& st) {
  const World& w = world();
  auto sim = std::make_unique<control::ChainSim>();
  std::string err;
  const double h = 0.1;
  if (!sim->configure(w.site, h, &err)) {
    st.SkipWithError(err.c_str());
    return;
  }
  double open[8] = {0.30, 0.30, 0.30}, off[8] = {};
  sim->reset_at_rest(open);
  double t = 0.0;
  for (auto _ : st) {
    moving_gates(t, open);
    for (int g = 0; g < 3; ++g) open[g] -= 0.30;  // the linear plant works in deviations
    sim->step(open, off);
    t += h;
    benchmark::DoNotOptimize(sim->level(0));
  }
  st.counters["x_realtime"] = benchmark::Counter(h, benchmark::Counter::kIsIterationInvariantRate);
  st.counters["dt_s"] = h;
}
BENCHMARK(BM_ChainSim_Eq10_Step);

// One sensor period of the simulated HAL (SimCanal) over each plant: read the sensors, write the
// commands (gates moving as above), ten 0.1 s fine steps (motors; the linear plant each step, the
// Saint-Venant plant once at its 1 s dt). Arg 0: linear, 1: saint-venant.
static void BM_SimCanal_SensorPeriod(benchmark::State& st) {
  const World& w = world();
  const auto kind = st.range(0) == 0 ? sim_hal::PlantKind::kLinear : sim_hal::PlantKind::kSaintVenant;
  std::string err;
  auto plant = sim_hal::make_plant(kind, w.site, &w.hyd, {}, &err);
  auto canal = std::make_unique<sim_hal::SimCanal>();
  if (!plant || !canal->configure(w.site, std::move(plant), {}, {}, &err)) {
    st.SkipWithError(err.c_str());
    return;
  }
  hal::InputFrame in;
  hal::OutputFrame out;
  double open[3];
  for (auto _ : st) {
    benchmark::DoNotOptimize(canal->read_inputs(in));
    moving_gates(canal->time_s() + 1.0, open);
    for (int g = 0; g < 3; ++g) out.gates[static_cast<std::size_t>(g)] = {open[g], true};
    benchmark::DoNotOptimize(canal->write_outputs(out));
    for (int k = 0; k < 10; ++k) canal->advance();
    if (canal->fatal_error() != nullptr) {
      st.SkipWithError(canal->fatal_error());
      break;
    }
  }
  st.SetLabel(sim_hal::plant_kind_name(kind));
  st.counters["x_realtime"] = benchmark::Counter(1.0, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_SimCanal_SensorPeriod)->Arg(0)->Arg(1);

namespace {
// Keeps each run's CPU time per iteration (the counters' basis too: on a shared machine wall time
// also counts other processes) so main() can print the ratios.
class RatioReporter : public benchmark::ConsoleReporter {
 public:
  std::map<std::string, double> ns_per_iter;
  void ReportRuns(const std::vector<Run>& runs) override {
    for (const Run& r : runs)
      if (r.iterations > 0)
        ns_per_iter[r.benchmark_name()] =
            r.GetAdjustedCPUTime() * 1e9 / benchmark::GetTimeUnitMultiplier(r.time_unit);
    ConsoleReporter::ReportRuns(runs);
  }
};
}  // namespace

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  RatioReporter rep;
  benchmark::RunSpecifiedBenchmarks(&rep);
  const auto get = [&](const char* n) {
    const auto it = rep.ns_per_iter.find(n);
    return it == rep.ns_per_iter.end() ? 0.0 : it->second;
  };
  const double sv = get("BM_SaintVenant_PacUpc_Step"), sv_steady = get("BM_SaintVenant_PacUpc_StepSteady"),
               lin = get("BM_ChainSim_Eq10_Step");
  const double dt = world().hyd.solver.dt_s;
  if (sv > 0.0 && lin > 0.0) {
    fmt::print(
        "\n(CPU time)\nSaint-Venant step (moving gates): {:.1f} us per {} s step = {:.0f}x real time\n",
        sv / 1e3, dt, dt * 1e9 / sv);
    if (sv_steady > 0.0)
      fmt::print("Saint-Venant step (steady):       {:.1f} us = {:.0f}x real time\n", sv_steady / 1e3,
                 dt * 1e9 / sv_steady);
    fmt::print("Linear Eq. 10 step (ChainSim):    {:.3f} us per 0.1 s step = {:.0f}x real time\n", lin / 1e3,
               0.1e9 / lin);
    fmt::print("ratio per step: {:.0f}; per simulated second: {:.1f} (Saint-Venant / linear)\n", sv / lin,
               (sv / dt) / (lin / 0.1));
  }
  const double hal_lin = get("BM_SimCanal_SensorPeriod/0"), hal_sv = get("BM_SimCanal_SensorPeriod/1");
  if (hal_lin > 0.0 && hal_sv > 0.0)
    fmt::print(
        "Simulated HAL, one 1 s sensor period (read, write, 10 fine steps): linear {:.2f} us = {:.0f}x real "
        "time, saint-venant {:.1f} us = {:.0f}x real time ({:.0f}x the linear)\n",
        hal_lin / 1e3, 1e9 / hal_lin, hal_sv / 1e3, 1e9 / hal_sv, hal_sv / hal_lin);
  benchmark::Shutdown();
  return 0;
}
