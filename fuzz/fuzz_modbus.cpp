// The Modbus client side (hal): the register codecs (codec::get/put_u32/f32) and the device-profile
// decoding, driven through the real poller (hal::ModbusLink::poll_once) on a fake link whose every
// reply -- outcome and register contents -- comes from the fuzzer's bytes. After each cycle every
// level and gate sample must be finite when it is not bad, and a gate position must lie within the
// travel (the backend's own promise, docs/SAFETY.md "impossible gate position").
#include <fuzzer/FuzzedDataProvider.h>

#include <cmath>
#include <cstdlib>
#include <memory>

#include "acequia/hal/codec.hpp"
#include "acequia/hal/device_profile.hpp"
#include "acequia/hal/modbus_io.hpp"
#include "acequia/hal/modbus_link.hpp"

namespace {
using acequia::hal::MbError;
namespace codec = acequia::hal::codec;

struct FuzzIo final : acequia::hal::ModbusIo {
  FuzzedDataProvider* in;
  explicit FuzzIo(FuzzedDataProvider* p) : in(p) {}
  bool connect(std::string* err) override {
    if (in->ConsumeIntegralInRange<int>(0, 15) == 0) {
      *err = "refused";
      return false;
    }
    return true;
  }
  void close() override {}
  MbError outcome(int* exc) {
    const int k = in->ConsumeIntegralInRange<int>(0, 9);
    switch (k) {
      case 1:
        return MbError::kTimeout;
      case 2:
        *exc = in->ConsumeIntegral<std::uint8_t>();
        return MbError::kException;
      case 3:
        return MbError::kBadReply;
      case 4:
        return MbError::kLinkLost;
      case 5:
        return MbError::kOther;
      default:
        return MbError::kOk;
    }
  }
  MbError read(int n, std::uint16_t* out, int* exc) {
    const MbError e = outcome(exc);
    if (e == MbError::kOk)
      for (int i = 0; i < n; ++i) out[i] = in->ConsumeIntegral<std::uint16_t>();
    return e;
  }
  MbError read_input_registers(int, int, int n, std::uint16_t* out, int* exc) override {
    return read(n, out, exc);
  }
  MbError read_holding_registers(int, int, int n, std::uint16_t* out, int* exc) override {
    return read(n, out, exc);
  }
  MbError write_registers(int, int, int, const std::uint16_t*, int* exc) override { return outcome(exc); }
  void flush() override {}
};

acequia::hal::RegField field(FuzzedDataProvider& in, acequia::hal::RegField f) {
  // Types, word orders and scalings of real devices, on the shipped addresses.
  f.type = static_cast<acequia::hal::RegType>(in.ConsumeIntegralInRange<int>(0, 4));
  f.order = static_cast<acequia::hal::FieldOrder>(in.ConsumeIntegralInRange<int>(0, 2));
  constexpr double kScales[] = {1.0, 1e-3, 1e-4, 1e-6, 0.01};
  f.scale = kScales[in.ConsumeIntegralInRange<int>(0, 4)];
  return f;
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  FuzzedDataProvider in(data, size);
  // The plain codecs: a float survives put/get in either word order.
  {
    const auto o = in.ConsumeBool() ? codec::WordOrder::kHighFirst : codec::WordOrder::kLowFirst;
    const std::uint32_t raw = in.ConsumeIntegral<std::uint32_t>();
    std::uint16_t r[2];
    codec::put_u32(raw, o, r);
    if (codec::get_u32(r, o) != raw) std::abort();
    float f;
    static_assert(sizeof f == sizeof raw);
    __builtin_memcpy(&f, &raw, sizeof f);
    codec::put_f32(f, o, r);
    const float g = codec::get_f32(r, o);
    if (!std::isnan(f) && g != f) std::abort();
  }
  acequia::hal::ModbusLinkConfig c;
  c.n_sensors = in.ConsumeIntegralInRange<int>(0, 3);
  c.n_gates = in.ConsumeIntegralInRange<int>(c.n_sensors == 0 ? 1 : 0, 3);
  c.word_order = in.ConsumeBool() ? codec::WordOrder::kHighFirst : codec::WordOrder::kLowFirst;
  for (int i = 0; i < 3; ++i) {
    const auto u = static_cast<std::size_t>(i);
    c.sensor_unit[u] = 11 + i;
    c.sensor_min_m[u] = 0.0;
    c.sensor_max_m[u] = 2.0;
    c.gate_unit[u] = 21 + i;
    c.gate_min_m[u] = 0.0;
    c.gate_max_m[u] = 0.5;
  }
  if (in.ConsumeBool()) {
    c.sensor_profile.level = field(in, c.sensor_profile.level);
    c.gate_profile.position = field(in, c.gate_profile.position);
    if (!acequia::hal::check_profile(c.sensor_profile).empty() ||
        !acequia::hal::check_profile(c.gate_profile).empty())
      return 0;
  }
  acequia::hal::ModbusLink link(c, std::make_unique<FuzzIo>(&in));
  std::int64_t now = 1'000'000'000;
  for (int cycle = 0; cycle < 32 && in.remaining_bytes() > 0; ++cycle) {
    if (c.n_gates > 0 && in.ConsumeBool()) {
      acequia::hal::GateCommand gc;
      gc.target_m = in.ConsumeFloatingPoint<double>();
      gc.enable = in.ConsumeBool();
      gc.fault_reset = in.ConsumeBool();
      link.command(in.ConsumeIntegralInRange<int>(0, c.n_gates - 1), gc);
      link.loop_alive(now);
    }
    link.poll_once(now);
    for (int i = 0; i < c.n_sensors; ++i) {
      const auto s = link.level(i, now);
      if (s.quality != acequia::hal::Quality::kBad && !std::isfinite(s.level_m)) std::abort();
    }
    for (int i = 0; i < c.n_gates; ++i) {
      const auto g = link.gate(i, now);
      if (g.quality != acequia::hal::Quality::kBad &&
          (!std::isfinite(g.opening_m) || g.opening_m < -0.0100001 || g.opening_m > 0.5100001))
        std::abort();
    }
    now += in.ConsumeIntegralInRange<std::int64_t>(0, 4'000'000'000);
  }
  return 0;
}
