// The CAN side (hal): the frame codecs (codec::decode_status, decode_heartbeat, classify_error_frame,
// encode_command) and the gate backend that consumes them (hal::CanGates::step on a fake port whose
// received frames and error frames come from the fuzzer). Checked: every frame sent is a well-formed
// command, NMT or heartbeat whose target lies within the travel (or, for a halt without a target,
// is void: INT32_MIN, never enabled); a sample not bad is finite and within the travel (± 1 cm).
#include <fuzzer/FuzzedDataProvider.h>

#include <cmath>
#include <cstdlib>
#include <memory>

#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/codec.hpp"

namespace {
namespace codec = acequia::hal::codec;

codec::Frame frame(FuzzedDataProvider& in) {
  codec::Frame f;
  // Mostly ids the backend listens to (status, heartbeat of nodes 1..4), sometimes anything.
  switch (in.ConsumeIntegralInRange<int>(0, 3)) {
    case 0:
      f.id = codec::kCobStatus + in.ConsumeIntegralInRange<std::uint32_t>(0, 5);
      break;
    case 1:
      f.id = codec::kCobHeartbeat + in.ConsumeIntegralInRange<std::uint32_t>(0, 5);
      break;
    case 2:
      f.id = in.ConsumeIntegralInRange<std::uint32_t>(0, 0x7FF);
      break;
    default:
      f.id = in.ConsumeIntegral<std::uint32_t>();
      break;
  }
  f.dlc = in.ConsumeIntegralInRange<std::uint8_t>(0, 15);
  for (auto& b : f.data) b = in.ConsumeIntegral<std::uint8_t>();
  return f;
}

struct FuzzPort final : acequia::hal::CanPort {
  FuzzedDataProvider* in;
  int budget = 0;  // frames left in this cycle
  explicit FuzzPort(FuzzedDataProvider* p) : in(p) {}
  bool send(const codec::Frame& f) noexcept override {
    if (f.dlc > 8) std::abort();
    if ((f.id & 0x780U) == codec::kCobCommand) {  // a command: its target within the travel (0..0.5 m)
      std::uint32_t raw = 0;
      for (int i = 0; i < 4; ++i)
        raw |= static_cast<std::uint32_t>(f.data[static_cast<std::size_t>(i)]) << (8 * i);
      const auto um = static_cast<std::int32_t>(raw);
      const auto ctl = static_cast<std::uint16_t>(f.data[4] | (f.data[5] << 8));
      if ((ctl & codec::kCtlNoTarget) != 0) {
        // No target: the field void (never a position), and never enabled.
        if (um != codec::kNoTargetUm || (ctl & codec::kCtlEnable) != 0) std::abort();
      } else if (um < 0 || um > 500'000) {
        std::abort();
      }
    }
    return in->ConsumeIntegralInRange<int>(0, 7) != 0;
  }
  int receive(codec::Frame* f, codec::BusErrors* e) noexcept override {
    if (budget <= 0 || in->remaining_bytes() == 0) return 0;
    --budget;
    if (in->ConsumeIntegralInRange<int>(0, 7) == 0) {
      std::array<std::uint8_t, 8> d{};
      const std::uint32_t cls = in->ConsumeIntegral<std::uint32_t>() & 0x1FFFFFFFU;
      for (auto& b : d) b = in->ConsumeIntegral<std::uint8_t>();
      *e = codec::classify_error_frame(cls, d);
      return 2;
    }
    *f = frame(*in);
    return 1;
  }
  [[nodiscard]] bool link_ok() const noexcept override { return true; }
};
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  FuzzedDataProvider in(data, size);
  // The codecs on their own.
  {
    const codec::Frame f = frame(in);
    const int node = in.ConsumeIntegralInRange<int>(-2, 130);
    codec::GateStatus st;
    std::uint8_t nmt = 0;
    if (codec::decode_status(node, f, &st) == codec::DecodeError::kOk && !std::isfinite(st.opening_m))
      std::abort();
    (void)codec::decode_heartbeat(node, f, &nmt);
    codec::Frame out;
    const double target = in.ConsumeFloatingPoint<double>();
    const auto ctl = in.ConsumeIntegral<std::uint16_t>();
    if (codec::encode_command(node, target, ctl, in.ConsumeIntegral<std::uint8_t>(), 0.0, 0.5, &out) ==
        codec::DecodeError::kOk) {
      if (out.dlc != 8) std::abort();
      if ((ctl & codec::kCtlNoTarget) != 0) {
        std::uint32_t raw = 0;
        for (int i = 0; i < 4; ++i)
          raw |= static_cast<std::uint32_t>(out.data[static_cast<std::size_t>(i)]) << (8 * i);
        if (static_cast<std::int32_t>(raw) != codec::kNoTargetUm || (ctl & codec::kCtlEnable) != 0)
          std::abort();
      } else if (!(target >= 0.0 && target <= 0.5)) {
        std::abort();
      }
    }
  }
  acequia::hal::CanGatesConfig c;
  c.n_gates = in.ConsumeIntegralInRange<int>(1, 3);
  for (int i = 0; i < c.n_gates; ++i) {
    const auto u = static_cast<std::size_t>(i);
    c.node[u] = i + 1;
    c.gate_min_m[u] = 0.0;
    c.gate_max_m[u] = 0.5;
  }
  c.listen_only = in.ConsumeIntegralInRange<int>(0, 7) == 0;
  auto port = std::make_unique<FuzzPort>(&in);
  FuzzPort* p = port.get();
  acequia::hal::CanGates cg(c, std::move(port));
  std::int64_t now = 1'000'000'000;
  cg.start(now, false);
  for (int cycle = 0; cycle < 64 && in.remaining_bytes() > 0; ++cycle) {
    if (in.ConsumeBool()) {
      acequia::hal::GateCommand gc;
      gc.target_m = in.ConsumeFloatingPoint<double>();
      gc.enable = in.ConsumeBool();
      gc.fault_reset = in.ConsumeBool();
      cg.command(in.ConsumeIntegralInRange<int>(0, c.n_gates - 1), gc);
      cg.loop_alive(now);
    }
    if (in.ConsumeIntegralInRange<int>(0, 31) == 0) cg.halt_all();
    p->budget = in.ConsumeIntegralInRange<int>(0, 8);
    cg.step(now);
    for (int i = 0; i < c.n_gates; ++i) {
      const auto g = cg.gate(i, now);
      if (g.quality != acequia::hal::Quality::kBad &&
          (!std::isfinite(g.opening_m) || g.opening_m < -0.0100001 || g.opening_m > 0.5100001))
        std::abort();
    }
    now += in.ConsumeIntegralInRange<std::int64_t>(0, 1'000'000'000);
  }
  cg.stop();
  return 0;
}
