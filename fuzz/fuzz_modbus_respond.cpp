// The Modbus server's request handler (hal::mb::respond, shared by the firmware's SCADA server and
// the rig's devices): one request PDU in, one response PDU out. Checked: the response is 2..kMaxPdu
// bytes; an exception is exactly (fc | 0x80, code) with a known code; a function code >= 0x80 never
// gets a normal-looking reply; a write refused by the check leaves the table unchanged.
// Input: a flags byte (bit 0: writes are checked), then the PDU.
#include <array>
#include <cstdlib>
#include <cstring>

#include "acequia/hal/modbus_server.hpp"

namespace mb = acequia::hal::mb;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* in, std::size_t in_size) {
  // First byte: bit 0 set, writes go through a check; the rest is the request PDU.
  if (in_size < 1) return 0;
  const bool with_check = (in[0] & 1U) != 0;
  const std::uint8_t* data = in + 1;
  const std::size_t size = in_size - 1;
  if (size > mb::kMaxPdu) return 0;  // the TCP framing never hands over more (MBAP length <= 254)
  std::array<std::uint16_t, 64> input{}, holding{};
  for (std::size_t i = 0; i < input.size(); ++i) input[i] = static_cast<std::uint16_t>(i * 257U);
  const auto before = holding;
  mb::RegisterTable t{input.data(), static_cast<int>(input.size()), holding.data(),
                      static_cast<int>(holding.size())};
  bool refused = false;
  // Refuse writes to odd addresses and values with the top bit set (a check like the SCADA map's).
  mb::WriteCheck check = [&](int addr, const std::uint16_t* v, int n) -> std::uint8_t {
    if (addr < 0 || n < 1 || addr + n > static_cast<int>(holding.size())) std::abort();
    for (int i = 0; i < n; ++i)
      if (((addr + i) & 1) != 0 || (v[i] & 0x8000U) != 0) {
        refused = true;
        return mb::kExIllegalValue;
      }
    return 0;
  };
  std::array<std::uint8_t, mb::kMaxPdu> out{};
  const std::size_t n = mb::respond(t, data, size, out.data(), with_check ? check : nullptr);
  if (n < 2 || n > mb::kMaxPdu) std::abort();
  if (size > 0 && data[0] >= 0x80 && n != 2) std::abort();
  if ((out[0] & 0x80U) != 0) {
    if (n != 2) std::abort();
    if (size > 0 && out[0] != (data[0] | 0x80U)) std::abort();
    if (out[1] != mb::kExIllegalFunction && out[1] != mb::kExIllegalAddress && out[1] != mb::kExIllegalValue)
      std::abort();
    if (holding != before) std::abort();  // nothing written on an exception
  } else if (size == 0 || out[0] != data[0]) {
    std::abort();
  }
  if (refused && (out[0] & 0x80U) == 0) std::abort();
  return 0;
}
