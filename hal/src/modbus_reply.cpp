#include "acequia/hal/modbus_reply.hpp"

namespace acequia::hal {
namespace {
std::uint16_t be16(const std::uint8_t* p) noexcept {
  return static_cast<std::uint16_t>((p[0] << 8) | p[1]);
}
void put16(std::uint8_t* p, unsigned v) noexcept {
  p[0] = static_cast<std::uint8_t>((v >> 8) & 0xFFU);
  p[1] = static_cast<std::uint8_t>(v & 0xFFU);
}
constexpr std::uint8_t kExceptionBit = 0x80, kLastExceptionCode = 0x0B;  // 0x0B gateway target
bool is_read(std::uint8_t fc) noexcept {
  return fc == kFcReadHoldingRegisters || fc == kFcReadInputRegisters;
}
ReplyVerdict verdict(ReplyCheck c, std::uint8_t code = 0) noexcept {
  return ReplyVerdict{c, code};
}
}  // namespace

const char* reply_check_name(ReplyCheck c) noexcept {
  switch (c) {
    case ReplyCheck::kOk:
      return "ok";
    case ReplyCheck::kException:
      return "exception";
    case ReplyCheck::kTruncated:
      return "truncated";
    case ReplyCheck::kTransactionId:
      return "transaction id";
    case ReplyCheck::kProtocolId:
      return "protocol id";
    case ReplyCheck::kLength:
      return "length";
    case ReplyCheck::kUnitId:
      return "unit id";
    case ReplyCheck::kFunction:
      return "function code";
    case ReplyCheck::kByteCount:
      return "byte count";
    case ReplyCheck::kEcho:
      return "write echo";
    case ReplyCheck::kBadException:
      return "malformed exception";
    case ReplyCheck::kCrc:
      return "CRC";
    case ReplyCheck::kOther:
      return "other";
  }
  return "?";
}

std::uint16_t modbus_crc16(const std::uint8_t* p, std::size_t n) noexcept {
  unsigned crc = 0xFFFFU;
  for (std::size_t i = 0; i < n; ++i) {
    crc ^= p[i];
    for (int b = 0; b < 8; ++b) crc = (crc & 1U) != 0 ? (crc >> 1) ^ 0xA001U : crc >> 1;
  }
  return static_cast<std::uint16_t>(crc);
}

bool request_valid(const ModbusRequest& r) noexcept {
  const int max = r.function == kFcWriteMultipleRegisters ? kMaxWriteQuantity
                  : is_read(r.function)                   ? kMaxReadQuantity
                                                          : 0;
  return r.quantity >= 1 && r.quantity <= max && static_cast<long>(r.address) + r.quantity <= 65536L;
}

std::size_t build_request(const ModbusRequest& r, const std::uint16_t* values, std::uint8_t* out) noexcept {
  if (!request_valid(r)) return 0;
  const std::size_t h = r.framing == Framing::kTcp ? 7 : 1;
  std::uint8_t* pdu = out + h;
  pdu[0] = r.function;
  put16(pdu + 1, r.address);
  put16(pdu + 3, r.quantity);
  std::size_t m = 5;
  if (r.function == kFcWriteMultipleRegisters) {
    pdu[5] = static_cast<std::uint8_t>(2 * r.quantity);
    for (int i = 0; i < r.quantity; ++i) put16(pdu + 6 + 2 * i, values[i]);
    m = 6 + 2 * static_cast<std::size_t>(r.quantity);
  }
  if (r.framing == Framing::kTcp) {
    put16(out, r.transaction);
    put16(out + 2, 0);
    put16(out + 4, static_cast<unsigned>(m + 1));
  }
  out[h - 1] = r.unit;
  return h + m;
}

ReplyVerdict check_reply(const ModbusRequest& r, const std::uint8_t* adu, std::size_t n,
                         std::uint16_t* regs) noexcept {
  const bool tcp = r.framing == Framing::kTcp;
  const std::size_t h = tcp ? 7 : 1, trailer = tcp ? 0 : 2;
  if (adu == nullptr || n < h + 1 + trailer) return verdict(ReplyCheck::kTruncated);
  if (tcp) {
    if (be16(adu) != r.transaction) return verdict(ReplyCheck::kTransactionId);
    if (be16(adu + 2) != 0) return verdict(ReplyCheck::kProtocolId);
    if (be16(adu + 4) != n - 6) return verdict(ReplyCheck::kLength);
  } else {
    const unsigned crc = adu[n - 2] | (static_cast<unsigned>(adu[n - 1]) << 8);  // low byte first
    if (crc != modbus_crc16(adu, n - 2)) return verdict(ReplyCheck::kCrc);
  }
  if (adu[h - 1] != r.unit) return verdict(ReplyCheck::kUnitId);
  const std::uint8_t* pdu = adu + h;
  const std::size_t m = n - h - trailer;  // >= 1: the function code
  const std::uint8_t fc = pdu[0];
  if (fc == (r.function | kExceptionBit)) {
    if (m < 2) return verdict(ReplyCheck::kTruncated);
    if (m > 2 || pdu[1] == 0 || pdu[1] > kLastExceptionCode) return verdict(ReplyCheck::kBadException);
    return verdict(ReplyCheck::kException, pdu[1]);
  }
  if (fc != r.function) return verdict(ReplyCheck::kFunction);
  if (is_read(fc)) {
    if (m < 2) return verdict(ReplyCheck::kTruncated);
    const std::size_t bytes = pdu[1];
    if (bytes != 2 * static_cast<std::size_t>(r.quantity)) return verdict(ReplyCheck::kByteCount);
    if (m < 2 + bytes) return verdict(ReplyCheck::kTruncated);
    if (m > 2 + bytes) return verdict(ReplyCheck::kLength);
    if (regs != nullptr)
      for (std::size_t i = 0; i < r.quantity; ++i) regs[i] = be16(pdu + 2 + 2 * i);
    return verdict(ReplyCheck::kOk);
  }
  if (fc != kFcWriteMultipleRegisters) return verdict(ReplyCheck::kFunction);  // a request we never send
  if (m < 5) return verdict(ReplyCheck::kTruncated);
  if (m > 5) return verdict(ReplyCheck::kLength);
  if (be16(pdu + 1) != r.address || be16(pdu + 3) != r.quantity) return verdict(ReplyCheck::kEcho);
  return verdict(ReplyCheck::kOk);
}

}  // namespace acequia::hal
