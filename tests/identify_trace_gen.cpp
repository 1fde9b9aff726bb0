// Writes a step-test trace of the site's linear model in acequia-sim's format for the CLI tests of
// acequia-identify: rows of a closed-loop controller first (to be skipped by --controller), then the
// open-loop steps (each gate in turn, +2 cm / +5 cm on the last gate, 1 mm noise).
#include <fmt/format.h>

#include <cstdio>
#include <cstdlib>
#include <fstream>

#include "acequia/formats/site.hpp"
#include "acequia/offline/identify.hpp"
#include "identify_fixture.hpp"

using namespace acequia;

static int run(int argc, char** argv) {
  if (argc < 3) {
    std::fprintf(stderr, "usage: identify_trace_gen SITE.toml OUT.csv [SEED]\n");
    return 2;
  }
  const control::PlantModel site = formats::load_site(argv[1]);
  const auto seed = argc > 3 ? static_cast<std::uint64_t>(std::strtoull(argv[3], nullptr, 10)) : 42u;
  auto plan = test::steps_in_turn(site.n_gates, 100.0, 1200.0, 1200.0, 0.02);
  plan.back().step_m = 0.05;
  const double duration = 100.0 + 2400.0 * site.n_gates;
  control::StepRecord other = test::generate_step_test(site, {}, 600.0, 0.001, seed + 1);
  other.controller = "gpc+gpi";
  control::StepRecord steps = test::generate_step_test(site, plan, duration, 0.001, seed);
  steps.controller = "open-loop";
  std::ofstream(argv[2]) << test::trace_csv({other, steps}, site.n_pools);
  std::printf("wrote %s\n", argv[2]);
  return 0;
}

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "identify_trace_gen: %s\n", e.what());
    return 1;
  }
}
