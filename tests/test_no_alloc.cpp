// Proof that the real-time path allocates nothing after init: malloc, calloc, realloc and every
// operator new are counted while the loop runs 10^5 sensor ticks against the simulated canal, with
// sensor and gate faults, an offtake, setpoint changes and law switches on the way. Expected: 0.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <new>

#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_link.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"
#include "acequia/runtime/loop_clock.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

#include <deque>

// glibc's own allocator entry points, behind the counting replacements below (their names are
// reserved to the implementation, which is the point: this binary replaces malloc itself).
extern "C" void* __libc_malloc(std::size_t);               // NOLINT(bugprone-reserved-identifier)
extern "C" void* __libc_calloc(std::size_t, std::size_t);  // NOLINT(bugprone-reserved-identifier)
extern "C" void* __libc_realloc(void*, std::size_t);       // NOLINT(bugprone-reserved-identifier)

namespace {
std::atomic<bool> g_counting{false};
std::atomic<long> g_allocs{0};
inline void note() {
  if (g_counting.load(std::memory_order_relaxed)) g_allocs.fetch_add(1, std::memory_order_relaxed);
}
}  // namespace

extern "C" void* malloc(std::size_t n) {
  note();
  return __libc_malloc(n);
}
extern "C" void* calloc(std::size_t a, std::size_t b) {
  note();
  return __libc_calloc(a, b);
}
extern "C" void* realloc(void* p, std::size_t n) {
  note();
  return __libc_realloc(p, n);
}
void* operator new(std::size_t n) {
  note();
  if (void* p = __libc_malloc(n == 0 ? 1 : n)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) {
  return operator new(n);
}
void* operator new(std::size_t n, std::align_val_t a) {
  note();
  void* p = nullptr;
  if (posix_memalign(&p, static_cast<std::size_t>(a), n == 0 ? 1 : n) != 0) throw std::bad_alloc();
  return p;
}
void* operator new[](std::size_t n, std::align_val_t a) {
  return operator new(n, a);
}
void operator delete(void* p) noexcept {
  std::free(p);
}
void operator delete[](void* p) noexcept {
  std::free(p);
}
void operator delete(void* p, std::size_t) noexcept {
  std::free(p);
}
void operator delete[](void* p, std::size_t) noexcept {
  std::free(p);
}
void operator delete(void* p, std::align_val_t) noexcept {
  std::free(p);
}
void operator delete[](void* p, std::align_val_t) noexcept {
  std::free(p);
}
void operator delete(void* p, std::size_t, std::align_val_t) noexcept {
  std::free(p);
}
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept {
  std::free(p);
}

using namespace acequia;
using sim_hal::EventKind;

TEST(RealTime, NoAllocationAfterInit) {
  // The counter itself works (a test that cannot fail proves nothing).
  g_counting = true;
  auto* probe = new int(3);
  g_counting = false;
  delete probe;
  ASSERT_EQ(g_allocs.load(), 1);
  g_allocs = 0;

  const std::string dir = ACEQUIA_SITE_DIR;
  const auto site = formats::load_site(dir + "/site.toml");
  const auto gains = formats::load_gains(dir + "/gains.toml", site);
  // With a reference trajectory on two pools, so the setpoint changes below go through it too.
  gains->reference_tau_s[0] = 60.0;
  gains->reference_tau_s[2] = 90.0;
  // And plain GPC's disturbance model on two pools, for the stretches the loop runs plain GPC.
  gains->disturbance_tau_s[1] = 180.0;
  gains->disturbance_filter_tau_s[1] = 20.0;
  gains->disturbance_tau_s[2] = 300.0;
  std::vector<sim_hal::PlantEvent> ev;
  for (int c = 0; c < 20; ++c) {
    const double t = 2000.0 + 4000.0 * c;
    ev.push_back({t, EventKind::kSensorNan, c % 3, 0});
    ev.push_back({t + 60, EventKind::kSensorOk, c % 3, 0});
    ev.push_back({t + 500, EventKind::kSensorStale, (c + 1) % 3, 0});
    ev.push_back({t + 700, EventKind::kSensorOk, (c + 1) % 3, 0});
    ev.push_back({t + 900, EventKind::kSensorSpike, (c + 2) % 3, 0.2});
    ev.push_back({t + 1200, EventKind::kGateStall, c % 3, 0});
    ev.push_back({t + 1500, EventKind::kGateOk, c % 3, 0});
    ev.push_back({t + 1800, EventKind::kSensorStuck, c % 3, 0});
    ev.push_back({t + 2100, EventKind::kSensorOk, c % 3, 0});
    ev.push_back({t + 2500, EventKind::kOfftake, 1, (c % 2) * 0.05});
    // Gate 3 on its limit (an offtake beyond its travel: 2.0, it reaches 0.55 m; 0.3 no longer
    // does since a ramp is planned only for a gate pushed at its rate) and a gate in local: the
    // constraint-aware law plans around held gates, in more than one pass (checked below: it did).
    // The first 8 cycles (the canal holds 256 events).
    if (c >= 8) continue;
    ev.push_back({t + 2600, EventKind::kOfftake, 2, 2.0});
    ev.push_back({t + 2700, EventKind::kGateLocal, c % 2, 0});
    ev.push_back({t + 2800, EventKind::kGateRemote, c % 2, 0});
    ev.push_back({t + 3400, EventKind::kOfftake, 2, 0.0});
  }
  sim_hal::SimSettings st;
  st.noise_std_m = 0.0005;
  st.quantum_m = 0.0001;
  auto sim = std::make_unique<sim_hal::SimCanal>();
  std::string err;
  ASSERT_TRUE(sim->configure(site, st, ev, &err)) << err;
  auto lp = std::make_unique<loop::ControlLoop>();
  ASSERT_TRUE(lp->init(site, *gains, *sim, control::Law::kGpcGpi, &err)) << err;
  ASSERT_TRUE(lp->start(&err)) << err;

  auto bus = std::make_unique<loop::Seqlock<loop::Snapshot>>();
  loop::Event ev_out;
  const long ticks = 100000;
  const control::Law laws[] = {control::Law::kGpcGpi, control::Law::kGpc, control::Law::kPi,
                               control::Law::kHold};
  g_counting = true;
  for (long i = 0; i < ticks; ++i) {
    if (i % 3000 == 0)
      lp->set_setpoint_m(static_cast<int>((i / 3000) % 3), 0.8 + 0.05 * static_cast<double>((i / 3000) % 2));
    if (i % 7000 == 0) lp->set_law(laws[(i / 7000) % 4]);
    lp->tick();
    // What the firmware's loop thread does besides the tick: timing, snapshot publication, and an
    // operator command through the queue; the logger's side of the event ring is drained here too.
    loop::TickTiming tt;
    tt.tick_s = 1e-5;
    tt.wake_latency_s = 1e-6;
    tt.overran = tt.late_wakeup = i % 5000 == 4999;
    tt.consecutive = tt.overran ? 1 : 0;
    lp->note_timing(tt);
    bus->publish(lp->snapshot());
    if (i % 4000 == 0) {
      loop::Command c;
      c.kind = loop::CommandKind::kAck;
      lp->submit(c);
    }
    while (lp->events().pop(&ev_out)) {
    }
    for (int k = 0; k < 10; ++k) sim->advance();
  }
  g_counting = false;
  EXPECT_EQ(g_allocs.load(), 0) << "allocations in " << ticks << " ticks";
  EXPECT_EQ(lp->snapshot().tick, static_cast<std::uint64_t>(ticks));
  EXPECT_GT(lp->snapshot().invalid_samples, 0u);  // the faults did happen
  EXPECT_EQ(lp->controller().limit_mode(), control::LimitMode::kPatterns);
  EXPECT_GT(lp->controller().constrained_ticks(), 100);  // the constraint-aware law's held patterns ran
  EXPECT_GE(lp->controller().max_passes(), 2);
}

// The same proof over the field HAL: the loop reads Modbus sensors and CAN gates through their
// seqlocks and leaves commands in them. The buses are fakes here and the I/O threads' cycles run
// between ticks, outside the count (they are not the real-time path; they own the buses).
namespace {
std::int64_t g_now = 0;
std::int64_t fake_clock() noexcept {
  return g_now;
}
struct LevelIo final : hal::ModbusIo {
  float level[3] = {0.8f, 0.8f, 0.8f};
  std::uint16_t counter = 0;
  bool connect(std::string*) override { return true; }
  void close() override {}
  hal::MbError read_input_registers(int unit, int, int n, std::uint16_t* out, int*) override {
    hal::codec::put_f32(level[(unit - 11) % 3], hal::codec::WordOrder::kHighFirst, out);
    out[2] = 0;
    out[3] = counter;
    (void)n;
    return hal::MbError::kOk;
  }
  hal::MbError write_registers(int, int, int, const std::uint16_t*, int*) override {
    return hal::MbError::kOk;
  }
  void flush() override {}
};
// CAN actuators on the simulated canal: a command sets the gate's target, the canal's motors travel
// at their rated speed, and each actuator answers every command with its status (position and the
// command's sequence) and a heartbeat.
struct EchoPort final : hal::CanPort {
  std::deque<hal::codec::Frame> rx;
  sim_hal::SimCanal* canal = nullptr;
  double pos[3] = {0.1, 0.1, 0.1}, target[3] = {0.1, 0.1, 0.1};
  std::uint8_t seq[3] = {0, 0, 0};
  void status(int n) {
    hal::codec::Frame st;
    st.id = 0x180U + static_cast<std::uint32_t>(n);
    st.dlc = 8;
    const auto um = static_cast<std::int32_t>(std::lround(pos[n - 1] * 1e6));
    for (int b = 0; b < 4; ++b)
      st.data[static_cast<std::size_t>(b)] =
          static_cast<std::uint8_t>(static_cast<std::uint32_t>(um) >> (8 * b));
    st.data[6] = seq[n - 1];
    rx.push_back(st);
  }
  // The canal runs for 1 s of plant time; each actuator sends its status (as it does on change and
  // at least every 100 ms).
  void advance() {
    hal::OutputFrame out;
    for (int g = 0; g < 3; ++g) out.gates[static_cast<std::size_t>(g)] = {target[g], true};
    (void)canal->write_outputs(out);
    for (int k = 0; k < 10; ++k) canal->advance();
    for (int g = 0; g < 3; ++g) {
      pos[g] = canal->gate_position_m(g);
      status(g + 1);
    }
  }
  bool send(const hal::codec::Frame& f) noexcept override {
    if (f.id > 0x200 && f.id <= 0x203) {
      const int n = static_cast<int>(f.id - 0x200);
      std::uint32_t um = 0;
      for (int b = 0; b < 4; ++b)
        um |= static_cast<std::uint32_t>(f.data[static_cast<std::size_t>(b)]) << (8 * b);
      const auto ctl = static_cast<std::uint16_t>(f.data[4] | (f.data[5] << 8));
      if ((ctl & hal::codec::kCtlEnable) != 0) target[n - 1] = static_cast<std::int32_t>(um) * 1e-6;
      seq[n - 1] = f.data[6];
      status(n);
      rx.push_back(hal::codec::encode_heartbeat(n, 0x05));
    }
    return true;
  }
  int receive(hal::codec::Frame* f, hal::codec::BusErrors*) noexcept override {
    if (rx.empty()) return 0;
    *f = rx.front();
    rx.pop_front();
    return 1;
  }
};
}  // namespace

TEST(NoAlloc, FieldHalLoopAllocatesNothing) {
  const std::string dir = ACEQUIA_SITE_DIR;
  const control::PlantModel site = formats::load_site(dir + "/site.toml");
  const auto gains = formats::load_gains(dir + "/gains.toml", site, 10.0);
  hal::ModbusLinkConfig mc;
  mc.n_sensors = 3;
  mc.sensor_unit = {11, 12, 13};
  auto io = std::make_unique<LevelIo>();
  LevelIo* lio = io.get();
  for (int p = 0; p < 3; ++p)
    lio->level[p] = static_cast<float>(site.pools[static_cast<std::size_t>(p)].level_op_m);
  hal::ModbusLink link(mc, std::move(io));
  hal::CanGatesConfig cc;
  cc.n_gates = 3;
  cc.node = {1, 2, 3};
  for (int g = 0; g < 3; ++g) {
    cc.gate_min_m[static_cast<std::size_t>(g)] = site.gates[static_cast<std::size_t>(g)].min_opening_m;
    cc.gate_max_m[static_cast<std::size_t>(g)] = site.gates[static_cast<std::size_t>(g)].max_opening_m;
  }
  auto port = std::make_unique<EchoPort>();
  EchoPort* ep = port.get();
  sim_hal::SimCanal canal;
  std::string cerr;
  ASSERT_TRUE(canal.configure(site, {}, {}, &cerr)) << cerr;
  ep->canal = &canal;
  for (int g = 0; g < 3; ++g) {
    ep->pos[g] = ep->target[g] = site.gates[static_cast<std::size_t>(g)].opening_op_m;
    hal::codec::Frame cmd;  // seed each actuator's first status
    ASSERT_EQ(hal::codec::encode_command(g + 1, ep->pos[g], 0, 0, 0.0, 1.0, &cmd),
              hal::codec::DecodeError::kOk);
    ep->send(cmd);
  }
  hal::CanGates can(cc, std::move(port));
  can.start(0, /*thread=*/false);
  link.poll_once(0);
  can.step(0);
  hal::FieldHal fh(3, 3, link, can, &fake_clock);
  runtime::ScaledLoopClock loop_clock(0, 20.0);  // the loop runs on plant time, 20 x the backends' clock
  fh.set_clock(&loop_clock);
  auto lp = std::make_unique<loop::ControlLoop>();
  std::string err;
  ASSERT_TRUE(lp->init(site, *gains, fh, control::Law::kGpcGpi, &err)) << err;
  ASSERT_TRUE(lp->start(1, &err)) << err;
  auto bus = std::make_unique<loop::Seqlock<loop::Snapshot>>();
  loop::Event ev_out;
  const long ticks = 20000;
  long counted = 0;
  for (long i = 0; i < ticks; ++i) {
    g_now += 50'000'000;  // 50 ms wall per tick (a bench at 20x)
    lio->counter = static_cast<std::uint16_t>(i + 1);
    // The sensors read the canal, with a 0.5 mm ripple (a live sensor is never frozen).
    for (int p = 0; p < 3; ++p)
      lio->level[p] =
          static_cast<float>(canal.true_level_m(p) + 0.0005 * std::sin(0.05 * static_cast<double>(i) + p));
    link.poll_once(g_now);
    ep->advance();  // 50 ms wall = 1 s of plant time
    can.step(g_now);
    g_allocs = 0;
    g_counting = true;
    if (i % 3000 == 0)
      lp->set_setpoint_m(1, site.pools[1].level_op_m + 0.02 * static_cast<double>((i / 3000) % 2));
    lp->tick(1 + g_now * 20);
    bus->publish(lp->snapshot());
    while (lp->events().pop(&ev_out)) {
    }
    g_counting = false;
    counted += g_allocs.load();
  }
  EXPECT_EQ(counted, 0) << "allocations in " << ticks << " ticks over the field HAL";
  EXPECT_EQ(lp->snapshot().tick, static_cast<std::uint64_t>(ticks));
  EXPECT_EQ(lp->snapshot().pools[0].quality, hal::Quality::kGood);
  for (int g = 0; g < 3; ++g) {  // the run went through the control path, not a fault hold
    EXPECT_EQ(lp->snapshot().gates[static_cast<std::size_t>(g)].faults, 0) << "gate " << g + 1;
    EXPECT_EQ(lp->snapshot().gates[static_cast<std::size_t>(g)].reason, loop::GateReason::kControl)
        << "gate " << g + 1;
  }
  EXPECT_GT(can.gate_health(0).writes, 100u) << "the loop did command the gates";
}

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
