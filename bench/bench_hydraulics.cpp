// Benchmarks (figures, not assertions): the Saint-Venant plant of PAC-UPC at the node spacing and
// time step of deploy/sites/pac-upc/hydraulics.toml, against the linear Eq. 10 plant (ChainSim at
// the simulated HAL's 0.1 s fine step) in the same process, with the ratios printed at the end.
// Run: ./build/bench/acequia-bench-hydraulics
#include <benchmark/benchmark.h>
#include <fmt/format.h>

#include <cmath>
#include <map>
#include <memory>
#include <string>

#include "acequia/config/site.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/sim_hal/hydraulics_file.hpp"
#include "acequia/sim_hal/saint_venant.hpp"

using namespace acequia;

namespace {
const std::string kSite = ACEQUIA_SITE_DIR;

struct World {
  sim_hal::Hydraulics hyd = sim_hal::load_hydraulics(kSite + "/hydraulics.toml");
  control::PlantModel site = config::load_site(kSite + "/site.toml");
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
  benchmark::Shutdown();
  return 0;
}
