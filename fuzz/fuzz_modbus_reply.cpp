// The Modbus client's reply validator (hal::check_reply, hal/modbus_reply.hpp) and its request
// builder. Whatever the bytes: no sanitizer report; a reply judged kOk really matches the request in
// every field the validator promises to check (checked here again, independently: transaction id,
// protocol id 0 and MBAP length on TCP, CRC on RTU, unit id, function code, byte count and PDU
// length of a read, echoed address and quantity of an FC 16), and its registers are exactly the
// reply's; a kException is exactly (fc | 0x80, code 1..11); any other verdict leaves the caller's
// registers untouched; an untouched reply built for a valid request is accepted.
//
// Input: byte 0 flags (bit 0 RTU, bit 1 "build a good reply and mutate it"); byte 1 unit; byte 2
// function (0: FC 3, 1: FC 4, 2: FC 16, else that byte); bytes 3-4 address, 5-6 quantity, 7-8
// transaction id (big-endian). Then either the reply ADU itself, or: byte 9 bytes to cut from the
// end (mod 8), byte 10 bit 0 exception (code in byte 11), then (position, value) pairs written over
// the good reply (at most 8).
#include <array>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <vector>

#include "acequia/hal/modbus_reply.hpp"

namespace {
using acequia::hal::Framing;
using acequia::hal::ModbusRequest;
using acequia::hal::ReplyCheck;
namespace hal = acequia::hal;

constexpr std::uint16_t kSentinel = 0xA5C3;

std::uint16_t be16(const std::uint8_t* p) {
  return static_cast<std::uint16_t>((p[0] << 8) | p[1]);
}
void put16(std::vector<std::uint8_t>& v, unsigned x) {
  v.push_back(static_cast<std::uint8_t>((x >> 8) & 0xFFU));
  v.push_back(static_cast<std::uint8_t>(x & 0xFFU));
}
bool is_read(std::uint8_t fc) {
  return fc == 0x03 || fc == 0x04;
}

// The reply a correct device sends to `r` (registers i * 0x0101 ^ transaction), or its exception.
std::vector<std::uint8_t> good_reply(const ModbusRequest& r, bool exception, std::uint8_t code) {
  std::vector<std::uint8_t> pdu;
  if (exception) {
    pdu = {static_cast<std::uint8_t>(r.function | 0x80U), code};
  } else if (is_read(r.function)) {
    pdu = {r.function, static_cast<std::uint8_t>((2 * r.quantity) & 0xFF)};
    // (a byte count cannot say more than 127 registers: no more are sent)
    for (unsigned i = 0; i < r.quantity && i < 127; ++i) put16(pdu, (i * 0x0101U) ^ r.transaction);
  } else {
    pdu = {r.function};
    put16(pdu, r.address);
    put16(pdu, r.quantity);
  }
  std::vector<std::uint8_t> a;
  if (r.framing == Framing::kTcp) {
    put16(a, r.transaction);
    put16(a, 0);
    put16(a, static_cast<unsigned>(pdu.size() + 1));
  }
  a.push_back(r.unit);
  a.insert(a.end(), pdu.begin(), pdu.end());
  if (r.framing == Framing::kRtu) {
    const std::uint16_t crc = hal::modbus_crc16(a.data(), a.size());
    a.push_back(static_cast<std::uint8_t>(crc & 0xFF));
    a.push_back(static_cast<std::uint8_t>(crc >> 8));
  }
  return a;
}

// The fields every accepted reply must have, checked from scratch. Returns the PDU and its length.
const std::uint8_t* envelope_ok(const ModbusRequest& r, const std::vector<std::uint8_t>& a, std::size_t* m) {
  const bool tcp = r.framing == Framing::kTcp;
  const std::size_t h = tcp ? 7 : 1, t = tcp ? 0 : 2;
  if (a.size() < h + 1 + t) std::abort();
  if (tcp) {
    if (be16(a.data()) != r.transaction || be16(a.data() + 2) != 0 || be16(a.data() + 4) != a.size() - 6)
      std::abort();
  } else {
    const unsigned crc = a[a.size() - 2] | (static_cast<unsigned>(a[a.size() - 1]) << 8);
    if (crc != hal::modbus_crc16(a.data(), a.size() - 2)) std::abort();
  }
  if (a[h - 1] != r.unit) std::abort();
  *m = a.size() - h - t;
  return a.data() + h;
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 9) return 0;
  ModbusRequest r;
  r.framing = (data[0] & 1U) != 0 ? Framing::kRtu : Framing::kTcp;
  const bool mutate = (data[0] & 2U) != 0;
  r.unit = data[1];
  r.function = data[2] == 0 ? 0x03 : data[2] == 1 ? 0x04 : data[2] == 2 ? 0x10 : data[2];
  r.address = be16(data + 3);
  r.quantity = be16(data + 5);
  r.transaction = be16(data + 7);

  // The request builder: a valid request comes out as the wire format says; an invalid one not at all.
  {
    std::array<std::uint8_t, hal::kMaxReplyAdu> req{};
    std::array<std::uint16_t, hal::kMaxWriteQuantity> values{};
    const std::size_t n = hal::build_request(r, values.data(), req.data());
    if (!hal::request_valid(r)) {
      if (n != 0) std::abort();
    } else {
      const std::size_t h = r.framing == Framing::kTcp ? 7 : 1;
      const std::size_t pdu = r.function == 0x10 ? 6 + 2 * static_cast<std::size_t>(r.quantity) : 5;
      if (n != h + pdu || n > req.size() || req[h - 1] != r.unit || req[h] != r.function ||
          be16(req.data() + h + 1) != r.address || be16(req.data() + h + 3) != r.quantity)
        std::abort();
      if (r.framing == Framing::kTcp &&
          (be16(req.data()) != r.transaction || be16(req.data() + 2) != 0 || be16(req.data() + 4) != pdu + 1))
        std::abort();
    }
  }

  std::vector<std::uint8_t> a;
  bool pristine = false;
  if (!mutate) {
    a.assign(data + 9, data + std::min<std::size_t>(size, 9 + 300));
  } else {
    const std::uint8_t cut = size > 9 ? data[9] : 0;
    const bool exception = size > 10 && (data[10] & 1U) != 0;
    const std::uint8_t code = size > 11 ? data[11] : 1;
    a = good_reply(r, exception, code);
    std::size_t drop = cut % 8U;
    if (drop > a.size()) drop = a.size();
    a.resize(a.size() - drop);
    std::size_t pairs = 0;
    for (std::size_t i = 12; i + 1 < size && pairs < 8 && !a.empty(); i += 2, ++pairs)
      a[data[i] % a.size()] = data[i + 1];
    pristine =
        drop == 0 && pairs == 0 && (!exception || (code >= 1 && code <= 0x0B)) && hal::request_valid(r);
  }

  std::array<std::uint16_t, 256> regs{};
  regs.fill(kSentinel);
  const hal::ReplyVerdict v = hal::check_reply(r, a.data(), a.size(), regs.data());
  std::size_t m = 0;
  switch (v.check) {
    case ReplyCheck::kOk: {
      const std::uint8_t* pdu = envelope_ok(r, a, &m);
      if (pdu[0] != r.function) std::abort();
      if (is_read(r.function)) {
        if (m < 2 || pdu[1] != 2 * r.quantity || m != 2 + static_cast<std::size_t>(pdu[1])) std::abort();
        for (std::size_t i = 0; i < regs.size(); ++i) {
          const std::uint16_t want = i < r.quantity ? be16(pdu + 2 + 2 * i) : kSentinel;
          if (regs[i] != want) std::abort();  // exactly the reply's registers, nothing beyond them
        }
      } else {
        if (r.function != 0x10 || m != 5 || be16(pdu + 1) != r.address || be16(pdu + 3) != r.quantity)
          std::abort();
        for (const std::uint16_t x : regs)
          if (x != kSentinel) std::abort();
      }
      break;
    }
    case ReplyCheck::kException: {
      const std::uint8_t* pdu = envelope_ok(r, a, &m);
      if (m != 2 || pdu[0] != (r.function | 0x80U) || v.exception < 1 || v.exception > 0x0B ||
          v.exception != pdu[1])
        std::abort();
      for (const std::uint16_t x : regs)
        if (x != kSentinel) std::abort();
      break;
    }
    default:
      if (!hal::reply_refused(v.check)) std::abort();
      for (const std::uint16_t x : regs)
        if (x != kSentinel) std::abort();  // a refused reply is never decoded
      if (pristine) std::abort();          // a correct reply to a valid request must be accepted
      break;
  }
  return 0;
}
