// The cost of durability: one save of the persisted state (runtime::write_state: the text, a
// temporary file, fsync, rename, fsync of the directory), against the same text written without any
// sync in the same process (the baseline), on the folder given by ACEQUIA_BENCH_STATE_DIR (default:
// the system's temporary folder; point it at the disk the controller will use). Figures in
// docs/BENCHMARKS.md; the ratio is printed.
#include <benchmark/benchmark.h>
#include <fcntl.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "acequia/runtime/state_file.hpp"

namespace {
std::string dir() {
  const char* d = std::getenv("ACEQUIA_BENCH_STATE_DIR");
  const auto p = std::filesystem::path(d != nullptr ? d : std::filesystem::temp_directory_path().string()) /
                 "acequia-bench-state";
  std::filesystem::create_directories(p);
  return p.string();
}

acequia::runtime::PersistedState sample() {
  acequia::runtime::PersistedState st;
  st.config_hash = std::string(64, 'a');
  st.n_pools = 3;
  st.n_gates = 3;
  for (int i = 0; i < 3; ++i) {
    st.setpoint_m[static_cast<std::size_t>(i)] = 0.8;
    st.target_m[static_cast<std::size_t>(i)] = 0.8;
    st.manual_m[static_cast<std::size_t>(i)] = 0.3;
    st.last_opening_m[static_cast<std::size_t>(i)] = 0.3;
  }
  return st;
}

double g_sync_ns = 0.0, g_nosync_ns = 0.0;

void BM_StateSave_Durable(benchmark::State& state) {
  const std::string path = dir() + "/state.toml";
  auto st = sample();
  std::string err;
  for (auto _ : state) {
    ++st.seq;
    if (!acequia::runtime::write_state(path, st, &err)) state.SkipWithError(err.c_str());
  }
}

void BM_StateSave_NoSyncBaseline(benchmark::State& state) {
  const std::string path = dir() + "/state-nosync.toml";
  auto st = sample();
  for (auto _ : state) {
    ++st.seq;
    const std::string text = acequia::runtime::state_to_text(st);
    const int fd = ::open((path + ".tmp").c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0640);
    if (fd < 0 || ::write(fd, text.data(), text.size()) != static_cast<ssize_t>(text.size())) {
      state.SkipWithError("write");
      break;
    }
    ::close(fd);
    std::rename((path + ".tmp").c_str(), path.c_str());
  }
}
}  // namespace

BENCHMARK(BM_StateSave_Durable)->Unit(benchmark::kMicrosecond)->MinTime(2.0);
BENCHMARK(BM_StateSave_NoSyncBaseline)->Unit(benchmark::kMicrosecond)->MinTime(1.0);

// The ratio of the two, from this run (a reporter that remembers both).
class RatioReporter : public benchmark::ConsoleReporter {
 public:
  void ReportRuns(const std::vector<Run>& runs) override {
    for (const auto& r : runs) {
      const double ns = r.GetAdjustedRealTime() * (r.time_unit == benchmark::kMicrosecond ? 1e3 : 1.0);
      if (r.benchmark_name().find("Durable") != std::string::npos) g_sync_ns = ns;
      if (r.benchmark_name().find("NoSync") != std::string::npos) g_nosync_ns = ns;
    }
    ConsoleReporter::ReportRuns(runs);
  }
};

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  RatioReporter rep;
  benchmark::RunSpecifiedBenchmarks(&rep);
  if (g_sync_ns > 0.0 && g_nosync_ns > 0.0)
    std::printf("durable save / unsynced write of the same state, same process: %.1fx (%.0f us vs %.1f us), in %s\n",
                g_sync_ns / g_nosync_ns, g_sync_ns * 1e-3, g_nosync_ns * 1e-3, dir().c_str());
  benchmark::Shutdown();
  return 0;
}
