// Device register maps as data: the shipped profile files say what the built-in defaults say; a
// second vendor's layout (other addresses, types, word order, scaling, bits, holding-table reads)
// is read and written correctly by ModbusLink over a fake bus; a wrong word order is a bad value
// with a hint, never a good reading.
#include <gtest/gtest.h>

#include <cmath>
#include <map>
#include <vector>

#include "acequia/formats/device_profile_file.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/hal/device_profile.hpp"
#include "acequia/hal/modbus_link.hpp"

using namespace acequia;
using hal::MbError;

namespace {
const std::string kSrc = ACEQUIA_SOURCE_DIR;

struct Regs {
  std::vector<std::uint16_t> ir = std::vector<std::uint16_t>(256, 0), hr = std::vector<std::uint16_t>(256, 0);
  int writes = 0;
};
struct MapIo final : hal::ModbusIo {
  std::map<int, Regs>* dev;
  explicit MapIo(std::map<int, Regs>* d) : dev(d) {}
  bool connect(std::string*) override { return true; }
  void close() override {}
  void flush() override {}
  MbError read(std::vector<std::uint16_t>& t, int unit, int addr, int n, std::uint16_t* out) {
    if (dev->count(unit) == 0) return MbError::kTimeout;
    for (int i = 0; i < n; ++i) out[i] = t[static_cast<std::size_t>(addr) + static_cast<std::size_t>(i)];
    return MbError::kOk;
  }
  MbError read_input_registers(int unit, int addr, int n, std::uint16_t* out, int*) override {
    return dev->count(unit) ? read((*dev)[unit].ir, unit, addr, n, out) : MbError::kTimeout;
  }
  MbError read_holding_registers(int unit, int addr, int n, std::uint16_t* out, int*) override {
    return dev->count(unit) ? read((*dev)[unit].hr, unit, addr, n, out) : MbError::kTimeout;
  }
  MbError write_registers(int unit, int addr, int n, const std::uint16_t* v, int*) override {
    if (dev->count(unit) == 0) return MbError::kTimeout;
    auto& d = (*dev)[unit];
    ++d.writes;
    for (int i = 0; i < n; ++i) d.hr[static_cast<std::size_t>(addr) + static_cast<std::size_t>(i)] = v[i];
    return MbError::kOk;
  }
};
}  // namespace

TEST(DeviceProfiles, ShippedFilesAreTheBuiltInDefaults) {
  const auto s = formats::load_sensor_profile(kSrc + "/deploy/devices/acequia-level-sensor.toml");
  const auto g = formats::load_gate_profile(kSrc + "/deploy/devices/acequia-gate-actuator.toml");
  EXPECT_TRUE(formats::same_map(s, hal::SensorProfile{}));
  EXPECT_TRUE(formats::same_map(g, hal::GateProfile{}));
  // ... and the comparison can fail.
  auto other = formats::load_gate_profile(kSrc + "/tests/data/devices/othervendor-gate-actuator.toml");
  EXPECT_FALSE(formats::same_map(other, hal::GateProfile{}));
}

TEST(DeviceProfiles, BadFilesAreRefusedNamingTheKey) {
  const std::string good =
      "[profile]\nname = \"x\"\nkind = \"level-sensor\"\n[level]\ntable = \"input\"\naddress = 0\ntype = "
      "\"int16\"\n";
  EXPECT_NO_THROW(formats::parse_sensor_profile("p.toml", good));
  auto refused = [](const std::string& text, const std::string& what) {
    try {
      formats::parse_sensor_profile("p.toml", text);
      ADD_FAILURE() << "accepted: " << text;
    } catch (const formats::ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
  };
  refused(good + "[status]\naddress = 1\nfault_bit = 16\n", "status.fault_bit must be in -1..15");
  refused(good + "[status]\naddress = 1\nfault_bit = 2\nout_of_range_bit = 2\n", "are the same bit");
  refused(good + "[counter]\naddress = 1\ntype = \"float32\"\n", "counter must be a 16-bit register");
  auto with = [&](const std::string& from, const std::string& to) {
    std::string t = good;
    t.replace(t.find(from), from.size(), to);
    return t;
  };
  refused(with("int16", "int64"), "level.type must be float32, int32, uint32, int16 or uint16");
  refused(with("level-sensor", "gate-actuator"), "profile.kind must be \"level-sensor\"");
  refused(good + "[level2]\n", "level2 is not a known key");
  refused(good + "[status]\naddress = 200\n", "within 125 registers");
}

// Issue 20, item 8: no two fields of one table share a register (a level float over its status word
// and counter decodes them as a level; a target over the control word writes one into the other; a
// position over the target reads the command back as the measurement); refused naming both fields.
TEST(DeviceProfiles, OverlappingFieldsAreRefusedNamingBoth) {
  const std::string sensor =
      "[profile]\nname = \"x\"\nkind = \"level-sensor\"\n[level]\ntable = \"input\"\naddress = 0\ntype = "
      "\"float32\"\n";
  auto sensor_refused = [&](const std::string& more, const std::string& what) {
    try {
      formats::parse_sensor_profile("s.toml", sensor + more);
      ADD_FAILURE() << "accepted: " << more;
    } catch (const formats::ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
  };
  sensor_refused(
      "[status]\naddress = 1\n[counter]\naddress = 2\n",
      "s.toml: profile level and status overlap: level takes input registers 0..1, status takes input "
      "register 1");
  sensor_refused("[status]\naddress = 2\n[counter]\naddress = 1\n", "level and counter overlap");
  sensor_refused("[status]\naddress = 5\n[counter]\naddress = 5\n", "status and counter overlap");
  // The same registers in the other table are other registers.
  EXPECT_NO_THROW(
      formats::parse_sensor_profile("s.toml", sensor + "[status]\ntable = \"holding\"\naddress = 0\n"));
  const std::string gate = formats::read_file(kSrc + "/deploy/devices/acequia-gate-actuator.toml");
  auto gate_refused = [&](const std::string& from, const std::string& to, const std::string& what) {
    std::string t = gate;
    const auto pos = t.find(from);
    ASSERT_NE(pos, std::string::npos) << from;
    t.replace(pos, from.size(), to);
    try {
      formats::parse_gate_profile("g.toml", t);
      ADD_FAILURE() << "accepted: " << to;
    } catch (const formats::ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
  };
  gate_refused(
      "[control]\ntable = \"holding\"\naddress = 2", "[control]\ntable = \"holding\"\naddress = 1",
      "target and control overlap: target takes holding registers 0..1, control takes holding register 1");
  gate_refused("[position]\ntable = \"input\"\naddress = 0", "[position]\ntable = \"holding\"\naddress = 0",
               "target and position overlap");
  gate_refused("[echo]\ntable = \"input\"\naddress = 3", "[echo]\ntable = \"input\"\naddress = 2",
               "status and echo overlap");
  gate_refused("[status]\ntable = \"input\"\naddress = 2", "[status]\ntable = \"input\"\naddress = 1",
               "position and status overlap");
  // The shipped and the other vendor's profiles have none.
  for (const char* f :
       {"/deploy/devices/acequia-level-sensor.toml", "/tests/data/devices/othervendor-level-sensor.toml"})
    EXPECT_NO_THROW(formats::load_sensor_profile(kSrc + f)) << f;
  for (const char* f :
       {"/deploy/devices/acequia-gate-actuator.toml", "/tests/data/devices/othervendor-gate-actuator.toml"})
    EXPECT_NO_THROW(formats::load_gate_profile(kSrc + f)) << f;
}

TEST(DeviceProfiles, AnotherVendorsLayoutIsReadAndWrittenThroughTheProfile) {
  std::map<int, Regs> dev;
  dev[31] = Regs{};
  dev[41] = Regs{};
  hal::ModbusLinkConfig c;
  c.n_sensors = 1;
  c.sensor_unit[0] = 31;
  c.sensor_min_m[0] = 0.0;
  c.sensor_max_m[0] = 1.5;
  c.n_gates = 1;
  c.gate_unit[0] = 41;
  c.gate_min_m[0] = 0.05;
  c.gate_max_m[0] = 0.55;
  c.sensor_profile = formats::load_sensor_profile(kSrc + "/tests/data/devices/othervendor-level-sensor.toml");
  c.gate_profile = formats::load_gate_profile(kSrc + "/tests/data/devices/othervendor-gate-actuator.toml");
  // The sensor: level 0.8123 m = 8123 tenths of a mm as int32 low word first in holding 40..41,
  // fault bit 3 of holding 50.
  const std::int32_t mm = 8123;
  dev[31].hr[40] = static_cast<std::uint16_t>(static_cast<std::uint32_t>(mm) & 0xFFFF);
  dev[31].hr[41] = static_cast<std::uint16_t>(static_cast<std::uint32_t>(mm) >> 16);
  // The gate: opening 0.3123 m = 3123 tenths of a mm at input 100, status 101 (bit 8 moving), echo 105.
  dev[41].ir[100] = 3123;
  dev[41].ir[101] = 1U << 8;
  dev[41].ir[105] = 7;
  auto io = std::make_unique<MapIo>(&dev);
  hal::ModbusLink link(c, std::move(io));
  link.poll_once(1'000'000);
  const auto l = link.level(0, 1'000'000);
  EXPECT_EQ(l.quality, hal::Quality::kGood);
  EXPECT_NEAR(l.level_m, 0.8123, 1e-12);
  const auto g = link.gate(0, 1'000'000);
  EXPECT_EQ(g.quality, hal::Quality::kGood);
  EXPECT_NEAR(g.opening_m, 0.3123, 1e-12);
  EXPECT_TRUE(g.moving);
  EXPECT_FALSE(g.fault);
  // A command goes to holding 10 (target, uint16 0.1 mm) and holding 20 (control: enable = bit 4):
  // two writes, as the fields are not contiguous.
  hal::GateCommand cmd;
  cmd.target_m = 0.3456;
  cmd.enable = true;
  link.command(0, cmd);
  link.poll_once(2'000'000);
  EXPECT_EQ(dev[41].hr[10], 3456);
  EXPECT_EQ(dev[41].hr[20], 1U << 4);
  EXPECT_EQ(dev[41].writes, 2);
  // The fault reset is the profile's bit 15.
  cmd.fault_reset = true;
  link.command(0, cmd);
  link.poll_once(3'000'000);
  EXPECT_EQ(dev[41].hr[20], (1U << 4) | (1U << 15));
  // The sensor's fault bit (3) makes the reading bad.
  dev[31].hr[50] = 1U << 3;
  link.poll_once(4'000'000);
  EXPECT_EQ(link.level(0, 4'000'000).quality, hal::Quality::kBad);
}

TEST(DeviceProfiles, AWrongWordOrderIsABadValueWithAHintNeverAGoodReading) {
  std::map<int, Regs> dev;
  dev[11] = Regs{};
  hal::ModbusLinkConfig c;
  c.n_sensors = 1;
  c.sensor_unit[0] = 11;
  c.sensor_min_m[0] = 0.0;
  c.sensor_max_m[0] = 1.5;
  c.word_order = hal::codec::WordOrder::kLowFirst;  // the link says low first ...
  hal::codec::put_f32(0.80F, hal::codec::WordOrder::kHighFirst,
                      dev[11].ir.data());  // ... the device is high first
  hal::ModbusLink link(c, std::make_unique<MapIo>(&dev));
  link.poll_once(1'000'000);
  const auto l = link.level(0, 1'000'000);
  EXPECT_EQ(l.quality, hal::Quality::kBad);
  const auto h = link.sensor_health(0);
  EXPECT_EQ(h.ok, 0U);
  EXPECT_EQ(h.bad_values, 1U);
  const std::string why = link.sensor_problem(0);
  EXPECT_NE(why.find("level 1 reads"), std::string::npos) << why;
  EXPECT_NE(why.find("check word_order (the other order reads 0.8000 m)"), std::string::npos) << why;
  // Once the setting is right, the reading is good and the hint is gone.
  hal::ModbusLinkConfig ok = c;
  ok.word_order = hal::codec::WordOrder::kHighFirst;
  hal::ModbusLink link2(ok, std::make_unique<MapIo>(&dev));
  link2.poll_once(1'000'000);
  EXPECT_EQ(link2.level(0, 1'000'000).quality, hal::Quality::kGood);
  EXPECT_EQ(link2.sensor_health(0).ok, 1U);
  EXPECT_TRUE(link2.sensor_problem(0).empty());
}

TEST(DeviceProfiles, FieldCodecsRoundTripAndRefuseWhatCannotBeRepresented) {
  hal::RegField f{true, hal::RegTable::kHolding, 5, hal::RegType::kInt16, hal::FieldOrder::kLink, 0.001, 0.0};
  std::vector<std::uint16_t> r(16, 0);
  const hal::RegSpan whole{0, 16};
  EXPECT_TRUE(hal::encode_field(f, -1.234, r.data(), whole, hal::codec::WordOrder::kHighFirst));
  EXPECT_NEAR(hal::decode_field(f, r.data(), whole, hal::codec::WordOrder::kHighFirst), -1.234, 1e-12);
  EXPECT_FALSE(hal::encode_field(f, 40.0, r.data(), whole, hal::codec::WordOrder::kHighFirst));  // > 32.767
  EXPECT_FALSE(hal::encode_field(f, std::nan(""), r.data(), whole, hal::codec::WordOrder::kHighFirst));
  hal::RegField u{true, hal::RegTable::kInput, 2, hal::RegType::kUint32, hal::FieldOrder::kLowFirst, 1e-4,
                  0.5};
  EXPECT_TRUE(hal::encode_field(u, 0.9, r.data(), whole, hal::codec::WordOrder::kHighFirst));
  EXPECT_NEAR(hal::decode_field(u, r.data(), whole, hal::codec::WordOrder::kHighFirst), 0.9, 1e-12);
  hal::GateProfile p;
  p.enable_bit = 4;
  p.fault_reset_bit = 15;
  p.halt_bit = -1;
  EXPECT_EQ(hal::device_control(p, hal::codec::kCtlEnable | hal::codec::kCtlHalt), 1U << 4);  // no halt bit
  EXPECT_EQ(hal::canonical_control(p, (1U << 4) | (1U << 15)),
            hal::codec::kCtlEnable | hal::codec::kCtlFaultReset);
}
