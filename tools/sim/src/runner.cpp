#include "acequia/sim/runner.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

#include "acequia/formats/toml_util.hpp"
#include "acequia/offline/qp_baseline.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/virtual_time.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "acequia/formats/sim_setup.hpp"

namespace acequia::sim {
using formats::GateCommandEvent;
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

namespace {
// One scenario run: the set-up, the hooks of the one virtual-time loop (loop::run_virtual_time), and
// the result. The metrics are taken on every fine step of the plant (its true levels), the trace
// and the command metrics on every tick.
class ScenarioRun {
 public:
  ScenarioRun(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc, control::Law law,
              const RunOptions& opt)
      : site_(site), gains_(gains), sc_(sc), law_(law), opt_(opt) {}
  void set_up();
  RunResult run();

 private:
  void apply_events(double t);
  void after_tick(double t);
  void on_step(double t);
  void finish();
  const control::PlantModel& site_;
  const control::Gains& gains_;
  const Scenario& sc_;
  control::Law law_;
  RunOptions opt_;
  formats::PlantSpec spec_;
  std::unique_ptr<sim_hal::SimCanal> sim_;
  std::unique_ptr<ControlLoop> lp_;
  control::QpBaseline qp_;
  double h_ = 0.1;
  long per_sensor_ = 1, n_steps_ = 0;
  RunResult res_;
  std::vector<GateCommandEvent> gc_;
  std::vector<formats::SetpointEvent> sp_;
  std::size_t next_gc_ = 0, next_sp_ = 0;
  loop::Mode auto_mode_ = loop::Mode::kAuto;
  std::array<control::MetricsAccumulator, control::kMaxPools> acc_{};
  std::array<double, control::kMaxPools> w_dev_{}, tail_sum_{};
  std::array<double, control::kMaxGates> prev_cmd_{}, prev_pos_{};
  std::array<control::GateWear, control::kMaxGates> wear_{};
  long tail_n_ = 0;
  double tail_from_ = 0.0;
};

void ScenarioRun::set_up() {
  check_scenario(sc_, site_);
  if (const std::string why = check_scenario_timing(sc_, site_, gains_.sensor_period_s); !why.empty())
    throw formats::ConfigError(sc_.path + ": " + why);
  std::string err;
  spec_ = sc_.plant_spec(sc_.site_path);
  sim_ = formats::make_sim_canal(site_, spec_, sc_.sim, sc_.plant_events, &err);
  if (!sim_) throw formats::ConfigError(sc_.path + ": " + err);
  lp_ = std::make_unique<ControlLoop>();
  // The supervision allowances follow the simulated sensors (when noisier than the site declares).
  loop::LoopConfig cfg = loop::config_for_law(law_);
  const loop::SensorSpec simulated{sc_.sim.noise_std_m, sc_.sim.quantum_m};
  cfg.has_actual_sensor = true;
  cfg.actual_sensor = simulated;
  cfg.limits = opt_.limits;
  if (opt_.limits == control::LimitMode::kSolver) {
    if (!qp_.init(site_, gains_, &err)) throw formats::ConfigError(sc_.path + ": the QP baseline: " + err);
    cfg.move_solver = &qp_;
  }
  if (!lp_->init(site_, gains_, *sim_, cfg, &err)) throw formats::ConfigError(sc_.path + ": " + err);
  if (!lp_->start(&err)) throw formats::ConfigError(sc_.path + ": " + err);

  h_ = sim_->step_s();
  const double ratio = gains_.sensor_period_s / h_;
  per_sensor_ = std::lround(ratio);
  if (per_sensor_ < 1 || std::abs(ratio - static_cast<double>(per_sensor_)) > 1e-9)
    throw formats::ConfigError(fmt::format("{}: sensors.fine_step_s = {} must divide the sensor period {} s",
                                          sc_.path, h_, gains_.sensor_period_s));
  n_steps_ = std::lround(sc_.duration_s / h_);

  res_.scenario = sc_.name;
  res_.law = law_;
  res_.limits = opt_.limits;
  for (int p = 0; p < site_.n_pools; ++p) {
    const control::Pool& pl = site_.pools[us(p)];
    if (simulated.noise_std_m > pl.sensor_noise_std_m || simulated.quantum_m > pl.sensor_quantum_m)
      res_.warnings.push_back(fmt::format(
          "pool {}: the scenario's sensor (noise {} m, quantum {} m) is worse than the site declares ({} m, "
          "{} "
          "m): the supervision allowances follow the scenario, the observers were designed for the site",
          p + 1, simulated.noise_std_m, simulated.quantum_m, pl.sensor_noise_std_m, pl.sensor_quantum_m));
  }
  res_.n_pools = site_.n_pools;
  res_.n_gates = site_.n_gates;
  res_.plant = sim_->plant().describe();
  res_.plant_kind = spec_.kind;
  res_.flow_scale = spec_.flow_scale;
  for (int g = 0; g < site_.n_gates; ++g) {
    res_.initial_opening_m[us(g)] = sim_->gate_position_m(g);
    res_.min_opening_m[us(g)] = res_.max_opening_m[us(g)] = sim_->gate_position_m(g);
  }
  // Operator gate commands, in time order; "auto" gives the gate back to the run's own law (PI runs
  // have every gate in the PI mode).
  gc_ = sc_.gate_commands;
  std::stable_sort(gc_.begin(), gc_.end(), [](const auto& a, const auto& b) { return a.t_s < b.t_s; });
  auto_mode_ = law_ == control::Law::kPi     ? loop::Mode::kPi
               : law_ == control::Law::kHold ? loop::Mode::kHold
                                             : loop::Mode::kAuto;
  sp_ = sc_.setpoints;
  std::stable_sort(sp_.begin(), sp_.end(), [](const auto& a, const auto& b) { return a.t_s < b.t_s; });
  double t0 = sc_.duration_s;
  for (const auto& e : sp_) t0 = std::min(t0, e.t_s);
  for (const auto& e : sc_.plant_events) t0 = std::min(t0, e.t_s);
  if (sp_.empty() && sc_.plant_events.empty()) t0 = 0.0;
  for (int p = 0; p < site_.n_pools; ++p) {
    double st = 0.0, step = 0.0;
    for (const auto& e : sp_)
      if (e.pool == p) {
        st = e.t_s;
        step = e.step_m;
      }
    acc_[us(p)].begin(t0, st, step, h_);
  }
  for (int g = 0; g < site_.n_gates; ++g) prev_cmd_[us(g)] = prev_pos_[us(g)] = sim_->gate_position_m(g);
  for (int g = 0; g < site_.n_gates; ++g) wear_[us(g)].begin(sim_->gate_position_m(g));
  tail_from_ = sc_.duration_s - 300.0;
  if (opt_.keep_trace) res_.trace.reserve(static_cast<std::size_t>(n_steps_ / per_sensor_ + 1));
}

// The scenario's setpoint steps and gate commands due at this tick.
void ScenarioRun::apply_events(double t) {
  while (next_sp_ < sp_.size() && sp_[next_sp_].t_s <= t + 1e-9) {
    const auto& e = sp_[next_sp_++];
    w_dev_[us(e.pool)] = e.step_m;
    lp_->set_setpoint_m(e.pool, site_.pools[us(e.pool)].level_op_m + e.step_m);
  }
  while (next_gc_ < gc_.size() && gc_[next_gc_].t_s <= t + 1e-9) {
    const auto& e = gc_[next_gc_++];
    loop::Command c;
    c.index = static_cast<std::int16_t>(e.gate);
    if (e.kind == GateCommandEvent::Kind::kOpening) {
      c.kind = loop::CommandKind::kManualOpening;
      c.value = e.opening_m;
    } else {
      c.kind = loop::CommandKind::kMode;
      c.mode = auto_mode_;
    }
    if (!lp_->submit(c))
      throw formats::ConfigError(
          fmt::format("{}: gate command at t_s = {}: the loop's queue is full", sc_.path, e.t_s));
  }
}

void ScenarioRun::after_tick(double t) {
  const Snapshot& s = lp_->snapshot();
  if (s.control_tick) {
    for (int p = 0; p < site_.n_pools; ++p) {
      const int g = gains_.pi_gate[us(p)];
      const double c = s.gates[us(g)].command_m;
      res_.max_abs_du_m[us(p)] = std::max(res_.max_abs_du_m[us(p)], std::abs(c - prev_cmd_[us(g)]));
      res_.max_abs_u_m[us(p)] = std::max(res_.max_abs_u_m[us(p)], std::abs(c - res_.initial_opening_m[us(g)]));
    }
    for (int g = 0; g < site_.n_gates; ++g) prev_cmd_[us(g)] = s.gates[us(g)].command_m;
  }
  if (!opt_.keep_trace) return;
  TraceRow row;
  row.t_s = t;
  for (int p = 0; p < site_.n_pools; ++p) {
    row.level_m[us(p)] = s.pools[us(p)].level_m;
    row.setpoint_m[us(p)] = s.pools[us(p)].setpoint_m;
    row.dist_rate_m_s[us(p)] = s.pools[us(p)].disturbance_rate_m_s;
    row.true_level_m[us(p)] = sim_->true_level_m(p);
  }
  for (int g = 0; g < site_.n_gates; ++g) {
    row.command_m[us(g)] = s.gates[us(g)].command_m;
    row.position_m[us(g)] = sim_->gate_position_m(g);
    row.mode[us(g)] = loop::gate_label(s.gates[us(g)], s.auto_law);
  }
  res_.trace.push_back(row);
}

// Every fine step: the true levels and openings.
void ScenarioRun::on_step(double t) {
  for (int p = 0; p < site_.n_pools; ++p) {
    const double y = sim_->true_level_m(p) - site_.pools[us(p)].level_op_m;
    acc_[us(p)].add(t, y, w_dev_[us(p)]);
    if (t >= tail_from_) tail_sum_[us(p)] += std::abs(y - w_dev_[us(p)]);
  }
  if (t >= tail_from_) ++tail_n_;
  for (int g = 0; g < site_.n_gates; ++g) {
    const double pos = sim_->gate_position_m(g);
    res_.max_gate_speed_m_s[us(g)] = std::max(res_.max_gate_speed_m_s[us(g)], std::abs(pos - prev_pos_[us(g)]) / h_);
    res_.max_gate_excursion_m[us(g)] =
        std::max(res_.max_gate_excursion_m[us(g)], std::abs(pos - res_.initial_opening_m[us(g)]));
    res_.min_opening_m[us(g)] = std::min(res_.min_opening_m[us(g)], pos);
    res_.max_opening_m[us(g)] = std::max(res_.max_opening_m[us(g)], pos);
    prev_pos_[us(g)] = pos;
    wear_[us(g)].add(pos);
  }
}

void ScenarioRun::finish() {
  for (int g = 0; g < site_.n_gates; ++g) {
    res_.gate_travel_m_per_h[us(g)] = wear_[us(g)].travel_m() * 3600.0 / sc_.duration_s;
    res_.gate_reversals[us(g)] = wear_[us(g)].reversals();
  }
  if (opt_.limits == control::LimitMode::kSolver) res_.qp_iterations_max = qp_.stats().max_iterations;
  res_.plant_notices = sim_->plant().notices();
  if (res_.plant_notices > 0) res_.last_notice = sim_->plant().notice();
  for (int p = 0; p < site_.n_pools; ++p) {
    res_.metrics[us(p)] = acc_[us(p)].finish(sc_.duration_s);
    res_.final_abs_dev_m[us(p)] = tail_n_ > 0 ? tail_sum_[us(p)] / static_cast<double>(tail_n_) : 0.0;
  }
}

RunResult ScenarioRun::run() {
  set_up();
  loop::VirtualTimeHooks hooks;
  hooks.before_tick = [this](long k) {
    apply_events(static_cast<double>(k) * h_);
    return true;
  };
  hooks.after_tick = [this](long k) {
    after_tick(static_cast<double>(k) * h_);
    return true;
  };
  hooks.on_step = [this](long k) { on_step(static_cast<double>(k) * h_); };
  const loop::VirtualTimeResult r = loop::run_virtual_time(*lp_, *sim_, *sim_, n_steps_, per_sensor_, hooks);
  if (r.fatal != nullptr)
    throw PlantFailure(fmt::format("{}: the {} plant stopped the run ({}, {}): {}", sc_.path,
                                   sim_hal::plant_kind_name(spec_.kind), sc_.name, control::law_name(law_), r.fatal));
  finish();
  return std::move(res_);
}
}  // namespace

RunResult run_scenario(const control::PlantModel& site, const control::Gains& gains, const Scenario& sc,
                       control::Law law, const RunOptions& opt) {
  ScenarioRun run(site, gains, sc, law, opt);
  return run.run();
}

}  // namespace acequia::sim
