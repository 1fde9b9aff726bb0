#pragma once
// The client side of one Modbus transaction, as pure functions: the request ADU the poller sends
// (FC 3, FC 4, FC 16; Modbus TCP with our own transaction id, or RTU without its CRC, which
// libmodbus adds) and the judgement of the reply ADU that came back, before any value is used.
//
// A reply is the answer only if every field the request fixes agrees: on TCP the transaction id,
// protocol id 0 and the MBAP length (the bytes that follow it, exactly); on RTU the CRC; on both
// the unit id, the function code, and then for FC 3/4 the byte count (2 x the registers asked) and
// a PDU of exactly that length, for FC 16 the echoed start address and quantity. A well-formed
// exception ((fc | 0x80, code), code 1..11, nothing after it) is the device's answer too. Anything
// else is refused with the first check it fails, and the caller's registers are not touched:
// registers are decoded only from a reply judged kOk. libmodbus frames the reply from the wire
// (function code and byte count, with its timeouts); libmodbus 3.1.6 itself does not check the unit
// id of a TCP reply, ignores the MBAP length and accepts protocol ids with one zero byte, so these
// checks are acequia's own. No I/O, no allocation: unit-tested and fuzzed (fuzz_modbus_reply).
#include <cstddef>
#include <cstdint>

namespace acequia::hal {

enum class ReplyCheck : std::uint8_t {
  kOk = 0,         // the answer: registers decoded (reads) or the write acknowledged (FC 16)
  kException,      // a well-formed exception reply: the device's answer (code in Verdict::exception)
  kTruncated,      // fewer bytes than the header, the function or the byte count need
  kTransactionId,  // TCP: not the transaction id of the request (a late reply to an earlier one)
  kProtocolId,     // TCP: protocol id not 0
  kLength,         // TCP: MBAP length not the bytes that follow it; or bytes after the PDU
  kUnitId,         // another unit answered
  kFunction,       // neither the request's function code nor its exception code
  kByteCount,      // FC 3/4: byte count not 2 x the registers asked
  kEcho,           // FC 16: the echoed start address or quantity is not the request's
  kBadException,   // an exception reply with code 0 or above 11, or with bytes after the code
  kCrc,            // RTU: CRC wrong
  kOther,          // refused by the transport without saying which check (test fakes)
};
inline constexpr std::size_t kReplyCheckKinds = 13;
const char* reply_check_name(ReplyCheck c) noexcept;
// True for the kinds that mean "not the answer" (everything but kOk and kException).
constexpr bool reply_refused(ReplyCheck c) noexcept {
  return c != ReplyCheck::kOk && c != ReplyCheck::kException;
}

enum class Framing : std::uint8_t { kTcp, kRtu };

inline constexpr std::uint8_t kFcReadHoldingRegisters = 0x03, kFcReadInputRegisters = 0x04,
                              kFcWriteMultipleRegisters = 0x10;
inline constexpr int kMaxReadQuantity = 125, kMaxWriteQuantity = 123;
inline constexpr std::size_t kMaxReplyAdu = 260;  // MBAP (7) + PDU (253); RTU: 1 + 253 + 2 = 256

struct ModbusRequest {
  Framing framing = Framing::kTcp;
  std::uint16_t transaction = 0;  // TCP only
  std::uint8_t unit = 1;
  std::uint8_t function = kFcReadInputRegisters;  // 3, 4 or 16
  std::uint16_t address = 0;
  std::uint16_t quantity = 1;  // 1..125 (reads), 1..123 (FC 16)
};

// True if the request is one this client sends (function 3/4/16, quantity in range, the
// registers within the 16-bit address space).
bool request_valid(const ModbusRequest& r) noexcept;

// The request ADU into `out` (room for kMaxReplyAdu bytes): TCP: MBAP + PDU; RTU: unit + PDU
// (libmodbus's modbus_send_raw_request appends the CRC). `values`: the FC 16 registers
// (`quantity` of them). Returns its length, 0 if !request_valid(r).
std::size_t build_request(const ModbusRequest& r, const std::uint16_t* values, std::uint8_t* out) noexcept;

struct ReplyVerdict {
  ReplyCheck check = ReplyCheck::kTruncated;
  std::uint8_t exception = 0;  // kException: the code
};

// Judges reply ADU `adu` (`n` bytes as framed from the wire: TCP: MBAP + PDU; RTU: unit + PDU +
// CRC) against request `r`. On kOk of a read, the `r.quantity` registers go to `regs`; nothing is
// written to `regs` otherwise (it may be nullptr for FC 16).
ReplyVerdict check_reply(const ModbusRequest& r, const std::uint8_t* adu, std::size_t n,
                         std::uint16_t* regs) noexcept;

// Modbus RTU CRC-16 (polynomial 0xA001, initial 0xFFFF); on the wire low byte first.
std::uint16_t modbus_crc16(const std::uint8_t* p, std::size_t n) noexcept;

}  // namespace acequia::hal
