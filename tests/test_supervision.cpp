// Supervision and safe gate behaviour, against the simulated canal with faults injected by the
// simulated devices themselves. Each test asserts the response documented in docs/SAFETY.md and
// that no bad value ever reached a gate.
#include <gtest/gtest.h>
#include "acequia/control/index.hpp"

#include <cmath>
#include <functional>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/supervisor.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "test_util.hpp"

using namespace acequia;
using loop::GateReason;
using sim_hal::EventKind;

namespace {
using acequia::us;

struct Rig {
  control::PlantModel site = formats::load_site(test::site_path());
  std::unique_ptr<control::Gains> gains = formats::load_gains(test::site_file("gains.toml"), site);
  std::unique_ptr<sim_hal::SimCanal> sim = std::make_unique<sim_hal::SimCanal>();
  std::unique_ptr<loop::ControlLoop> lp = std::make_unique<loop::ControlLoop>();
  int bad_writes = 0;

  explicit Rig(const std::vector<sim_hal::PlantEvent>& ev, loop::LoopConfig cfg = {},
               sim_hal::SimSettings st = {}) {
    std::string err;
    EXPECT_TRUE(sim->configure(site, st, ev, &err)) << err;
    EXPECT_TRUE(lp->init(site, *gains, *sim, cfg, &err)) << err;
    EXPECT_TRUE(lp->start(sim->time_ns(), &err)) << err;
  }
  // One tick per second of plant time until t_s; `each` sees every snapshot.
  void run_until(double t_s, const std::function<void(const loop::Snapshot&)>& each = {}) {
    while (sim->time_s() < t_s - 1e-9) {
      lp->tick(sim->time_ns());
      const loop::Snapshot& s = lp->snapshot();
      for (int g = 0; g < 3; ++g) {
        const double t = sim->gate_target_m(g);
        const auto& gt = site.gates[us(g)];
        if (!std::isfinite(t) || t < gt.min_opening_m - 1e-12 || t > gt.max_opening_m + 1e-12) ++bad_writes;
        if (!std::isfinite(s.gates[us(g)].command_m)) ++bad_writes;
      }
      if (each) each(s);
      for (int k = 0; k < 10; ++k) sim->advance();
    }
  }
  const loop::Snapshot& snap() const { return lp->snapshot(); }
  void command(loop::CommandKind k, int index = -1, double value = 0.0, loop::Mode mode = loop::Mode::kAuto,
               double ramp = 0.0) {
    loop::Command c;
    c.kind = k;
    c.index = static_cast<std::int16_t>(index);
    c.value = value;
    c.mode = mode;
    c.ramp_m_s = ramp;
    c.id = ++next_id;
    ASSERT_TRUE(lp->submit(c));
  }
  std::uint32_t next_id = 0;
};
}  // namespace

// NaN from pool 2's sensor: rejected at once (uncertain), latched bad after 5 s; gate 2, which
// holds pool 2, stops where it is; gates 1 and 3 keep running. The fault stays latched after the
// sensor recovers, until an operator re-arms; then gate 2 resumes without a bump.
TEST(Supervision, SensorNanStopsItsGateOnlyAndLatches) {
  Rig r({{100.0, EventKind::kSensorNan, 1, 0.0}, {400.0, EventKind::kSensorOk, 1, 0.0}});
  r.lp->set_setpoint_m(0, 0.85);
  r.run_until(100.5);
  r.run_until(103.0,
              [](const loop::Snapshot& s) { EXPECT_EQ(s.pools[1].quality, hal::Quality::kUncertain); });
  double pos2 = 0.0;
  r.run_until(120.0);
  EXPECT_EQ(r.snap().pools[1].quality, hal::Quality::kBad);
  EXPECT_TRUE(r.snap().pools[1].faults & loop::kLvlNan);
  pos2 = r.sim->gate_position_m(1);
  r.run_until(450.0, [&](const loop::Snapshot& s) {
    EXPECT_EQ(s.gates[1].reason, GateReason::kFaultHold);
    EXPECT_FALSE(s.gates[1].enabled);
    EXPECT_EQ(s.gates[0].reason, GateReason::kControl);
  });
  EXPECT_NEAR(r.sim->gate_position_m(1), pos2, 1e-12) << "gate 2 moved while its pool was bad";
  EXPECT_NEAR(r.sim->true_level_m(0), 0.85, 0.01) << "pool 1 kept being controlled";
  EXPECT_EQ(r.snap().pools[1].quality, hal::Quality::kBad) << "latched until re-armed";
  r.command(loop::CommandKind::kAck);
  r.run_until(451.0);
  EXPECT_TRUE(r.snap().pools[1].acked);
  r.command(loop::CommandKind::kRearm);
  r.run_until(452.0);
  EXPECT_EQ(r.snap().pools[1].quality, hal::Quality::kGood);
  EXPECT_EQ(r.snap().gates[1].reason, GateReason::kControl);
  // Bumpless: the first commands after re-arming stay within one rate step of the opening.
  r.run_until(480.0, [&](const loop::Snapshot& s) {
    EXPECT_LE(std::abs(s.gates[1].command_m - s.gates[1].position_m), 0.015 + 1e-9);
  });
  EXPECT_EQ(r.bad_writes, 0);
}

// A stuck sensor (value frozen while the gates that act on it travel) is detected and latched.
TEST(Supervision, StuckSensorDetected) {
  loop::LoopConfig cfg;
  cfg.supervision.levels[0].stuck_s = 60.0;
  Rig r({{50.0, EventKind::kSensorStuck, 0, 0.0}}, cfg);
  r.lp->set_setpoint_m(0, 0.90);  // the controller moves gates 1 and 2 to raise pool 1
  r.run_until(300.0);
  EXPECT_TRUE(r.snap().pools[0].faults & loop::kLvlStuck);
  EXPECT_EQ(r.snap().gates[0].reason, GateReason::kFaultHold);
  EXPECT_EQ(r.bad_writes, 0);
}

// A single spike is rejected by the rate check: the pool is uncertain for that tick, nothing
// latches, and the gates do what they would have done without it (within 1 mm).
TEST(Supervision, SpikeRejectedAndHarmless) {
  std::vector<double> with, without;
  for (int run = 0; run < 2; ++run) {
    std::vector<sim_hal::PlantEvent> ev;
    if (run == 0) ev.push_back({200.0, EventKind::kSensorSpike, 2, 0.30});
    Rig r(ev);
    r.lp->set_setpoint_m(2, 0.83);
    bool saw_uncertain = false;
    r.run_until(900.0, [&](const loop::Snapshot& s) {
      saw_uncertain = saw_uncertain || s.pools[2].quality == hal::Quality::kUncertain;
      (run == 0 ? with : without).push_back(s.gates[2].command_m);
    });
    EXPECT_EQ(r.snap().pools[2].faults, 0);
    EXPECT_EQ(saw_uncertain, run == 0);
    EXPECT_EQ(r.bad_writes, 0);
  }
  ASSERT_EQ(with.size(), without.size());
  double worst = 0.0;
  for (std::size_t i = 0; i < with.size(); ++i) worst = std::max(worst, std::abs(with[i] - without[i]));
  EXPECT_LT(worst, 0.001);
}

// A silent sensor (no new measurement) goes stale and latches.
TEST(Supervision, StaleSensorLatches) {
  Rig r({{100.0, EventKind::kSensorStale, 0, 0.0}});
  r.run_until(104.0);
  EXPECT_EQ(r.snap().pools[0].faults & loop::kLvlStale, 0);
  r.run_until(110.0);
  EXPECT_TRUE(r.snap().pools[0].faults & loop::kLvlStale);
  EXPECT_EQ(r.snap().gates[0].reason, GateReason::kFaultHold);
  EXPECT_EQ(r.snap().gates[1].reason, GateReason::kControl);
}

// A stalled gate (commanded, not moving) is detected and stopped; the others keep running.
TEST(Supervision, GateStallDetected) {
  Rig r({{60.0, EventKind::kGateStall, 1, 0.0}});
  r.lp->set_setpoint_m(1, 0.90);
  r.run_until(200.0);
  EXPECT_TRUE(r.snap().gates[1].faults & loop::kGateStall);
  EXPECT_EQ(r.snap().gates[1].reason, GateReason::kFaultHold);
  EXPECT_FALSE(r.snap().gates[1].enabled);
  EXPECT_EQ(r.snap().gates[2].reason, GateReason::kControl);
  EXPECT_EQ(r.bad_writes, 0);
}

// A gate that moves by itself faster than its motor can hold it (a slipping brake, a broken
// linkage) is an uncommanded motion.
TEST(Supervision, UncommandedMotionDetected) {
  Rig r({{100.0, EventKind::kGateDrift, 2, 0.003}});
  r.run_until(99.0);
  EXPECT_EQ(r.snap().gates[2].faults, 0);
  r.run_until(200.0);
  EXPECT_TRUE(r.snap().gates[2].faults & loop::kGateUncommanded);
  EXPECT_EQ(r.snap().gates[2].reason, GateReason::kFaultHold);
}

// An actuator fault bit stops the gate; a gate in local is not commanded, and control resumes
// without a bump when it is back in remote.
TEST(Supervision, ActuatorFaultAndLocalOverride) {
  Rig r({{50.0, EventKind::kGateFault, 0, 0.0},
         {60.0, EventKind::kGateLocal, 2, 0.0},
         {300.0, EventKind::kGateRemote, 2, 0.0}});
  r.lp->set_setpoint_m(2, 0.85);
  r.run_until(100.0);
  EXPECT_TRUE(r.snap().gates[0].faults & loop::kGateActuator);
  EXPECT_EQ(r.snap().gates[2].reason, GateReason::kLocal);
  EXPECT_FALSE(r.snap().gates[2].enabled);
  EXPECT_EQ(r.snap().gates[2].faults, 0) << "local is an operator's choice, not a fault";
  r.run_until(320.0);
  EXPECT_EQ(r.snap().gates[2].reason, GateReason::kControl);
  r.run_until(400.0, [](const loop::Snapshot& s) {
    EXPECT_LE(std::abs(s.gates[2].command_m - s.gates[2].position_m), 0.015 + 1e-9);
  });
}

// Overspeed is judged on the device's stamps over a window. A healthy gate travelling at its rated
// speed, whose reported position lags its stamp by a varying amount (a field device's own update
// period, a bus, a simulated rig that runs in bursts), must not trip; between two close samples it
// can look several times faster than its motor. A gate that really runs too fast trips within the
// window, and a jump trips on the sample that shows it.
TEST(Supervision, OverspeedJudgedOverAWindow) {
  const control::PlantModel site = formats::load_site(test::site_path());
  const double rate = site.gates[0].max_rate_m_s;
  loop::SupervisorConfig cfg;  // defaults: factor 1.5, window 4 s
  ASSERT_DOUBLE_EQ(cfg.gates[0].overspeed_factor, 1.5);
  ASSERT_DOUBLE_EQ(cfg.gates[0].overspeed_window_s, 4.0);
  const auto ns = [](double t) { return static_cast<std::int64_t>(std::llround(t * 1e9)); };
  // The gate's position at plant time t for a run at `speed` from 0.10 m starting at t = 1 s.
  const auto at = [](double speed, double t) { return 0.10 + speed * std::max(0.0, t - 1.0); };
  // Samples every 0.2 s; each reports the position of up to `max_lag_s` before its stamp, the lag
  // following a fixed pseudo-random sequence. Returns the time of the first overspeed (or -1).
  const auto run = [&](double speed, double max_lag_s, double jump_at_s, double until_s) {
    loop::Supervisor sv;
    sv.init(site, cfg);
    hal::InputFrame in;
    for (int g = 0; g < site.n_gates; ++g) {
      in.gates[us(g)].opening_m = 0.10;
      in.gates[us(g)].quality = hal::Quality::kGood;
      in.gates[us(g)].stamp_ns = ns(0.0) + 1;
    }
    sv.start(in, ns(0.0) + 1);
    std::uint32_t lcg = 12345;
    const int n_steps = static_cast<int>(std::lround(until_s / 0.2));
    for (int k = 1; k <= n_steps; ++k) {
      const double t = 0.2 * k;
      lcg = lcg * 1103515245U + 12345U;
      const double lag = max_lag_s * static_cast<double>((lcg >> 16) & 0x7FFF) / 32767.0;
      hal::GateSample smp;
      smp.quality = hal::Quality::kGood;
      smp.stamp_ns = ns(t);
      smp.opening_m = at(speed, t - lag) + (jump_at_s >= 0.0 && t >= jump_at_s ? 0.03 : 0.0);
      sv.check_gate(0, smp, 0.50, speed > 0.0, ns(t) + ns(0.05));  // the loop ticks a little later
      if (sv.gate(0).latched & loop::kGateOverspeed) return t;
      EXPECT_EQ(sv.gate(0).latched, 0) << "t = " << t << ", window " << cfg.gates[0].overspeed_window_s;
    }
    return -1.0;
  };
  // At its rated speed with positions up to 1.5 s behind their stamps: never trips. (Judged between
  // consecutive samples, as before, it would: a 0.2 s interval can show 1.7 s of travel.)
  EXPECT_LT(run(rate, 1.5, -1.0, 120.0), 0.0);
  // Same lag, 2.5 x the rated speed: trips, within the window plus one sample after it starts.
  const double t_fast = run(2.5 * rate, 1.5, -1.0, 120.0);
  EXPECT_GT(t_fast, 0.0);
  EXPECT_LE(t_fast, 1.0 + 4.0 + 1.5 + 4.0 + 0.2 + 1e-9);
  // A 3 cm jump (more than 1.5 x rate x 4 s = 9 mm) at t = 30.1 s trips on that very sample.
  EXPECT_NEAR(run(rate, 0.0, 30.1, 120.0), 30.2, 1e-9);
  // A gate standing still never trips, however its samples are timed.
  EXPECT_LT(run(0.0, 1.5, -1.0, 60.0), 0.0);
  // Window 0 is the judgement between consecutive samples: the healthy gate above trips.
  cfg.gates[0].overspeed_window_s = 0.0;
  EXPECT_GT(run(rate, 1.5, -1.0, 120.0), 0.0);
}

// A loop that was itself held up (a stalled machine: 8 s without a tick, the missed ticks skipped)
// finds its sensors' last samples old and marked bad by age on its first tick back, although no
// device failed. That tick's sample is not used, but nothing latches; the next fresh sample is
// used again. A sensor that really stays silent still latches after level_bad_after_s / stale_s.
TEST(Supervision, AStalledLoopDoesNotLatchItsSensorsOnItsFirstTickBack) {
  const control::PlantModel site = formats::load_site(test::site_path());
  const auto ns = [](double t) { return static_cast<std::int64_t>(std::llround(t * 1e9)) + 1; };
  // new_counter: the I/O thread took a measurement just before the machine stalled (the sample is
  // new to the loop but old by the time it is read: bad by age), or it had not (nothing new).
  const auto run = [&](int min_ticks, bool new_counter) {
    loop::SupervisorConfig cfg;
    cfg.min_ticks_to_latch = min_ticks;
    loop::Supervisor sv;
    sv.init(site, cfg);
    hal::InputFrame in;
    in.levels[0] = {0.80, ns(0), 1, hal::Quality::kGood};
    sv.start(in, ns(0));
    hal::LevelSample smp = in.levels[0];
    double t = 0.0;
    for (int k = 1; k <= 10; ++k) {  // ten good ticks
      t += 1.0;
      smp = {0.80 + 1e-4 * k, ns(t), smp.counter + 1, hal::Quality::kGood};
      EXPECT_TRUE(sv.check_level(0, smp, ns(t), loop::LevelExpectation{}));
    }
    t += 8.0;  // held up: more than level_bad_after_s and level_stale_s (5 s) without a tick
    smp.quality = hal::Quality::kBad;  // the backend's quality by age
    if (new_counter) ++smp.counter;
    EXPECT_FALSE(sv.check_level(0, smp, ns(t), loop::LevelExpectation{})) << "an old sample is not used";
    const std::uint16_t after_stall = sv.level(0).latched;
    t += 1.0;  // the I/O thread has read the sensor again
    smp = {0.801, ns(t), smp.counter + 1, hal::Quality::kGood};
    const bool used = sv.check_level(0, smp, ns(t), loop::LevelExpectation{});
    EXPECT_EQ(used, after_stall == 0);
    // Then the sensor really goes silent: latched after 5 s, not before.
    double latched_at = -1.0;
    const double silent_from = t;
    for (int k = 0; k < 10 && latched_at < 0.0; ++k) {
      t += 1.0;
      smp.quality = hal::Quality::kBad;
      (void)sv.check_level(0, smp, ns(t), loop::LevelExpectation{});
      if (sv.level(0).latched != 0) latched_at = t - silent_from;
    }
    return std::make_pair(after_stall, latched_at);
  };
  for (const bool new_counter : {true, false}) {
    const auto [stall_bits, latched_after] = run(3, new_counter);
    EXPECT_EQ(stall_bits, 0) << "nothing latched on the first tick back; new counter " << new_counter;
    EXPECT_GE(latched_after, 5.0);
    EXPECT_LE(latched_after, 6.0 + 1e-9);
  }
  // One tick enough to latch (the judgement on elapsed time alone): the stall latches the sensor
  // as device-bad or stale, and it stays out until an operator re-arms it.
  EXPECT_EQ(run(1, true).first, loop::kLvlQuality);
  EXPECT_EQ(run(1, false).first, loop::kLvlStale);
}

// A sensor that measures less often than the loop ticks (or at the same rate, drifting) brings
// ticks with no new sample. After a stale fault, once its readings are good again, a re-arm must
// clear it on any tick, not only on one that happens to bring a new sample: such a tick judges
// nothing, so the cause stays gone (and status keeps saying so) until the sample is old enough to
// be stale again. The bench met this under load: one re-arm, a tick without a new sample, refused.
TEST(Supervision, RearmClearsOnATickThatBringsNoNewSample) {
  const control::PlantModel site = formats::load_site(test::site_path());
  const auto ns = [](double t) { return static_cast<std::int64_t>(std::llround(t * 1e9)) + 1; };
  loop::Supervisor sv;
  sv.init(site, loop::SupervisorConfig{});
  hal::InputFrame in;
  for (int p = 0; p < site.n_pools; ++p) in.levels[us(p)] = {0.80, ns(0), 1, hal::Quality::kGood};
  sv.start(in, ns(0));
  hal::LevelSample smp = in.levels[0];
  double t = 0.0;
  for (int k = 1; k <= 5; ++k) {  // good, one new sample per tick
    t += 1.0;
    smp = {0.80, ns(t), smp.counter + 1, hal::Quality::kGood};
    EXPECT_TRUE(sv.check_level(0, smp, ns(t), loop::LevelExpectation{}));
  }
  for (int k = 0; k < 8; ++k) {  // silent: the same sample, ageing
    t += 1.0;
    smp.quality = hal::Quality::kBad;
    (void)sv.check_level(0, smp, ns(t), loop::LevelExpectation{});
  }
  ASSERT_NE(sv.level(0).latched & loop::kLvlStale, 0) << "the silent sensor latched stale";
  // Back, measuring every 2 s while the loop ticks every second.
  int refused_on_old_tick = 0, old_ticks = 0;
  for (int k = 0; k < 6; ++k) {
    t += 1.0;
    const bool new_sample = k % 2 == 0;
    if (new_sample) smp = {0.80, ns(t), smp.counter + 1, hal::Quality::kGood};
    (void)sv.check_level(0, smp, ns(t), loop::LevelExpectation{});
    EXPECT_NE(sv.level(0).latched, 0) << "latched until re-armed";
    EXPECT_TRUE(sv.level(0).cause_gone)
        << "tick " << k << (new_sample ? " (new sample)" : " (no new sample)");
    if (!new_sample && k >= 1) {
      ++old_ticks;
      loop::Supervisor copy = sv;  // re-arm a copy on this tick, keep the original latched
      in.levels[0] = smp;
      if ((copy.rearm(in, ns(t)) & 1U) == 0) ++refused_on_old_tick;
      EXPECT_EQ(copy.level(0).latched, 0);
    }
  }
  EXPECT_GT(old_ticks, 0);
  EXPECT_EQ(refused_on_old_tick, 0);
  // A sensor that stops again: the cause is back once the sample is stale, not before.
  const double last_new = t - 1.0;
  bool gone_while_fresh = true;
  for (int k = 0; k < 8; ++k) {
    t += 1.0;
    (void)sv.check_level(0, smp, ns(t), loop::LevelExpectation{});
    if (t - last_new <= 5.0 && !sv.level(0).cause_gone) gone_while_fresh = false;
  }
  EXPECT_TRUE(gone_while_fresh) << "within level_stale_s an old sample is no new cause";
  EXPECT_FALSE(sv.level(0).cause_gone) << "stale again: the cause is back";
}

// The per-gate fail-safe preset: the gate goes to its preset opening at the rate limit.
TEST(Supervision, PresetFaultAction) {
  loop::LoopConfig cfg;
  cfg.supervision.gates[1].action = loop::FaultAction::kPreset;
  cfg.supervision.gates[1].preset_opening_m = 0.36;
  Rig r({{60.0, EventKind::kSensorNan, 1, 0.0}}, cfg);
  double last = 0.30, fastest = 0.0;
  r.run_until(200.0, [&](const loop::Snapshot& s) {
    fastest = std::max(fastest, std::abs(s.gates[1].position_m - last));
    last = s.gates[1].position_m;
  });
  EXPECT_EQ(r.snap().gates[1].reason, GateReason::kFaultPreset);
  EXPECT_NEAR(r.sim->gate_position_m(1), 0.36, 1e-9);
  EXPECT_LE(fastest, 0.0015 + 1e-9);  // per 1 s tick
}

// Consecutive overruns raise a box fault: every gate stops; re-arm clears it.
TEST(Supervision, OverrunsRaiseABoxFault) {
  Rig r({});
  r.run_until(20.0);
  auto over = [](std::uint32_t n) {
    loop::TickTiming t;
    t.tick_s = 2.0;
    t.overran = t.late_tick = true;
    t.skipped = 1;
    t.consecutive = n;
    t.escalate = n >= 3;
    return t;
  };
  r.lp->note_timing(over(1));
  r.lp->note_timing(over(2));
  r.run_until(21.0);
  EXPECT_EQ(r.snap().box_faults, 0);
  r.lp->note_timing(over(3));
  r.run_until(22.0);
  EXPECT_TRUE(r.snap().box_faults & loop::kBoxOverrun);
  for (int g = 0; g < 3; ++g) EXPECT_EQ(r.snap().gates[us(g)].reason, GateReason::kFaultHold);
  EXPECT_EQ(r.snap().timing.overruns, 3u);
  r.command(loop::CommandKind::kRearm);
  r.run_until(23.0);
  EXPECT_EQ(r.snap().box_faults, 0);
  EXPECT_EQ(r.snap().gates[0].reason, GateReason::kControl);
}

// Modes and commands: manual opening reached at the rate limit, hold keeps the opening, PI per
// gate, setpoint ramps; out-of-range commands refused with a reason.
TEST(Commands, ModesRampsAndRefusals) {
  Rig r({});
  r.command(loop::CommandKind::kManualOpening, 0, 0.40);
  r.run_until(30.0);
  EXPECT_EQ(r.snap().gates[0].reason, GateReason::kManual);
  EXPECT_NEAR(r.sim->gate_position_m(0), 0.30 + 0.0015 * 29, 0.016);
  r.run_until(200.0);
  EXPECT_NEAR(r.sim->gate_position_m(0), 0.40, 1e-9);
  r.command(loop::CommandKind::kMode, 0, 0.0, loop::Mode::kHold);
  r.run_until(300.0);
  EXPECT_NEAR(r.sim->gate_position_m(0), 0.40, 1e-9);
  r.command(loop::CommandKind::kMode, 1, 0.0, loop::Mode::kPi);
  r.command(loop::CommandKind::kSetpoint, 1, 0.83, loop::Mode::kAuto, 0.001);  // 1 mm/s ramp
  r.run_until(305.0);
  EXPECT_NEAR(r.snap().pools[1].setpoint_m, 0.80 + 0.001 * 4, 0.0011);
  EXPECT_NEAR(r.snap().pools[1].target_m, 0.83, 1e-12);
  r.run_until(340.0);
  EXPECT_NEAR(r.snap().pools[1].setpoint_m, 0.83, 1e-12);
  r.command(loop::CommandKind::kSetpoint, 0, 5.0);
  r.run_until(341.0);
  EXPECT_EQ(r.snap().last_command_result, loop::CommandError::kOutOfRange);
  EXPECT_NEAR(r.snap().pools[0].target_m, 0.80, 1e-12);
  r.command(loop::CommandKind::kSetpoint, 0, 0.82, loop::Mode::kAuto, 1.0);
  r.run_until(342.0);
  EXPECT_EQ(r.snap().last_command_result, loop::CommandError::kRampTooFast);
  r.command(loop::CommandKind::kManualOpening, 7, 0.3);
  r.run_until(343.0);
  EXPECT_EQ(r.snap().last_command_result, loop::CommandError::kBadIndex);
  r.command(loop::CommandKind::kManualOpening, 0, std::nan(""));
  r.run_until(344.0);
  EXPECT_EQ(r.snap().last_command_result, loop::CommandError::kNotFinite);
  EXPECT_EQ(r.bad_writes, 0);
  // Every accepted and refused command left an event for the log.
  int refused = 0, accepted = 0;
  loop::Event e;
  while (r.lp->events().pop(&e)) {
    refused += e.kind == loop::EventKind::kCommandRefused;
    accepted += e.kind == loop::EventKind::kSetpointChanged || e.kind == loop::EventKind::kModeChanged;
  }
  EXPECT_EQ(refused, 4);
  EXPECT_GE(accepted, 4);
}

// The loop never waits for its logger: with nobody draining the event ring it keeps ticking, and
// the events it could not hand over are counted, not waited for.
TEST(Logging, FullEventRingDropsAndCountsNeverBlocks) {
  Rig r({});
  r.run_until(1200.0);  // 1200 ticks, 3 gate-command events every 10 s plus more: nobody drains
  for (int i = 0; i < 2000; ++i) r.lp->set_setpoint_m(0, 0.80 + 1e-6 * (i % 7));  // 2000 more events
  r.run_until(1201.0);
  EXPECT_EQ(r.snap().tick, 1201u);
  EXPECT_GT(r.snap().events_dropped, 0u);
  std::size_t n = 0;
  loop::Event e;
  while (r.lp->events().pop(&e)) ++n;
  EXPECT_EQ(n, 1024u);  // the ring's capacity: everything beyond was dropped and counted
}

// Monitor-only commissioning: everything is read and judged, what would be commanded is shown,
// and nothing is written to a gate.
TEST(Commissioning, MonitorOnlyCommandsNothing) {
  loop::LoopConfig cfg;
  cfg.monitor_only = true;
  Rig r({}, cfg);
  r.lp->set_setpoint_m(0, 0.85);
  double max_would = 0.0;
  r.run_until(300.0, [&](const loop::Snapshot& s) {
    EXPECT_TRUE(s.monitor_only);
    max_would = std::max(max_would, std::abs(s.gates[0].would_command_m - 0.30));
    for (int g = 0; g < 3; ++g) EXPECT_FALSE(s.gates[us(g)].enabled);
  });
  for (int g = 0; g < 3; ++g) {
    EXPECT_EQ(r.sim->gate_position_m(g), 0.30) << "gate " << g + 1 << " moved";
    EXPECT_EQ(r.sim->gate_target_m(g), 0.30);
  }
  EXPECT_EQ(r.sim->health().writes, 0u) << "monitor-only must never write to the HAL";
  EXPECT_GT(max_would, 0.01) << "it should show the moves it would make";
  EXPECT_LE(max_would, 0.015 + 1e-9) << "each shown move is one rate-limited step from the real opening";
}

// A SCADA write naming several items is applied whole or not at all, even with the command queue
// nearly full (the queue holds 64).
TEST(Commands, SubmitAllIsAllOrNothing) {
  Rig r({});
  loop::Command c;
  c.kind = loop::CommandKind::kSetpoint;
  c.index = 0;
  c.value = 0.81;
  for (int k = 0; k < 63; ++k) ASSERT_TRUE(r.lp->submit(c));
  loop::Command two[2] = {c, c};
  two[0].index = 1;
  two[0].value = 0.84;
  two[1].index = 2;
  two[1].value = 0.84;
  EXPECT_FALSE(r.lp->submit_all(two, 2)) << "one slot free: refused whole";
  r.run_until(2.0);
  EXPECT_NEAR(r.snap().pools[1].target_m, 0.80, 1e-12) << "nothing of the refused write was applied";
  EXPECT_NEAR(r.snap().pools[2].target_m, 0.80, 1e-12);
  EXPECT_TRUE(r.lp->submit_all(two, 2));
  r.run_until(3.0);
  EXPECT_NEAR(r.snap().pools[1].target_m, 0.84, 1e-12);
  EXPECT_NEAR(r.snap().pools[2].target_m, 0.84, 1e-12);
}

// A drive that trips (its own fault bit) is re-armed through the drive: rearm sends the
// fault-reset pulse (GateCommand.fault_reset, bit 7 of the Modbus / CAN control word), waits for the
// drive's answer, and only then answers. A transient trip clears (rearm ok, the gate back under
// control); a persistent one does not (rearm refused kStillLatched, detail bit 16 + g: the drive
// answered and still reports its fault). Never "ok" while something stays latched.
TEST(Supervision, RearmResetsATrippedDriveAndTellsTheTruth) {
  for (const bool persistent : {false, true}) {
    Rig r({{50.0, EventKind::kGateFault, 1, persistent ? 1.0 : 0.0}});
    r.lp->set_setpoint_m(0, 0.85);
    r.run_until(80.0);
    ASSERT_TRUE(r.snap().gates[1].faults & loop::kGateActuator) << persistent;
    ASSERT_TRUE(r.sim->gate_faulted(1));
    r.command(loop::CommandKind::kRearm);
    const std::uint32_t id = r.next_id;
    int pulse_ticks = 0, ticks_to_answer = -1, n = 0;
    loop::CommandResult res;
    r.run_until(95.0, [&](const loop::Snapshot& s) {
      ++n;
      if (r.sim->last_fault_reset(1)) ++pulse_ticks;
      EXPECT_FALSE(r.sim->last_fault_reset(0) || r.sim->last_fault_reset(2)) << "only the tripped drive";
      if (ticks_to_answer < 0 && loop::find_command_result(s, id, &res)) ticks_to_answer = n;
    });
    EXPECT_EQ(pulse_ticks, loop::kResetPulseTicks) << persistent;
    ASSERT_GT(ticks_to_answer, loop::kResetPulseTicks) << "answered only after the drive's answer";
    EXPECT_LE(ticks_to_answer, loop::kResetPulseTicks + loop::kResetAnswerTicks);
    if (persistent) {
      EXPECT_EQ(res.error, loop::CommandError::kStillLatched);
      EXPECT_TRUE(res.detail & (1U << (16 + 1))) << std::hex << res.detail;
      EXPECT_TRUE(res.detail & (1U << (8 + 1)));
      EXPECT_NE(
          loop::describe_still_latched(res.detail, 3, 3).find("gate 2: the drive still reports its fault"),
          std::string::npos)
          << loop::describe_still_latched(res.detail, 3, 3);
      EXPECT_TRUE(r.sim->gate_faulted(1));
      EXPECT_TRUE(r.snap().gates[1].faults & loop::kGateActuator);
    } else {
      EXPECT_EQ(res.error, loop::CommandError::kOk) << std::hex << res.detail;
      EXPECT_FALSE(r.sim->gate_faulted(1));
      EXPECT_EQ(r.snap().gates[1].faults, 0);
      r.run_until(300.0);
      EXPECT_EQ(r.snap().gates[1].reason, GateReason::kControl);
    }
  }
}
