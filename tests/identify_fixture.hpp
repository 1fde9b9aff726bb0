#pragma once
// Step-test data from a linear plant for the identification tests and the CLI test's trace generator:
// ChainSim at a fine step (0.1 s), each gate driven by a rate-limited motor the way sim_hal's SimCanal
// drives it (the plant sees the opening held over each fine step), levels and openings sampled at the
// sensor period with Gaussian sensor noise on the levels.
#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "acequia/control/chain_sim.hpp"
#include "acequia/offline/identify.hpp"

namespace acequia::test {

struct GateStep {
  int gate = 0;  // 0-based
  double t_on_s = 0.0;
  double t_off_s = 0.0;  // back to the operating opening
  double step_m = 0.0;
};

// Each gate in turn: +step at t0 + i (hold + rest), held `hold_s`, then back and `rest_s` of rest.
inline std::vector<GateStep> steps_in_turn(int n_gates, double t0_s, double hold_s, double rest_s,
                                           double step_m) {
  std::vector<GateStep> v;
  for (int g = 0; g < n_gates; ++g) {
    const double on = t0_s + g * (hold_s + rest_s);
    v.push_back(GateStep{g, on, on + hold_s, step_m});
  }
  return v;
}

inline control::StepRecord generate_step_test(const control::PlantModel& plant,
                                              const std::vector<GateStep>& plan, double duration_s,
                                              double noise_m, std::uint64_t seed, double fine_s = 0.1,
                                              double period_s = 1.0) {
  control::ChainSim sim;
  std::string err;
  if (!sim.configure(plant, fine_s, &err)) throw std::runtime_error(err);
  const int np = plant.n_pools, ng = plant.n_gates;
  const long per = std::lround(period_s / fine_s);
  const long steps = std::lround(duration_s / fine_s);
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> noise(0.0, 1.0);
  control::StepRecord r;
  r.source = "generated";
  r.controller = "open-loop";
  r.level_m.assign(static_cast<std::size_t>(np), {});
  r.opening_m.assign(static_cast<std::size_t>(ng), {});
  for (int p = 0; p < np; ++p) r.level_names.push_back(fmt::format("h{}_m", p + 1));
  for (int g = 0; g < ng; ++g) r.opening_names.push_back(fmt::format("u{}_pos_m", g + 1));
  std::vector<double> pos(static_cast<std::size_t>(ng)), u(static_cast<std::size_t>(ng));
  for (int g = 0; g < ng; ++g)
    pos[static_cast<std::size_t>(g)] = plant.gates[static_cast<std::size_t>(g)].opening_op_m;
  for (long k = 0; k <= steps; ++k) {
    const double t = static_cast<double>(k) * fine_s;
    if (k % per == 0) {
      r.t_s.push_back(t);
      for (int p = 0; p < np; ++p)
        r.level_m[static_cast<std::size_t>(p)].push_back(plant.pools[static_cast<std::size_t>(p)].level_op_m +
                                                         sim.level(p) + noise_m * noise(rng));
      for (int g = 0; g < ng; ++g)
        r.opening_m[static_cast<std::size_t>(g)].push_back(pos[static_cast<std::size_t>(g)]);
    }
    for (int g = 0; g < ng; ++g) {
      const auto i = static_cast<std::size_t>(g);
      const control::Gate& gt = plant.gates[i];
      double target = gt.opening_op_m;
      for (const auto& s : plan)
        if (s.gate == g && t >= s.t_on_s - 1e-9 && t < s.t_off_s - 1e-9) target += s.step_m;
      u[i] = pos[i] - gt.opening_op_m;
      const double lim = gt.max_rate_m_s * fine_s;
      pos[i] += std::clamp(target - pos[i], -lim, lim);
    }
    sim.step(u.data(), nullptr);
  }
  return r;
}

// acequia-sim's trace layout (per pool p: h, w, u_cmd, u_pos, d_est, mode), one block per record.
inline std::string trace_csv(const std::vector<control::StepRecord>& recs, int n_pools) {
  std::string s = "controller,t_s";
  for (int p = 1; p <= n_pools; ++p)
    s += fmt::format(",h{0}_m,w{0}_m,u{0}_cmd_m,u{0}_pos_m,d{0}_est_m_s,mode{0}", p);
  s += "\n";
  for (const auto& r : recs)
    for (std::size_t k = 0; k < r.t_s.size(); ++k) {
      s += fmt::format("{},{:.1f}", r.controller, r.t_s[k]);
      for (int p = 0; p < n_pools; ++p) {
        const auto i = static_cast<std::size_t>(p);
        const double h = r.level_m[i][k], u = r.opening_m[i][k];
        s += fmt::format(",{:.6f},{:.6f},{:.6f},{:.6f},{:.6g},{}", h, 0.8, u, u, 0.0, "manual");
      }
      s += "\n";
    }
  return s;
}

}  // namespace acequia::test
