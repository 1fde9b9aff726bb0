// Soak test in virtual time: the PAC-UPC canal (linear Eq. 10 plant, noisy and quantised sensors)
// under GPC+GPI for ACEQUIA_SOAK_DAYS simulated days (default 30) with random offtakes, setpoint
// changes, operator commands (through the operator socket's own parser) and injected sensor and
// gate faults, each followed by a re-arm. It asserts what an operator would check after a month:
//   - nothing non-finite anywhere in the loop's snapshot, and no bad value written to a gate;
//   - every true level within +-2 cm of its setpoint except during the declared fault and manual
//     windows (the episode itself and a recovery time after it);
//   - every re-arm after a cleared fault answered ok, nothing latched at the end;
//   - no event lost (the events ring drained as the firmware's logger does), and no growth of the
//     heap in use between the first day and the last.
// The firmware-level variant (files, RSS, the real process at a time scale) is tests/soak_firmware.py;
// docs/SAFETY.md has the figures of both and how to run the long wall-clock one.
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <malloc.h>
#include "acequia/control/index.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <string>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/supervisor.hpp"
#include "acequia/runtime/operator_command.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "test_util.hpp"

using namespace acequia;
using sim_hal::EventKind;

namespace {
using acequia::us;

double env_or(const char* name, double dflt) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return dflt;
  char* end = nullptr;
  const double d = std::strtod(v, &end);
  return end != v && *end == '\0' && std::isfinite(d) && d > 0 ? d : dflt;
}

bool snapshot_finite(const loop::Snapshot& s) {
  for (int p = 0; p < s.n_pools; ++p) {
    const auto& q = s.pools[us(p)];
    for (double v : {q.level_m, q.setpoint_m, q.target_m, q.residual_m, q.disturbance_rate_m_s, q.age_s})
      if (!std::isfinite(v)) return false;
  }
  for (int g = 0; g < s.n_gates; ++g) {
    const auto& q = s.gates[us(g)];
    for (double v : {q.command_m, q.position_m, q.manual_m})
      if (!std::isfinite(v)) return false;
  }
  return std::isfinite(s.timing.max_tick_s);
}

// One episode: something happens at t0, lasts `dur` seconds, then is undone; `declared` says
// whether the +-2 cm band is waived from t0 until the recovery after it.
enum class Episode { kOfftake, kSetpoint, kManual, kSensorFault, kGateFault, kAck };
}  // namespace

TEST(Soak, MonthOfRandomOperationInVirtualTime) {
  const double days = env_or("ACEQUIA_SOAK_DAYS", 30.0);
  const auto seed = static_cast<std::uint64_t>(env_or("ACEQUIA_SOAK_SEED", 20261216.0));
  const control::PlantModel site = formats::load_site(test::site_path());
  const auto gains = formats::load_gains(test::site_file("gains.toml"), site);

  sim_hal::SimSettings st;
  st.noise_std_m = env_or("ACEQUIA_SOAK_NOISE_M", 0.001);
  st.quantum_m = env_or("ACEQUIA_SOAK_QUANTUM_M", 0.001);
  st.seed = seed;
  sim_hal::SimCanal sim;
  std::string err;
  ASSERT_TRUE(sim.configure(site, st, {}, &err)) << err;
  loop::LoopConfig cfg = loop::config_for_law(control::Law::kGpcGpi);
  cfg.has_actual_sensor = true;  // the supervision allowances follow the simulated sensors
  cfg.actual_sensor = {st.noise_std_m, st.quantum_m};
  auto lp = std::make_unique<loop::ControlLoop>();
  ASSERT_TRUE(lp->init(site, *gains, sim, cfg, &err)) << err;
  ASSERT_TRUE(lp->start(sim.time_ns(), &err)) << err;

  const int n_pools = site.n_pools, n_gates = site.n_gates;
  const double sensor_s = gains->sensor_period_s;
  const long fine_per_tick = std::lround(sensor_s / sim.step_s());
  const double horizon_s = days * 86400.0;
  const double recovery_s = 1800.0;  // after an episode is undone, the band applies again

  std::mt19937_64 rng(seed);
  auto uni = [&](double a, double b) { return std::uniform_real_distribution<double>(a, b)(rng); };
  auto pick = [&](int n) { return std::uniform_int_distribution<int>(0, n - 1)(rng); };

  std::uint32_t next_id = 1;
  // Submits an operator line as the socket would: parsed, validated, queued. Returns the id.
  auto operator_line = [&](const std::string& line) -> std::uint32_t {
    const runtime::OperatorRequest r = runtime::parse_operator_line(line, site, cfg);
    EXPECT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << line << ": " << r.reply;
    if (r.kind != runtime::OperatorRequest::Kind::kCommand) return 0;
    loop::Command c = r.command;
    c.id = next_id++;
    EXPECT_TRUE(lp->submit(c)) << line;
    return c.id;
  };

  // Episode state.
  double next_episode_s = 3600.0;
  double undo_at_s = -1.0;      // when the running episode is undone (-1: none running)
  double rearm_at_s = -1.0;     // when to re-arm after a fault was cleared
  double waived_until_s = 0.0;  // the band is waived while t < waived_until_s
  Episode running = Episode::kAck;
  int target_index = 0;
  std::uint32_t rearm_id = 0;

  long ticks = 0, band_violations = 0, nonfinite = 0, bad_writes = 0, rearms = 0, rearm_failures = 0;
  long episodes[6] = {0, 0, 0, 0, 0, 0};
  double worst_outside_m = 0.0, worst_outside_t = 0.0;
  int worst_outside_pool = -1;
  std::uint64_t events_seen = 0;
  std::size_t heap_day1 = 0, heap_end = 0;

  while (sim.time_s() < horizon_s - 1e-9) {
    const double t = sim.time_s();

    // --- episodes ---
    if (undo_at_s >= 0.0 && t >= undo_at_s) {
      sim_hal::PlantEvent e;
      e.index = target_index;
      switch (running) {
        case Episode::kManual:
          operator_line(fmt::format("mode {} auto", target_index + 1));
          break;
        case Episode::kSensorFault:
          e.kind = EventKind::kSensorOk;
          sim.inject(e);
          rearm_at_s = t + 60.0;
          break;
        case Episode::kGateFault:
          e.kind = EventKind::kGateOk;
          sim.inject(e);
          e.kind = EventKind::kGateRemote;
          sim.inject(e);
          rearm_at_s = t + 60.0;
          break;
        default:
          break;
      }
      waived_until_s = std::max(waived_until_s, (rearm_at_s > 0 ? rearm_at_s : t) + recovery_s);
      undo_at_s = -1.0;
    }
    if (rearm_at_s >= 0.0 && t >= rearm_at_s) {
      rearm_id = operator_line("rearm");
      ++rearms;
      rearm_at_s = -1.0;
    }
    if (undo_at_s < 0.0 && rearm_at_s < 0.0 && t >= next_episode_s) {
      const int kind = pick(6);
      running = static_cast<Episode>(kind);
      ++episodes[kind];
      sim_hal::PlantEvent e;
      switch (running) {
        case Episode::kOfftake: {  // a farmer opens or closes an offtake: not waived
          target_index = pick(n_pools);
          e.kind = EventKind::kOfftake;
          e.index = target_index;
          e.value = uni(0.0, 0.05);
          sim.inject(e);
          break;
        }
        case Episode::kSetpoint: {  // a slow setpoint change: not waived
          target_index = pick(n_pools);
          const double lvl = site.pools[us(target_index)].level_op_m + uni(-0.03, 0.03);
          operator_line(fmt::format("setpoint {} {:.4f} 2e-5", target_index + 1, lvl));
          break;
        }
        case Episode::kManual: {  // the operator takes a gate in hand near where it stands
          target_index = pick(n_gates);
          const auto& gt = site.gates[us(target_index)];
          const double u = std::clamp(sim.gate_position_m(target_index) + uni(-0.002, 0.002),
                                      gt.min_opening_m, gt.max_opening_m);
          operator_line(fmt::format("manual {} {:.5f}", target_index + 1, u));
          undo_at_s = t + uni(300.0, 1200.0);
          waived_until_s = undo_at_s + recovery_s;
          break;
        }
        case Episode::kSensorFault: {
          target_index = pick(n_pools);
          static constexpr EventKind kinds[] = {EventKind::kSensorStuck, EventKind::kSensorNan,
                                                EventKind::kSensorStale, EventKind::kSensorSpike};
          e.kind = kinds[pick(4)];
          e.index = target_index;
          e.value = e.kind == EventKind::kSensorSpike ? uni(0.2, 0.5) : 0.0;
          sim.inject(e);
          undo_at_s = t + uni(300.0, 1200.0);
          waived_until_s = undo_at_s + 60.0 + recovery_s;
          break;
        }
        case Episode::kGateFault: {
          target_index = pick(n_gates);
          static constexpr EventKind kinds[] = {EventKind::kGateStall, EventKind::kGateLocal,
                                                EventKind::kGateFault};
          e.kind = kinds[pick(3)];
          e.index = target_index;
          e.value = 0.0;  // a transient actuator fault: a reset clears it
          sim.inject(e);
          undo_at_s = t + uni(300.0, 900.0);
          waived_until_s = undo_at_s + 60.0 + recovery_s;
          break;
        }
        case Episode::kAck:
          operator_line("ack");
          break;
      }
      next_episode_s = t + uni(3600.0, 3.0 * 3600.0);
    }

    // --- one tick ---
    lp->tick(sim.time_ns());
    ++ticks;
    const loop::Snapshot& s = lp->snapshot();
    if (!snapshot_finite(s)) ++nonfinite;
    for (int g = 0; g < n_gates; ++g) {
      const double u = sim.gate_target_m(g);
      const auto& gt = site.gates[us(g)];
      if (!std::isfinite(u) || u < gt.min_opening_m - 1e-12 || u > gt.max_opening_m + 1e-12) ++bad_writes;
    }

    if (t >= waived_until_s && undo_at_s < 0.0 && rearm_at_s < 0.0) {
      for (int p = 0; p < n_pools; ++p) {
        const double e = std::abs(sim.true_level_m(p) - s.pools[us(p)].setpoint_m);
        if (e > 0.02) ++band_violations;
        if (e > worst_outside_m) {
          worst_outside_m = e;
          worst_outside_t = t;
          worst_outside_pool = p;
        }
      }
    }
    if (rearm_id != 0) {
      loop::CommandResult r;
      if (loop::find_command_result(s, rearm_id, &r)) {
        if (r.error != loop::CommandError::kOk) {
          ++rearm_failures;
          ADD_FAILURE() << "re-arm at t = " << t << " s answered " << loop::command_error_name(r.error)
                        << " (detail " << r.detail << ")";
        }
        rearm_id = 0;
      }
    }
    loop::Event ev;
    while (lp->events().pop(&ev)) ++events_seen;  // the logger's job

    for (long k = 0; k < fine_per_tick; ++k) sim.advance();
    if (heap_day1 == 0 && sim.time_s() >= 86400.0) heap_day1 = mallinfo2().uordblks;
  }
  heap_end = mallinfo2().uordblks;

  const loop::Snapshot& s = lp->snapshot();
  std::printf(
      "soak: %.0f simulated days, %ld ticks, episodes: %ld offtake, %ld setpoint, %ld manual, %ld sensor "
      "fault, %ld gate fault, %ld ack; %ld re-arms; events %llu (dropped %llu); worst |level - setpoint| "
      "outside declared windows %.4f m (pool %d, t = %.0f s); heap in use day 1 %zu B, end %zu B\n",
      days, ticks, episodes[0], episodes[1], episodes[2], episodes[3], episodes[4], episodes[5], rearms,
      static_cast<unsigned long long>(events_seen), static_cast<unsigned long long>(s.events_dropped),
      worst_outside_m, worst_outside_pool + 1, worst_outside_t, heap_day1, heap_end);

  EXPECT_EQ(nonfinite, 0);
  EXPECT_EQ(bad_writes, 0);
  EXPECT_EQ(band_violations, 0) << "worst " << worst_outside_m << " m on pool " << worst_outside_pool + 1
                                << " at t = " << worst_outside_t << " s";
  EXPECT_EQ(rearm_failures, 0);
  EXPECT_GT(rearms, 0);
  EXPECT_EQ(s.events_dropped, 0u);
  for (int p = 0; p < n_pools; ++p) EXPECT_EQ(s.pools[us(p)].faults, 0) << "pool " << p + 1 << " latched";
  for (int g = 0; g < n_gates; ++g) EXPECT_EQ(s.gates[us(g)].faults, 0) << "gate " << g + 1 << " latched";
  EXPECT_EQ(s.box_faults, 0);
  if (days >= 2.0) EXPECT_EQ(heap_end, heap_day1) << "heap in use grew between day 1 and the end";
  for (long n : episodes) EXPECT_GT(n, 0) << "every kind of episode must have happened at least once";
}
