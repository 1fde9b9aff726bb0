#include "acequia/sim/runner.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

#include "acequia/config/toml_util.hpp"
#include "acequia/control/qp_baseline.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "acequia/sim_hal/sim_factory.hpp"

namespace acequia::sim {
using loop::ControlLoop;
using loop::Snapshot;
namespace {
using acequia::us;
}  // namespace

RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, bool keep_trace) {
  RunOptions o;
  o.keep_trace = keep_trace;
  return run_scenario(site, gains, sc, law, o);
}

RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, const RunOptions& opt) {
  const bool keep_trace = opt.keep_trace;
  check_scenario(sc, site);
  if (const std::string why = check_scenario_timing(sc, site, gains.sensor_period_s); !why.empty())
    throw config::ConfigError(sc.path + ": " + why);
  std::string err;
  const sim_hal::PlantSpec spec = sc.plant_spec(sc.site_path);
  std::unique_ptr<sim_hal::SimCanal> sim = sim_hal::make_sim_canal(site, spec, sc.sim, sc.plant_events, &err);
  if (!sim) throw config::ConfigError(sc.path + ": " + err);
  auto lp = std::make_unique<ControlLoop>();
  // The supervision allowances follow the simulated sensors (when noisier than the site declares).
  loop::LoopConfig cfg = loop::config_for_law(law);
  const loop::SensorSpec simulated{sc.sim.noise_std_m, sc.sim.quantum_m};
  loop::fit_to_sensors(&cfg.supervision, site, &simulated);
  cfg.limits = opt.limits;
  control::QpBaseline qp;
  if (opt.limits == control::LimitMode::kSolver) {
    if (!qp.init(site, gains, &err)) throw config::ConfigError(sc.path + ": the QP baseline: " + err);
    cfg.move_solver = &qp;
  }
  if (!lp->init(site, gains, *sim, cfg, &err)) throw config::ConfigError(sc.path + ": " + err);
  if (!lp->start(&err)) throw config::ConfigError(sc.path + ": " + err);

  const double h = sim->step_s();
  const double ratio = gains.sensor_period_s / h;
  const long per_sensor = std::lround(ratio);
  if (per_sensor < 1 || std::abs(ratio - static_cast<double>(per_sensor)) > 1e-9)
    throw config::ConfigError(fmt::format("{}: sensors.fine_step_s = {} must divide the sensor period {} s",
                                          sc.path, h, gains.sensor_period_s));
  const long n_steps = std::lround(sc.duration_s / h);

  RunResult res;
  res.scenario = sc.name;
  res.law = law;
  res.limits = opt.limits;
  for (int p = 0; p < site.n_pools; ++p) {
    const control::Pool& pl = site.pools[us(p)];
    if (simulated.noise_std_m > pl.sensor_noise_std_m || simulated.quantum_m > pl.sensor_quantum_m)
      res.warnings.push_back(fmt::format(
          "pool {}: the scenario's sensor (noise {} m, quantum {} m) is worse than the site declares ({} m, "
          "{} "
          "m): the supervision allowances follow the scenario, the observers were designed for the site",
          p + 1, simulated.noise_std_m, simulated.quantum_m, pl.sensor_noise_std_m, pl.sensor_quantum_m));
  }
  res.n_pools = site.n_pools;
  res.n_gates = site.n_gates;
  res.plant = sim->plant().describe();
  res.plant_kind = spec.kind;
  res.flow_scale = spec.flow_scale;
  for (int g = 0; g < site.n_gates; ++g) {
    res.initial_opening_m[us(g)] = sim->gate_position_m(g);
    res.min_opening_m[us(g)] = res.max_opening_m[us(g)] = sim->gate_position_m(g);
  }
  // Operator gate commands, in time order; "auto" gives the gate back to the run's own law (PI runs
  // have every gate in the PI mode).
  std::vector<GateCommandEvent> gc = sc.gate_commands;
  std::stable_sort(gc.begin(), gc.end(), [](const auto& a, const auto& b) { return a.t_s < b.t_s; });
  std::size_t next_gc = 0;
  const loop::Mode auto_mode = law == control::Law::kPi     ? loop::Mode::kPi
                               : law == control::Law::kHold ? loop::Mode::kHold
                                                            : loop::Mode::kAuto;
  std::vector<sim::SetpointEvent> sp = sc.setpoints;
  std::stable_sort(sp.begin(), sp.end(), [](const auto& a, const auto& b) { return a.t_s < b.t_s; });
  double t0 = sc.duration_s;
  for (const auto& e : sp) t0 = std::min(t0, e.t_s);
  for (const auto& e : sc.plant_events) t0 = std::min(t0, e.t_s);
  if (sp.empty() && sc.plant_events.empty()) t0 = 0.0;
  std::array<control::MetricsAccumulator, control::kMaxPools> acc{};
  for (int p = 0; p < site.n_pools; ++p) {
    double st = 0.0, step = 0.0;
    for (const auto& e : sp)
      if (e.pool == p) {
        st = e.t_s;
        step = e.step_m;
      }
    acc[us(p)].begin(t0, st, step, h);
  }
  std::array<double, control::kMaxPools> w_dev{};
  std::array<double, control::kMaxGates> prev_cmd{}, prev_pos{};
  for (int g = 0; g < site.n_gates; ++g) prev_cmd[us(g)] = prev_pos[us(g)] = sim->gate_position_m(g);
  std::array<control::GateWear, control::kMaxGates> wear{};
  for (int g = 0; g < site.n_gates; ++g) wear[us(g)].begin(sim->gate_position_m(g));
  std::array<double, control::kMaxPools> tail_sum{};
  long tail_n = 0;
  const double tail_from = sc.duration_s - 300.0;
  std::size_t next_sp = 0;
  if (keep_trace) res.trace.reserve(static_cast<std::size_t>(n_steps / per_sensor + 1));

  for (long k = 0; k <= n_steps; ++k) {
    const double t = static_cast<double>(k) * h;
    if (k % per_sensor == 0) {
      while (next_sp < sp.size() && sp[next_sp].t_s <= t + 1e-9) {
        const auto& e = sp[next_sp++];
        w_dev[us(e.pool)] = e.step_m;
        lp->set_setpoint_m(e.pool, site.pools[us(e.pool)].level_op_m + e.step_m);
      }
      while (next_gc < gc.size() && gc[next_gc].t_s <= t + 1e-9) {
        const auto& e = gc[next_gc++];
        loop::Command c;
        c.index = static_cast<std::int16_t>(e.gate);
        if (e.kind == GateCommandEvent::Kind::kOpening) {
          c.kind = loop::CommandKind::kManualOpening;
          c.value = e.opening_m;
        } else {
          c.kind = loop::CommandKind::kMode;
          c.mode = auto_mode;
        }
        if (!lp->submit(c))
          throw config::ConfigError(
              fmt::format("{}: gate command at t_s = {}: the loop's queue is full", sc.path, e.t_s));
      }
      lp->tick();
      const Snapshot& s = lp->snapshot();
      if (s.control_tick)
        for (int p = 0; p < site.n_pools; ++p) {
          const int g = gains.pi_gate[us(p)];
          const double c = s.gates[us(g)].command_m;
          res.max_abs_du_m[us(p)] = std::max(res.max_abs_du_m[us(p)], std::abs(c - prev_cmd[us(g)]));
          res.max_abs_u_m[us(p)] =
              std::max(res.max_abs_u_m[us(p)], std::abs(c - res.initial_opening_m[us(g)]));
        }
      if (s.control_tick)
        for (int g = 0; g < site.n_gates; ++g) prev_cmd[us(g)] = s.gates[us(g)].command_m;
      if (keep_trace) {
        TraceRow row;
        row.t_s = t;
        for (int p = 0; p < site.n_pools; ++p) {
          row.level_m[us(p)] = s.pools[us(p)].level_m;
          row.setpoint_m[us(p)] = s.pools[us(p)].setpoint_m;
          row.dist_rate_m_s[us(p)] = s.pools[us(p)].disturbance_rate_m_s;
          row.true_level_m[us(p)] = sim->true_level_m(p);
        }
        for (int g = 0; g < site.n_gates; ++g) {
          row.command_m[us(g)] = s.gates[us(g)].command_m;
          row.position_m[us(g)] = sim->gate_position_m(g);
          row.mode[us(g)] = loop::gate_label(s.gates[us(g)], s.auto_law);
        }
        res.trace.push_back(row);
      }
    }
    for (int p = 0; p < site.n_pools; ++p) {
      const double y = sim->true_level_m(p) - site.pools[us(p)].level_op_m;
      acc[us(p)].add(t, y, w_dev[us(p)]);
      if (t >= tail_from) tail_sum[us(p)] += std::abs(y - w_dev[us(p)]);
    }
    if (t >= tail_from) ++tail_n;
    for (int g = 0; g < site.n_gates; ++g) {
      const double pos = sim->gate_position_m(g);
      res.max_gate_speed_m_s[us(g)] =
          std::max(res.max_gate_speed_m_s[us(g)], std::abs(pos - prev_pos[us(g)]) / h);
      res.max_gate_excursion_m[us(g)] =
          std::max(res.max_gate_excursion_m[us(g)], std::abs(pos - res.initial_opening_m[us(g)]));
      res.min_opening_m[us(g)] = std::min(res.min_opening_m[us(g)], pos);
      res.max_opening_m[us(g)] = std::max(res.max_opening_m[us(g)], pos);
      prev_pos[us(g)] = pos;
      wear[us(g)].add(pos);
    }
    if (k < n_steps) {
      sim->advance();
      if (const char* why = sim->fatal_error())
        throw PlantFailure(fmt::format("{}: the {} plant stopped the run ({}, {}): {}", sc.path,
                                       sim_hal::plant_kind_name(spec.kind), sc.name, control::law_name(law),
                                       why));
    }
  }
  for (int g = 0; g < site.n_gates; ++g) {
    res.gate_travel_m_per_h[us(g)] = wear[us(g)].travel_m() * 3600.0 / sc.duration_s;
    res.gate_reversals[us(g)] = wear[us(g)].reversals();
  }
  if (opt.limits == control::LimitMode::kSolver) res.qp_iterations_max = qp.stats().max_iterations;
  res.plant_notices = sim->plant().notices();
  if (res.plant_notices > 0) res.last_notice = sim->plant().notice();
  for (int p = 0; p < site.n_pools; ++p) {
    res.metrics[us(p)] = acc[us(p)].finish(sc.duration_s);
    res.final_abs_dev_m[us(p)] = tail_n > 0 ? tail_sum[us(p)] / static_cast<double>(tail_n) : 0.0;
  }
  return res;
}

}  // namespace acequia::sim
