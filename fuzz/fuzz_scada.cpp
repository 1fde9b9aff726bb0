// The SCADA register map as a request handler (runtime::ScadaMap::handle, what the Modbus TCP server
// calls per request): a sequence of requests per input, each `unit, length, PDU`, on the shipped
// PAC-UPC site with writes enabled and every item allowlisted, the loop alive or not. Checked: every
// response is 2..kMaxPdu bytes, an exception is (fc | 0x80, code); every command submitted passes the
// loop's own rules (loop::validate_command) and names an existing pool or gate.
#include <fuzzer/FuzzedDataProvider.h>

#include <array>
#include <cmath>
#include <cstdlib>
#include <vector>

#include "acequia/hal/modbus_server.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/scada.hpp"
#include "fuzz_common.hpp"

namespace mb = acequia::hal::mb;
namespace loop = acequia::loop;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  static const loop::LoopConfig lcfg{};
  const auto& site = acequia::fuzz::site();
  FuzzedDataProvider in(data, size);
  acequia::runtime::ScadaConfig cfg;
  cfg.enabled = true;
  cfg.unit_id = 1;
  cfg.writes_enabled = in.ConsumeIntegralInRange<int>(0, 7) != 0;
  cfg.allowlist = {"mode.box", "ack", "rearm"};
  for (int p = 1; p <= site.n_pools; ++p) cfg.allowlist.push_back("setpoint." + std::to_string(p));
  for (int g = 1; g <= site.n_gates; ++g) {
    cfg.allowlist.push_back("mode." + std::to_string(g));
    cfg.allowlist.push_back("manual." + std::to_string(g));
  }
  const bool accept = in.ConsumeIntegralInRange<int>(0, 7) != 0;  // the command ring has room
  auto submit = [&](const loop::Command* c, std::size_t n) {
    if (n == 0) std::abort();
    for (std::size_t i = 0; i < n; ++i)
      if (loop::validate_command(c[i], site, lcfg) != loop::CommandError::kOk) std::abort();
    return accept;
  };
  acequia::runtime::ScadaMap map(site, lcfg, cfg, submit, nullptr);
  loop::Snapshot s;
  s.n_pools = site.n_pools;
  s.n_gates = site.n_gates;
  s.tick = in.ConsumeIntegral<std::uint32_t>();
  for (int p = 0; p < site.n_pools; ++p) {
    auto& ps = s.pools[static_cast<std::size_t>(p)];
    ps.level_m = ps.setpoint_m = ps.target_m = site.pools[static_cast<std::size_t>(p)].level_op_m;
    ps.faults = in.ConsumeIntegral<std::uint8_t>();
    ps.acked = in.ConsumeBool();
  }
  for (int g = 0; g < site.n_gates; ++g) {
    auto& gs = s.gates[static_cast<std::size_t>(g)];
    gs.position_m = gs.command_m = site.gates[static_cast<std::size_t>(g)].opening_op_m;
    gs.faults = in.ConsumeIntegral<std::uint8_t>();
  }
  map.set_snapshot(s, in.ConsumeIntegralInRange<int>(0, 7) != 0, 1);
  std::array<std::uint8_t, mb::kMaxPdu> out{};
  while (in.remaining_bytes() > 0) {
    const auto unit = static_cast<std::uint8_t>(in.ConsumeIntegralInRange<int>(0, 3));
    const std::size_t len = in.ConsumeIntegralInRange<std::size_t>(1, mb::kMaxPdu);
    const std::vector<std::uint8_t> pdu = in.ConsumeBytes<std::uint8_t>(len);
    if (pdu.empty()) break;
    const std::size_t n = map.handle(unit, pdu.data(), pdu.size(), out.data(), "fuzz");
    if (n < 2 || n > mb::kMaxPdu) std::abort();
    if ((out[0] & 0x80U) != 0 && (n != 2 || out[0] != (pdu[0] | 0x80U))) std::abort();
    if (pdu[0] >= 0x80 && (out[0] & 0x80U) == 0) std::abort();
  }
  return 0;
}
