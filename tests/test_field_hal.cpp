// The field HAL's backends at byte level, with fakes instead of buses: Modbus exception, timeout,
// malformed-reply and link-loss handling; the device maps; quality by age; gate echo checks; the
// CAN heartbeat consumer, echo check and bus-off recovery; malformed frames and impossible values
// counted and never passed on; the Modbus TCP server's admission policy.
#include <gtest/gtest.h>
#include <modbus/modbus.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <deque>
#include <map>
#include <thread>
#include <vector>

#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_link.hpp"
#include "acequia/hal/modbus_server.hpp"

using namespace acequia;
using hal::MbError;
using hal::Quality;

namespace {
constexpr std::int64_t kMs = 1'000'000;

// ---------------- Modbus ----------------
struct FakeDevice {
  std::array<std::uint16_t, 4> ir{};
  std::array<std::uint16_t, 3> hr{};
  std::deque<MbError> script;  // errors to return before answering normally
  int exception = 2;           // ILLEGAL_DATA_ADDRESS
  bool echo_on_write = true;
  int reads = 0, writes = 0;
  int reply_ms = 0;         // each read's reply comes this much later (a slow device, a busy machine)
  bool unreadable = false;  // reads time out, writes are taken (an actuator whose encoder failed)
  int last_write_addr = -1, last_write_n = 0;
  std::vector<std::int64_t> asked_ns;  // CLOCK_MONOTONIC when each read request reached the device
};
std::int64_t steady_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}
struct FakeIo final : hal::ModbusIo {
  std::map<int, FakeDevice>* dev;
  int connects = 0, flushes = 0;
  bool refuse = false, up = false;
  explicit FakeIo(std::map<int, FakeDevice>* d) : dev(d) {}
  bool connect(std::string* err) override {
    ++connects;
    if (refuse) {
      *err = "refused";
      return false;
    }
    up = true;
    return true;
  }
  void close() override { up = false; }
  MbError next(FakeDevice& d, int* exc) {
    if (d.script.empty()) return MbError::kOk;
    const MbError e = d.script.front();
    d.script.pop_front();
    if (e == MbError::kException) *exc = d.exception;
    return e;
  }
  MbError read_input_registers(int unit, int addr, int n, std::uint16_t* out, int* exc) override {
    auto it = dev->find(unit);
    if (it == dev->end()) return MbError::kTimeout;  // nobody answers for an unknown unit
    ++it->second.reads;
    it->second.asked_ns.push_back(steady_ns());
    if (it->second.unreadable) return MbError::kTimeout;
    if (it->second.reply_ms > 0) std::this_thread::sleep_for(std::chrono::milliseconds(it->second.reply_ms));
    const MbError e = next(it->second, exc);
    if (e != MbError::kOk) return e;
    for (int i = 0; i < n; ++i) out[i] = it->second.ir[static_cast<std::size_t>(addr) + static_cast<std::size_t>(i)];
    return e;
  }
  MbError write_registers(int unit, int addr, int n, const std::uint16_t* v, int* exc) override {
    auto it = dev->find(unit);
    if (it == dev->end()) return MbError::kTimeout;
    ++it->second.writes;
    it->second.last_write_addr = addr;
    it->second.last_write_n = n;
    const MbError e = next(it->second, exc);
    if (e != MbError::kOk) return e;
    for (int i = 0; i < n; ++i) it->second.hr[static_cast<std::size_t>(addr) + static_cast<std::size_t>(i)] = v[i];
    if (it->second.echo_on_write) ++it->second.ir[3];
    return e;
  }
  void flush() override { ++flushes; }
};

void set_f32(std::array<std::uint16_t, 4>& ir, float v) {
  hal::codec::put_f32(v, hal::codec::WordOrder::kHighFirst, ir.data());
}

struct ModbusFixture : ::testing::Test {
  std::map<int, FakeDevice> dev;
  FakeIo* io = nullptr;
  std::unique_ptr<hal::ModbusLink> link;
  void make(int n_sensors, int n_gates, int retries = 1) {
    hal::ModbusLinkConfig c;
    c.n_sensors = n_sensors;
    c.n_gates = n_gates;
    c.retries = retries;
    for (int i = 0; i < n_sensors; ++i) {
      c.sensor_unit[static_cast<std::size_t>(i)] = 11 + i;
      dev[11 + i];
    }
    for (int i = 0; i < n_gates; ++i) {
      c.gate_unit[static_cast<std::size_t>(i)] = 21 + i;
      c.gate_min_m[static_cast<std::size_t>(i)] = 0.0;
      c.gate_max_m[static_cast<std::size_t>(i)] = 0.5;
      dev[21 + i];
    }
    auto f = std::make_unique<FakeIo>(&dev);
    io = f.get();
    link = std::make_unique<hal::ModbusLink>(c, std::move(f));
  }
};
}  // namespace

TEST(ModbusErrno, MapsLibmodbusErrorsToWhatThePollerDoes) {
  EXPECT_EQ(hal::classify_modbus_errno(ETIMEDOUT), MbError::kTimeout);
  EXPECT_EQ(hal::classify_modbus_errno(EMBXILFUN), MbError::kException);
  EXPECT_EQ(hal::classify_modbus_errno(EMBXILADD), MbError::kException);
  EXPECT_EQ(hal::classify_modbus_errno(EMBXGTAR), MbError::kException);
  EXPECT_EQ(hal::classify_modbus_errno(EMBBADCRC), MbError::kBadReply);
  EXPECT_EQ(hal::classify_modbus_errno(EMBBADSLAVE), MbError::kBadReply) << "a reply from the wrong unit id";
  EXPECT_EQ(hal::classify_modbus_errno(EMBMDATA), MbError::kBadReply);
  EXPECT_EQ(hal::classify_modbus_errno(EMBBADDATA), MbError::kBadReply);
  EXPECT_EQ(hal::classify_modbus_errno(ECONNRESET), MbError::kLinkLost);
  EXPECT_EQ(hal::classify_modbus_errno(EPIPE), MbError::kLinkLost);
  EXPECT_EQ(hal::classify_modbus_errno(EINVAL), MbError::kOther);
}

TEST_F(ModbusFixture, GoodSensorReadFollowsTheDeviceMap) {
  make(2, 0);
  set_f32(dev[11].ir, 0.8125f);
  dev[11].ir[3] = 41;
  set_f32(dev[12].ir, 0.75f);
  EXPECT_EQ(link->level(0, 0).quality, Quality::kBad) << "nothing read yet";
  link->poll_once(1000 * kMs);
  const auto s = link->level(0, 1000 * kMs);
  EXPECT_EQ(s.quality, Quality::kGood);
  EXPECT_DOUBLE_EQ(s.level_m, 0.8125);
  EXPECT_EQ(s.counter, 41u);
  EXPECT_EQ(link->level(1, 1000 * kMs).level_m, 0.75);
  EXPECT_EQ(link->sensor_health(0).ok, 1u);
}

TEST_F(ModbusFixture, ExceptionIsCountedNotRetriedAndGivesNoSample) {
  make(1, 0, /*retries=*/2);
  dev[11].script = {MbError::kException};
  link->poll_once(0);
  EXPECT_EQ(dev[11].reads, 1) << "an exception is an answer: no retry";
  EXPECT_EQ(link->sensor_health(0).exceptions, 1u);
  EXPECT_EQ(link->level(0, 0).quality, Quality::kBad);
}

TEST_F(ModbusFixture, TimeoutIsFlushedRetriedAndAgesTheSample) {
  make(1, 0, /*retries=*/2);
  set_f32(dev[11].ir, 0.8f);
  link->poll_once(0);
  ASSERT_EQ(link->level(0, 0).quality, Quality::kGood);
  dev[11].script = {MbError::kTimeout, MbError::kTimeout, MbError::kTimeout};
  const int flushes = io->flushes;
  link->poll_once(200 * kMs);
  EXPECT_EQ(dev[11].reads, 4) << "1 + 2 retries";
  EXPECT_EQ(io->flushes - flushes, 3) << "a flush after every timeout";
  EXPECT_EQ(link->sensor_health(0).timeouts, 3u);
  EXPECT_EQ(link->level(0, 900 * kMs).quality, Quality::kGood);
  EXPECT_EQ(link->level(0, 1500 * kMs).quality, Quality::kUncertain) << "older than uncertain_after_s";
  EXPECT_EQ(link->level(0, 3500 * kMs).quality, Quality::kBad) << "older than bad_after_s";
  EXPECT_NEAR(link->level(0, 3500 * kMs).level_m, 0.8, 1e-6) << "the value is kept, its quality says how old";
}

// A sample is stamped when the request it answers went out, not when the reply was taken in: a
// reply that waited (a slow device, or this thread kept off the CPU) must not make the value look
// newer than it is. With retries, it is the attempt that was answered.
TEST_F(ModbusFixture, SamplesAreStampedWhenTheirRequestWentOut) {
  make(2, 1, /*retries=*/1);
  dev[11].reply_ms = 40;
  set_f32(dev[21].ir, 0.3f);
  dev[21].script = {MbError::kTimeout};  // the gate answers the second attempt
  dev[21].reply_ms = 30;
  const std::int64_t t0 = 1000 * kMs;
  link->poll_once(t0);
  // The cycle reads the gate first (a timeout after 30 ms, then answered after another 30 ms), then
  // sensor 11 (answered after 40 ms), then sensor 12 (at once). The samples' stamps are as far
  // apart as the requests that they answer (the replies are 30 and 40 ms later than those).
  ASSERT_EQ(dev[21].asked_ns.size(), 2u);
  ASSERT_EQ(dev[11].asked_ns.size(), 1u);
  ASSERT_EQ(dev[12].asked_ns.size(), 1u);
  const std::int64_t g = link->gate(0, t0).stamp_ns;
  const std::int64_t s1 = link->level(0, t0).stamp_ns;
  const std::int64_t s2 = link->level(1, t0).stamp_ns;
  const std::int64_t tol = 5 * kMs;  // two clock reads a few statements apart
  EXPECT_NEAR(static_cast<double>(s1 - g), static_cast<double>(dev[11].asked_ns[0] - dev[21].asked_ns[1]),
              static_cast<double>(tol))
      << "the gate's sample is stamped at its answered (second) request";
  EXPECT_NEAR(static_cast<double>(s2 - s1), static_cast<double>(dev[12].asked_ns[0] - dev[11].asked_ns[0]),
              static_cast<double>(tol))
      << "sensor 11's sample is stamped at its request, not 40 ms later at its reply";
  EXPECT_GE(s2 - s1, 40 * kMs);
  EXPECT_GE(g - t0, 30 * kMs - tol) << "not at the first attempt, which timed out";
}

TEST_F(ModbusFixture, MalformedReplyIsCountedFlushedAndRetried) {
  make(1, 0, 1);
  set_f32(dev[11].ir, 0.8f);
  dev[11].script = {MbError::kBadReply};  // e.g. the reply came from another unit id
  link->poll_once(0);
  EXPECT_EQ(link->sensor_health(0).bad_replies, 1u);
  EXPECT_GE(io->flushes, 1);
  EXPECT_EQ(link->level(0, 0).quality, Quality::kGood) << "the retry got the answer";
}

TEST_F(ModbusFixture, NanOrFaultBitsMarkTheSampleBad) {
  make(2, 0);
  set_f32(dev[11].ir, std::nanf(""));
  set_f32(dev[12].ir, 0.7f);
  dev[12].ir[2] = 0x2;  // out of range
  link->poll_once(0);
  EXPECT_EQ(link->level(0, 0).quality, Quality::kBad);
  EXPECT_EQ(link->level(1, 0).quality, Quality::kBad);
  EXPECT_EQ(link->sensor_health(0).bad_values, 1u);
  EXPECT_EQ(link->sensor_health(1).bad_values, 1u);
}

TEST_F(ModbusFixture, LinkLossClosesAndReconnectsWithBackoff) {
  make(1, 0);
  set_f32(dev[11].ir, 0.8f);
  link->poll_once(0);
  ASSERT_TRUE(link->connected());
  EXPECT_EQ(link->losses(), 0u);
  EXPECT_LT(link->last_outage_s(), 0.0) << "no outage yet";
  dev[11].script = {MbError::kLinkLost};
  link->poll_once(100 * kMs);
  EXPECT_FALSE(link->connected());
  EXPECT_EQ(link->losses(), 1u);
  io->refuse = true;
  const int c0 = io->connects;
  link->poll_once(150 * kMs);  // inside the backoff: no attempt
  EXPECT_EQ(io->connects, c0);
  link->poll_once(250 * kMs);
  EXPECT_EQ(io->connects, c0 + 1);
  link->poll_once(300 * kMs);  // backoff doubled
  EXPECT_EQ(io->connects, c0 + 1);
  io->refuse = false;
  link->poll_once(2000 * kMs);
  EXPECT_TRUE(link->connected());
  EXPECT_GE(link->reconnects(), 2u);
  EXPECT_EQ(link->losses(), 1u) << "failed attempts are not losses";
  EXPECT_NEAR(link->last_outage_s(), 1.9, 1e-9) << "lost at 0.1 s, back at 2.0 s";
}

TEST_F(ModbusFixture, GateCommandsAreWrittenOnlyOnceCommandedAndEchoed) {
  make(0, 1);
  set_f32(dev[21].ir, 0.2f);
  link->poll_once(0);
  EXPECT_EQ(dev[21].writes, 0) << "nothing is written before the loop commands";
  EXPECT_EQ(link->gate(0, 0).quality, Quality::kGood);
  EXPECT_DOUBLE_EQ(link->gate(0, 0).opening_m, static_cast<double>(0.2f));
  link->command(0, hal::GateCommand{0.25, true});
  link->poll_once(100 * kMs);
  EXPECT_EQ(dev[21].writes, 1);
  EXPECT_FLOAT_EQ(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst), 0.25f);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlEnable);
  EXPECT_EQ(link->gate(0, 100 * kMs).quality, Quality::kGood) << "echo counter advanced";
  dev[21].echo_on_write = false;  // the actuator stops taking commands
  link->poll_once(200 * kMs);
  EXPECT_EQ(link->gate(0, 200 * kMs).quality, Quality::kUncertain);
  EXPECT_EQ(link->gate_health(0).echo_errors, 1u);
  link->halt_all();
  dev[21].echo_on_write = true;
  link->poll_once(300 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt) << "safe state: halt";
}

TEST_F(ModbusFixture, ImpossibleGatePositionIsNeverPassedOn) {
  make(0, 1);
  set_f32(dev[21].ir, 0.2f);
  link->poll_once(0);
  set_f32(dev[21].ir, 7.0f);  // outside [0, 0.5] m
  link->poll_once(100 * kMs);
  const auto s = link->gate(0, 100 * kMs);
  EXPECT_EQ(s.quality, Quality::kBad);
  EXPECT_DOUBLE_EQ(s.opening_m, static_cast<double>(0.2f)) << "the last plausible position, marked bad";
  EXPECT_EQ(link->gate_health(0).bad_values, 1u);
}

TEST_F(ModbusFixture, FieldHalComposesSensorsAndGates) {
  make(1, 1);
  set_f32(dev[11].ir, 0.8f);
  set_f32(dev[21].ir, 0.2f);
  link->poll_once(0);
  static std::int64_t t = 0;
  hal::FieldHal fh(
      1, 1, *link, *link, +[]() noexcept { return t; });
  hal::InputFrame in;
  EXPECT_EQ(fh.read_inputs(in), hal::Status::kOk);
  EXPECT_NEAR(in.levels[0].level_m, 0.8, 1e-6);
  EXPECT_NEAR(in.gates[0].opening_m, 0.2, 1e-6);
  t = 10'000 * kMs;  // everything old: bad
  EXPECT_EQ(fh.read_inputs(in), hal::Status::kError);
  hal::OutputFrame out;
  out.gates[0] = {0.3, true};
  EXPECT_EQ(fh.write_outputs(out), hal::Status::kOk);
  link->poll_once(10'000 * kMs);
  EXPECT_FLOAT_EQ(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst), 0.3f);
  fh.enter_safe_state();
  link->poll_once(10'100 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt);
}

// ---------------- CAN ----------------
namespace {
struct FakePort final : hal::CanPort {
  struct Rx {
    int kind;  // 1 data, 2 error
    hal::codec::Frame f;
    hal::codec::BusErrors e;
  };
  std::deque<Rx>* rx;
  std::vector<hal::codec::Frame>* tx;
  FakePort(std::deque<Rx>* r, std::vector<hal::codec::Frame>* t) : rx(r), tx(t) {}
  bool send(const hal::codec::Frame& f) noexcept override {
    tx->push_back(f);
    return true;
  }
  int receive(hal::codec::Frame* f, hal::codec::BusErrors* e) noexcept override {
    if (rx->empty()) return 0;
    const Rx r = rx->front();
    rx->pop_front();
    *f = r.f;
    *e = r.e;
    return r.kind;
  }
};

struct CanFixture : ::testing::Test {
  std::deque<FakePort::Rx> rx;
  std::vector<hal::codec::Frame> tx;
  std::unique_ptr<hal::CanGates> cg;
  void SetUp() override {
    hal::CanGatesConfig c;
    c.n_gates = 2;
    c.node = {1, 2};
    c.gate_min_m = {0.0, 0.0};
    c.gate_max_m = {0.5, 0.5};
    cg = std::make_unique<hal::CanGates>(c, std::make_unique<FakePort>(&rx, &tx));
  }
  void status(int node, double m, std::uint16_t st = 0, std::uint8_t echo = 0) {
    hal::codec::Frame f;
    f.id = 0x180U + static_cast<std::uint32_t>(node);
    f.dlc = 8;
    const auto um = static_cast<std::int32_t>(std::lround(m * 1e6));
    for (int i = 0; i < 4; ++i)
      f.data[static_cast<std::size_t>(i)] =
          static_cast<std::uint8_t>((static_cast<std::uint32_t>(um) >> (8 * i)) & 0xFF);
    f.data[4] = static_cast<std::uint8_t>(st & 0xFF);
    f.data[5] = static_cast<std::uint8_t>(st >> 8);
    f.data[6] = echo;
    rx.push_back({1, f, {}});
  }
  void heartbeat(int node, std::uint8_t st = 0x05) {
    rx.push_back({1, hal::codec::encode_heartbeat(node, st), {}});
  }
  int count(std::uint32_t id) const {
    int n = 0;
    for (const auto& f : tx) n += f.id == id ? 1 : 0;
    return n;
  }
  const hal::codec::Frame* last(std::uint32_t id) const {
    for (auto it = tx.rbegin(); it != tx.rend(); ++it)
      if (it->id == id) return &*it;
    return nullptr;
  }
  void both_alive(double m1 = 0.2, double m2 = 0.3, std::uint8_t e1 = 0, std::uint8_t e2 = 0) {
    status(1, m1, 0, e1);
    status(2, m2, 0, e2);
    heartbeat(1);
    heartbeat(2);
  }
};
}  // namespace

TEST_F(CanFixture, StartsNodesSendsHeartbeatAndNothingUncommanded) {
  cg->start(0, /*thread=*/false);  // the test drives step() itself
  EXPECT_EQ(count(0x000), 2) << "NMT start to each node";
  EXPECT_EQ(tx[0].data[0], 0x01);
  cg->step(0);
  EXPECT_EQ(count(0x764), 1) << "the controller's own heartbeat (node 100)";
  cg->step(100 * kMs);
  EXPECT_EQ(count(0x764), 1) << "every 200 ms";
  cg->step(200 * kMs);
  EXPECT_EQ(count(0x764), 2);
  EXPECT_EQ(count(0x201) + count(0x202), 0) << "no command before the loop commands";
  EXPECT_EQ(cg->gate(0, 200 * kMs).quality, Quality::kBad) << "no status yet";
}

TEST_F(CanFixture, HeartbeatAndStatusTimeouts) {
  both_alive();
  cg->step(0);
  EXPECT_EQ(cg->gate(0, 0).quality, Quality::kGood);
  EXPECT_NEAR(cg->gate(1, 0).opening_m, 0.3, 1e-6);
  status(1, 0.2);
  status(2, 0.3);
  cg->step(400 * kMs);  // status fresh, heartbeat 400 ms old
  EXPECT_EQ(cg->gate(0, 400 * kMs).quality, Quality::kGood);
  status(1, 0.2);
  cg->step(700 * kMs);
  EXPECT_EQ(cg->gate(0, 700 * kMs).quality, Quality::kBad) << "heartbeat older than 600 ms";
  heartbeat(1);
  cg->step(800 * kMs);
  EXPECT_EQ(cg->gate(0, 800 * kMs).quality, Quality::kGood);
  EXPECT_EQ(cg->gate(1, 800 * kMs).quality, Quality::kBad) << "gate 2: status 500+ ms old";
}

TEST_F(CanFixture, PreOperationalNodeIsBadAndRestarted) {
  both_alive();
  cg->step(0);
  const int nmt0 = count(0x000);
  heartbeat(2, 0x7F);  // node 2 rebooted
  status(2, 0.3);
  cg->step(1500 * kMs);
  EXPECT_EQ(cg->gate(1, 1500 * kMs).quality, Quality::kBad);
  EXPECT_EQ(count(0x000), nmt0 + 1) << "NMT start sent again";
  EXPECT_EQ(last(0x000)->data[1], 2);
}

TEST_F(CanFixture, CommandsCarrySequenceAndEchoIsChecked) {
  both_alive();
  cg->step(0);
  cg->command(0, hal::GateCommand{0.25, true});
  cg->step(10 * kMs);
  ASSERT_NE(last(0x201), nullptr);
  const auto* f = last(0x201);
  EXPECT_EQ(f->data[4], hal::codec::kCtlEnable);
  EXPECT_EQ(f->data[6], 1) << "sequence 1";
  cg->step(50 * kMs);
  EXPECT_EQ(count(0x201), 1) << "unchanged: re-sent only after the refresh period";
  cg->step(120 * kMs);
  EXPECT_EQ(count(0x201), 2);
  EXPECT_EQ(last(0x201)->data[6], 1) << "a refresh keeps the sequence";
  both_alive(0.21, 0.3, /*echo*/ 0);
  cg->step(600 * kMs);  // 590 ms without the echo
  EXPECT_EQ(cg->gate(0, 600 * kMs).quality, Quality::kUncertain);
  EXPECT_EQ(cg->gate_health(0).echo_errors, 1u);
  both_alive(0.22, 0.3, /*echo*/ 1);
  cg->step(700 * kMs);
  EXPECT_EQ(cg->gate(0, 700 * kMs).quality, Quality::kGood);
  cg->halt_all();
  cg->step(710 * kMs);
  EXPECT_EQ(last(0x201)->data[4], hal::codec::kCtlHalt);
  EXPECT_EQ(last(0x201)->data[6], 2);
}

TEST_F(CanFixture, BusOffStopsCommandingUntilEveryGateIsReread) {
  both_alive();
  cg->command(0, hal::GateCommand{0.25, true});
  cg->step(0);
  const std::size_t sent = tx.size();
  hal::codec::BusErrors off;
  off.bus_off = true;
  rx.push_back({2, {}, off});
  cg->step(10 * kMs);
  EXPECT_EQ(tx.size(), sent) << "bus off: nothing sent";
  EXPECT_EQ(cg->gate(0, 10 * kMs).quality, Quality::kBad);
  EXPECT_FALSE(cg->command(0, hal::GateCommand{0.3, true})) << "the loop is told it cannot command";
  cg->step(400 * kMs);
  EXPECT_EQ(tx.size(), sent) << "still off: no heartbeat, no command";
  hal::codec::BusErrors re;
  re.restarted = true;
  rx.push_back({2, {}, re});
  both_alive(0.2, 0.3, 0, 0);
  status(2, 0.3);
  heartbeat(2);
  // gate 1 has not reported yet after the restart
  rx.erase(rx.begin() + 1);  // drop gate 1's status: only its heartbeat arrives
  cg->step(450 * kMs);
  EXPECT_EQ(cg->gate(0, 450 * kMs).quality, Quality::kBad) << "not re-read yet";
  EXPECT_EQ(tx.size(), sent) << "recovering: not commanding";
  status(1, 0.2, 0, 1);
  cg->step(500 * kMs);
  EXPECT_EQ(cg->gate(0, 500 * kMs).quality, Quality::kGood);
  EXPECT_GT(count(0x201), 1) << "commands resume";
  EXPECT_EQ(cg->bus_health().bus_off, 1u);
  EXPECT_EQ(cg->bus_health().restarted, 1u);
  EXPECT_TRUE(cg->bus_health().up);
}

TEST_F(CanFixture, MalformedUnknownAndImpossibleFramesAreCountedNeverUsed) {
  both_alive(0.2, 0.3);
  cg->step(0);
  hal::codec::Frame shortf;
  shortf.id = 0x181;
  shortf.dlc = 4;
  rx.push_back({1, shortf, {}});
  hal::codec::Frame unknown;
  unknown.id = 0x185;  // node 5 is not ours
  unknown.dlc = 8;
  rx.push_back({1, unknown, {}});
  status(1, 3.0);  // 3 m: impossible
  hal::codec::Frame hb;
  hb.id = 0x701;
  hb.dlc = 1;
  hb.data[0] = 0x42;  // not an NMT state
  rx.push_back({1, hb, {}});
  cg->step(10 * kMs);
  EXPECT_EQ(cg->gate_health(0).bad_replies, 2u);
  EXPECT_EQ(cg->gate_health(0).bad_values, 1u);
  EXPECT_EQ(cg->bus_health().unknown_frames, 1u);
  EXPECT_NEAR(cg->gate(0, 10 * kMs).opening_m, 0.2, 1e-6);
  EXPECT_EQ(cg->gate(0, 10 * kMs).quality, Quality::kGood);
}

// ---------------- found in review: defence in depth, shutdown, liveness ----------------
TEST_F(ModbusFixture, BadTargetsAreNeverWrittenTheGateIsHaltedInstead) {
  make(0, 1);
  set_f32(dev[21].ir, 0.2f);
  link->poll_once(0);
  link->command(0, hal::GateCommand{std::nan(""), true});
  link->poll_once(100 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt) << "NaN target: halted, not enabled";
  EXPECT_TRUE(std::isfinite(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst)));
  link->command(0, hal::GateCommand{7.0, true});
  link->poll_once(200 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt) << "outside the travel: halted";
  EXPECT_LE(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst), 0.5f);
  EXPECT_EQ(link->gate_health(0).write_errors, 2u);
}

TEST_F(ModbusFixture, AHaltHandedOverIsWrittenBeforeStopReturns) {
  make(0, 1);
  set_f32(dev[21].ir, 0.2f);
  link->poll_once(0);
  link->command(0, hal::GateCommand{0.25, true});
  link->poll_once(100 * kMs);
  EXPECT_TRUE(link->wait_written(0.1));
  link->halt_all();  // shutdown: no I/O cycle runs any more before stop()
  EXPECT_FALSE(link->wait_written(0.01));
  link->stop();
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt) << "stop() wrote the pending halt";
}

TEST_F(ModbusFixture, AHungLoopIsNotKeptAliveByTheIoThread) {
  hal::ModbusLinkConfig c;
  c.n_gates = 1;
  c.gate_unit[0] = 21;
  c.gate_max_m[0] = 0.5;
  c.loop_timeout_s = 0.02;
  dev[21];
  set_f32(dev[21].ir, 0.2f);
  link = std::make_unique<hal::ModbusLink>(c, std::make_unique<FakeIo>(&dev));
  link->poll_once(0);
  link->command(0, hal::GateCommand{0.25, true});
  link->loop_alive(hal::mono_ns());  // what FieldHal::write_outputs does every tick
  link->poll_once(10 * kMs);
  link->poll_once(20 * kMs);
  const int w = dev[21].writes;
  EXPECT_GE(w, 1);
  std::this_thread::sleep_for(std::chrono::milliseconds(60));  // the loop stops calling command()
  link->poll_once(100 * kMs);
  link->poll_once(110 * kMs);
  EXPECT_EQ(dev[21].writes, w)
      << "no rewrite of a dead loop's command: the actuator's loss-of-signal stop acts";
}

TEST_F(ModbusFixture, ATcpLinkThatOnlyTimesOutIsReconnected) {
  make(1, 0, /*retries=*/0);
  set_f32(dev[11].ir, 0.8f);
  link->poll_once(0);
  const int c0 = io->connects;
  dev[11].script = {MbError::kTimeout, MbError::kTimeout, MbError::kTimeout};
  for (int k = 1; k <= 3; ++k) link->poll_once(k * 100 * kMs);
  EXPECT_FALSE(link->connected()) << "three dead cycles: the connection is dropped";
  link->poll_once(1000 * kMs);
  EXPECT_EQ(io->connects, c0 + 1);
  EXPECT_TRUE(link->connected());
}

TEST_F(CanFixture, AHaltIsSentEvenWhenThePositionReadsJustOutsideTheTravel) {
  status(1, 0.505);  // 5 mm past the 0.5 m limit: accepted as a reading
  status(2, 0.3);
  heartbeat(1);
  heartbeat(2);
  cg->step(0);
  cg->command(0, hal::GateCommand{0.505, false});  // the loop's stop: "stay where you are"
  cg->step(10 * kMs);
  ASSERT_NE(last(0x201), nullptr) << "the halt must go out";
  EXPECT_EQ(last(0x201)->data[4], hal::codec::kCtlHalt);
  cg->command(0, hal::GateCommand{std::nan(""), true});
  cg->step(20 * kMs);
  EXPECT_EQ(last(0x201)->data[4], hal::codec::kCtlHalt) << "a NaN target halts the gate";
}

TEST_F(CanFixture, EchoIsCheckedWhileTheTargetKeepsChanging) {
  both_alive();
  cg->step(0);
  for (int k = 1; k <= 20; ++k) {  // a new target every 100 ms, never echoed
    cg->command(0, hal::GateCommand{0.2 + 0.001 * k, true});
    both_alive(0.2, 0.3, /*echo*/ 0, 0);
    cg->step(k * 100 * kMs);
  }
  EXPECT_EQ(cg->gate(0, 2000 * kMs).quality, Quality::kUncertain);
  EXPECT_GE(cg->gate_health(0).echo_errors, 1u);
}

TEST_F(CanFixture, OneDeadNodeDoesNotKeepTheBusDownAfterABusOff) {
  both_alive();
  cg->command(0, hal::GateCommand{0.25, true});
  cg->command(1, hal::GateCommand{0.3, true});
  cg->step(0);
  hal::codec::BusErrors off, re;
  off.bus_off = true;
  re.restarted = true;
  rx.push_back({2, {}, off});
  cg->step(10 * kMs);
  rx.push_back({2, {}, re});
  status(1, 0.2);
  heartbeat(1);  // node 2 never reports again
  cg->step(100 * kMs);
  EXPECT_FALSE(cg->bus_health().up) << "recovering: waiting for every gate";
  status(1, 0.2, 0, /*echo*/ 1);
  heartbeat(1);
  cg->step(2200 * kMs);
  EXPECT_TRUE(cg->bus_health().up) << "recovery timeout: the bus is up again";
  EXPECT_EQ(cg->gate(0, 2200 * kMs).quality, Quality::kGood);
  EXPECT_EQ(cg->gate(1, 2200 * kMs).quality, Quality::kBad) << "the dead node stays bad";
}

TEST(CanListenOnly, CommissioningSendsNothingAndStillReads) {
  std::deque<FakePort::Rx> rx;
  std::vector<hal::codec::Frame> tx;
  hal::CanGatesConfig c;
  c.n_gates = 1;
  c.node = {1};
  c.gate_max_m = {0.5};
  c.listen_only = true;
  hal::CanGates cg(c, std::make_unique<FakePort>(&rx, &tx));
  cg.start(0, false);
  rx.push_back({1, hal::codec::encode_heartbeat(1, 0x7F), {}});  // pre-operational, never started
  hal::codec::Frame st;
  st.id = 0x181;
  st.dlc = 8;
  rx.push_back({1, st, {}});
  cg.command(0, hal::GateCommand{0.1, true});
  cg.step(0);
  cg.step(500 * kMs);
  EXPECT_TRUE(tx.empty()) << "no NMT start, no heartbeat, no command";
  EXPECT_EQ(cg.gate(0, 0).quality, Quality::kGood) << "read without being operational";
}

TEST_F(CanFixture, AHungLoopStopsTheControllerHeartbeat) {
  hal::CanGatesConfig c;
  c.n_gates = 1;
  c.node = {1};
  c.gate_max_m = {0.5};
  c.loop_timeout_s = 0.02;
  cg = std::make_unique<hal::CanGates>(c, std::make_unique<FakePort>(&rx, &tx));
  cg->command(0, hal::GateCommand{0.2, true});
  cg->loop_alive(hal::mono_ns());  // what FieldHal::write_outputs does every tick
  cg->step(0);
  EXPECT_EQ(count(0x764), 1);
  std::this_thread::sleep_for(std::chrono::milliseconds(60));  // the loop stops calling command()
  cg->step(400 * kMs);
  cg->step(800 * kMs);
  EXPECT_EQ(count(0x764), 1) << "no heartbeat for a dead loop: the actuators stop on loss of signal";
  EXPECT_EQ(count(0x201), 1) << "and no command refresh";
}

TEST_F(ModbusFixture, AGateInLocalGetsNeitherEnableNorHalt) {
  make(0, 1);
  set_f32(dev[21].ir, 0.2f);
  dev[21].ir[2] = hal::codec::kStLocal;
  link->poll_once(0);
  link->command(0, hal::GateCommand{0.2, false});  // the loop leaves a local gate alone
  link->poll_once(100 * kMs);
  link->poll_once(200 * kMs);
  EXPECT_EQ(dev[21].hr[2], 0) << "control word 0: the local operator is in charge";
  dev[21].ir[2] = 0;  // back to remote
  link->poll_once(300 * kMs);
  link->poll_once(400 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt);
}

TEST_F(CanFixture, AGateInLocalGetsNeitherEnableNorHalt) {
  status(1, 0.2, hal::codec::kStLocal);
  status(2, 0.3);
  heartbeat(1);
  heartbeat(2);
  cg->step(0);
  cg->command(0, hal::GateCommand{0.2, false});
  cg->step(10 * kMs);
  ASSERT_NE(last(0x201), nullptr);
  EXPECT_EQ(last(0x201)->data[4], 0) << "control word 0 for a gate in local";
}

// The CAN interface itself goes away (a USB adapter unplugged: ENODEV) and comes back.
namespace {
struct FlakyPort final : hal::CanPort {
  std::deque<FakePort::Rx>* rx;
  std::vector<hal::codec::Frame>* tx;
  bool ok = true;
  int reopens = 0;
  bool reopen_works = false;
  FlakyPort(std::deque<FakePort::Rx>* r, std::vector<hal::codec::Frame>* t) : rx(r), tx(t) {}
  bool send(const hal::codec::Frame& f) noexcept override {
    if (!ok) return false;
    tx->push_back(f);
    return true;
  }
  int receive(hal::codec::Frame* f, hal::codec::BusErrors* e) noexcept override {
    if (!ok || rx->empty()) return 0;
    const auto r = rx->front();
    rx->pop_front();
    *f = r.f;
    *e = r.e;
    return r.kind;
  }
  bool link_ok() const noexcept override { return ok; }
  bool reopen(std::string*) override {
    ++reopens;
    if (reopen_works) ok = true;
    return reopen_works;
  }
};
}  // namespace

TEST_F(CanFixture, AVanishedInterfaceIsReopenedAndTheGatesRereadBeforeCommanding) {
  hal::CanGatesConfig c;
  c.n_gates = 2;
  c.node = {1, 2};
  c.gate_max_m = {0.5, 0.5};
  auto p = std::make_unique<FlakyPort>(&rx, &tx);
  FlakyPort* fp = p.get();
  cg = std::make_unique<hal::CanGates>(c, std::move(p));
  both_alive();
  cg->command(0, hal::GateCommand{0.25, true});
  cg->step(0);
  ASSERT_EQ(cg->gate(0, 0).quality, Quality::kGood);
  fp->ok = false;  // unplugged
  cg->step(10 * kMs);
  EXPECT_EQ(cg->gate(0, 10 * kMs).quality, Quality::kBad);
  EXPECT_FALSE(cg->bus_health().up);
  EXPECT_EQ(cg->bus_health().link_down, 1u);
  EXPECT_EQ(fp->reopens, 1);
  cg->step(500 * kMs);
  EXPECT_EQ(fp->reopens, 1) << "at most one reopen a second";
  fp->reopen_works = true;  // plugged in again
  const std::size_t sent = tx.size();
  cg->step(1100 * kMs);
  EXPECT_EQ(fp->reopens, 2);
  EXPECT_EQ(tx.size(), sent) << "reopened, but no command before the gates are re-read";
  both_alive(0.2, 0.3, 1, 0);
  cg->step(1200 * kMs);
  EXPECT_TRUE(cg->bus_health().up);
  EXPECT_EQ(cg->gate(0, 1200 * kMs).quality, Quality::kGood);
}

// ---------------- the Modbus TCP server's admission of a new connection (pure) ----------------

TEST(ModbusServerAdmission, AnActiveClientIsNeverDroppedForANewcomerOfAnotherAddress) {
  using hal::mb::admit_connection;
  using hal::mb::ConnectionView;
  constexpr std::int64_t s = 1'000'000'000;
  const std::int64_t now = 100 * s;
  const double after = 10.0;  // evict_idle_after_s
  // Below both limits: admitted, nobody evicted.
  std::vector<ConnectionView> c{{1, true, now - s}};
  auto a = admit_connection(c, 2, now, 4, 2, after);
  EXPECT_TRUE(a.admit);
  EXPECT_EQ(a.evict, -1);
  // Full of active clients (a request within evict_idle_after_s) and fresh idle ones: refused.
  c = {{1, true, now - s / 10}, {2, false, now - s}, {2, false, now - s}, {3, false, now}};
  a = admit_connection(c, 4, now, 4, 2, after);
  EXPECT_FALSE(a.admit) << "a newcomer of another address evicted someone not idle for 10 s";
  // The same from address 3, which holds one of them: its own makes room, not the active client.
  a = admit_connection(c, 3, now, 4, 2, after);
  EXPECT_TRUE(a.admit);
  EXPECT_EQ(a.evict, 3);
  // Once idle for longer than evict_idle_after_s: never used first, then the longest idle.
  c = {{1, true, now - s / 10}, {2, true, now - 50 * s}, {3, false, now - 11 * s}, {5, false, now - 12 * s}};
  a = admit_connection(c, 4, now, 4, 2, after);
  EXPECT_TRUE(a.admit);
  EXPECT_EQ(a.evict, 3) << "the never-used connection idle longest, before a used one idle longer";
  c[2].used = c[3].used = true;
  c[2].idle_since_ns = c[3].idle_since_ns = now - s;
  a = admit_connection(c, 4, now, 4, 2, after);
  EXPECT_EQ(a.evict, 1) << "no never-used one past the threshold: the longest idle";
  c[1].idle_since_ns = now - 9 * s;
  EXPECT_FALSE(admit_connection(c, 4, now, 4, 2, after).admit) << "9 s idle is not 10";
}

TEST(ModbusServerAdmission, PerAddressCapsCannotBePooledToEvictOthers) {
  using hal::mb::admit_connection;
  using hal::mb::ConnectionView;
  constexpr std::int64_t s = 1'000'000'000;
  const std::int64_t now = 100 * s;
  // Address 7 at its cap (2): it gives up its own idlest connection, even though address 1's is
  // idle for longer and the server has room.
  std::vector<ConnectionView> c{{1, false, now - 60 * s}, {7, true, now - 2 * s}, {7, false, now - s}};
  auto a = admit_connection(c, 7, now, 8, 2, 10.0);
  EXPECT_TRUE(a.admit);
  EXPECT_EQ(a.evict, 2) << "its never-used one";
  c[2].used = true;
  a = admit_connection(c, 7, now, 8, 2, 10.0);
  EXPECT_EQ(a.evict, 1) << "both used: its longest idle";
  // Two addresses at their caps fill the server with busy clients: a third address is refused, and
  // each of the two can only replace its own.
  c = {{1, true, now}, {1, true, now}, {2, true, now}, {2, true, now}};
  EXPECT_FALSE(admit_connection(c, 3, now, 4, 2, 10.0).admit);
  a = admit_connection(c, 2, now, 4, 2, 10.0);
  EXPECT_TRUE(a.admit);
  EXPECT_GE(a.evict, 2);
  a = admit_connection(c, 1, now, 4, 2, 10.0);
  EXPECT_LE(a.evict, 1);
  EXPECT_GE(a.evict, 0);
}

// ---------------- issue 20 item 11: a halt never invents a position ----------------
// `acequia safe-stop` (and any shutdown) halts every gate; one whose opening it could not read used
// to get the closed end of travel as its target (the site's min opening, 0.05 m on PAC-UPC): a drive
// that acts on a target write, or is enabled before a new target arrives, would close its gate.
TEST_F(ModbusFixture, AHaltNeverWritesATargetForAGateWhoseOpeningIsUnknown) {
  make(0, 2);
  set_f32(dev[21].ir, 0.3f);
  dev[22].unreadable = true;
  hal::codec::put_f32(0.2f, hal::codec::WordOrder::kHighFirst, dev[22].hr.data());  // its drive's target
  link->poll_once(0);
  ASSERT_EQ(link->gate(0, 0).quality, Quality::kGood);
  ASSERT_EQ(link->gate(1, 0).quality, Quality::kBad) << "gate 2 never read";
  link->halt_all();  // what safe-stop and shutdown do
  link->poll_once(100 * kMs);
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt);
  EXPECT_FLOAT_EQ(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst), 0.3f)
      << "a gate read: halted where it stands";
  ASSERT_EQ(dev[22].writes, 1) << "the halt still goes out";
  EXPECT_EQ(dev[22].hr[2], hal::codec::kCtlHalt) << "halt, enable off";
  EXPECT_EQ(dev[22].last_write_addr, 2) << "the control word only";
  EXPECT_EQ(dev[22].last_write_n, 1) << "the control word only";
  EXPECT_FLOAT_EQ(hal::codec::get_f32(dev[22].hr.data(), hal::codec::WordOrder::kHighFirst), 0.2f)
      << "no target written: the drive keeps its own";
  EXPECT_TRUE(link->wait_written(0.01)) << "the halt counts as written";
}

TEST_F(ModbusFixture, AHaltHandedOverAtShutdownToAnUnreadGateIsTheControlWordOnly) {
  make(0, 1);
  dev[21].unreadable = true;
  hal::codec::put_f32(0.2f, hal::codec::WordOrder::kHighFirst, dev[21].hr.data());
  link->poll_once(0);  // connected; the gate does not answer reads
  link->halt_all();    // shutdown: no I/O cycle runs any more; stop() writes what is pending
  link->stop();
  EXPECT_EQ(dev[21].writes, 1);
  EXPECT_EQ(dev[21].last_write_addr, 2);
  EXPECT_EQ(dev[21].last_write_n, 1) << "the control word only";
  EXPECT_EQ(dev[21].hr[2], hal::codec::kCtlHalt);
  EXPECT_FLOAT_EQ(hal::codec::get_f32(dev[21].hr.data(), hal::codec::WordOrder::kHighFirst), 0.2f);
}

TEST(CanSafeStop, AHaltNeverSendsATargetForAGateWhoseOpeningIsUnknown) {
  std::deque<FakePort::Rx> rx;
  std::vector<hal::codec::Frame> tx;
  hal::CanGatesConfig c;
  c.n_gates = 2;
  c.node = {1, 2};
  c.gate_min_m = {0.05, 0.05};  // PAC-UPC's closed end of travel
  c.gate_max_m = {0.5, 0.5};
  hal::CanGates cg(c, std::make_unique<FakePort>(&rx, &tx));
  hal::codec::Frame st;
  st.id = 0x181;
  st.dlc = 8;
  st.data = {0x40, 0x0D, 0x03, 0x00, 0, 0, 0, 0};  // 200000 um = 0.2 m
  rx.push_back({1, st, {}});
  rx.push_back({1, hal::codec::encode_heartbeat(1, 0x05), {}});
  rx.push_back({1, hal::codec::encode_heartbeat(2, 0x05), {}});  // node 2 alive, its status never read
  cg.step(0);
  cg.halt_all();
  cg.step(10 * kMs);
  auto last = [&](std::uint32_t id) -> const hal::codec::Frame* {
    for (auto it = tx.rbegin(); it != tx.rend(); ++it)
      if (it->id == id) return &*it;
    return nullptr;
  };
  auto target_um = [](const hal::codec::Frame& f) {
    return static_cast<std::int32_t>(
        static_cast<std::uint32_t>(f.data[0]) | (static_cast<std::uint32_t>(f.data[1]) << 8) |
        (static_cast<std::uint32_t>(f.data[2]) << 16) | (static_cast<std::uint32_t>(f.data[3]) << 24));
  };
  const hal::codec::Frame* f1 = last(0x201);
  ASSERT_NE(f1, nullptr);
  EXPECT_EQ(f1->data[4], hal::codec::kCtlHalt);
  EXPECT_EQ(target_um(*f1), 200000) << "a gate read: halted where it stands";
  const hal::codec::Frame* f2 = last(0x202);
  ASSERT_NE(f2, nullptr) << "the halt still goes out";
  EXPECT_EQ(f2->data[4] & hal::codec::kCtlEnable, 0) << "enable off";
  EXPECT_NE(f2->data[4] & hal::codec::kCtlHalt, 0) << "halt";
  EXPECT_NE(f2->data[4] & hal::codec::kCtlNoTarget, 0)
      << "bit 2, no target: the target field is not a target";
  EXPECT_EQ(target_um(*f2), hal::codec::kNoTargetUm)
      << "the target field outside every travel, never the closed end";
  EXPECT_NE(target_um(*f2), 50000) << "the closed end of travel was sent as a target";
  EXPECT_TRUE(cg.wait_sent(0.01));
}

TEST(CommandBoxHalt, AHaltWithoutAKnownPositionCarriesNoTarget) {
  hal::CommandBox b;
  std::array<double, hal::kMaxGates> lo{}, hi{};
  lo.fill(0.05);
  hi.fill(0.5);
  b.set_travel(2, lo, hi);
  b.halt(0, std::nan(""));  // never commanded, never read
  hal::BusCommand c;
  ASSERT_TRUE(b.take(0, &c));
  EXPECT_NE(c.control & hal::codec::kCtlHalt, 0);
  EXPECT_NE(c.control & hal::codec::kCtlNoTarget, 0) << "no target";
  EXPECT_NE(c.target_m, 0.05) << "never the closed end of travel";
  b.halt(1, 0.3);  // never commanded, read at 0.3 m
  ASSERT_TRUE(b.take(1, &c));
  EXPECT_EQ(c.control, hal::codec::kCtlHalt);
  EXPECT_DOUBLE_EQ(c.target_m, 0.3);
  // Commanded once: the halt keeps the loop's last target (the loop limits it to the travel).
  b.put(1, hal::GateCommand{0.25, true});
  b.halt(1, std::nan(""));
  ASSERT_TRUE(b.take(1, &c));
  EXPECT_EQ(c.control, hal::codec::kCtlHalt);
  EXPECT_DOUBLE_EQ(c.target_m, 0.25);
  // A non-finite target before any command (the loop's limiter prevents it): halt, no target.
  hal::CommandBox b2;
  b2.set_travel(1, lo, hi);
  EXPECT_FALSE(b2.put(0, hal::GateCommand{std::nan(""), true}));
  ASSERT_TRUE(b2.take(0, &c));
  EXPECT_NE(c.control & hal::codec::kCtlNoTarget, 0) << "no target";
  EXPECT_EQ(c.control & hal::codec::kCtlEnable, 0) << "not enabled";
  // A halt at a "position" far outside the travel is no position: no target, not the clamped end.
  hal::CommandBox b3;
  b3.set_travel(1, lo, hi);
  EXPECT_FALSE(b3.put(0, hal::GateCommand{-5.0, false}));
  ASSERT_TRUE(b3.take(0, &c));
  EXPECT_NE(c.control & hal::codec::kCtlNoTarget, 0) << "-5 m was clamped to the closed end";
  EXPECT_FALSE(b3.put(0, hal::GateCommand{0.505, false})) << "just outside: counted";
  ASSERT_TRUE(b3.take(0, &c));
  EXPECT_EQ(c.control, hal::codec::kCtlHalt) << "a reading 5 mm past the travel: halted there, clamped";
  EXPECT_DOUBLE_EQ(c.target_m, 0.5);
}
