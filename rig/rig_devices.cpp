#include "rig_devices.hpp"

#include <cmath>
#include <cstring>
#include <sstream>
#include "acequia/control/index.hpp"

namespace acequia::rig {

namespace {
using hal::codec::DecodeError;
using hal::codec::Frame;

bool node_ok(int node) noexcept {
  return node >= 1 && node <= 127;
}
std::int32_t get_le32(const std::uint8_t* p) noexcept {
  std::uint32_t u = 0;
  for (int i = 0; i < 4; ++i) u |= static_cast<std::uint32_t>(p[i]) << (8 * i);
  return static_cast<std::int32_t>(u);
}
void put_le32(std::int32_t v, std::uint8_t* p) noexcept {
  const auto u = static_cast<std::uint32_t>(v);
  for (int i = 0; i < 4; ++i) p[i] = static_cast<std::uint8_t>(u >> (8 * i));
}
std::uint16_t be16(const std::uint8_t* p) noexcept {
  return static_cast<std::uint16_t>((p[0] << 8) | p[1]);
}
constexpr int kNbHr = 3;  // gate holding registers 0..2
}  // namespace

DecodeError decode_command(int node, const Frame& f, double min_m, double max_m, CanCommand* c) noexcept {
  if (!node_ok(node) || f.id != hal::codec::kCobCommand + static_cast<std::uint32_t>(node))
    return DecodeError::kWrongId;
  if (f.dlc < 8) return DecodeError::kShort;
  if (f.dlc > 8) return DecodeError::kLong;
  const auto control = static_cast<std::uint16_t>(f.data[4] | (f.data[5] << 8));
  if ((control & hal::codec::kCtlNoTarget) != 0) {
    // No target (codec.hpp): the target field means nothing; the drive stops where it stands.
    // Enabled without a target is not a command.
    if ((control & hal::codec::kCtlEnable) != 0) return DecodeError::kOutOfRange;
    c->target_m = std::nan("");
  } else {
    const double t = static_cast<double>(get_le32(f.data.data())) * 1e-6;
    if (!(t >= min_m - 0.5e-6 && t <= max_m + 0.5e-6)) return DecodeError::kOutOfRange;
    c->target_m = t;
  }
  c->control = control;
  c->seq = f.data[6];
  return DecodeError::kOk;
}

Frame encode_status(int node, double opening_m, std::uint16_t status, std::uint8_t echo_seq,
                    std::uint8_t error) noexcept {
  Frame f;
  f.id = hal::codec::kCobStatus + static_cast<std::uint32_t>(node);
  f.dlc = 8;
  const double um = std::isfinite(opening_m) ? std::round(opening_m * 1e6) : 0.0;
  put_le32(static_cast<std::int32_t>(std::fmax(-2147483648.0, std::fmin(2147483647.0, um))), f.data.data());
  f.data[4] = static_cast<std::uint8_t>(status & 0xFFU);
  f.data[5] = static_cast<std::uint8_t>(status >> 8);
  f.data[6] = echo_seq;
  f.data[7] = error;
  return f;
}

DecodeError decode_nmt(const Frame& f, NmtCommand* n) noexcept {
  if (f.id != hal::codec::kCobNmt) return DecodeError::kWrongId;
  if (f.dlc < 2) return DecodeError::kShort;
  if (f.dlc > 2) return DecodeError::kLong;
  const std::uint8_t cs = f.data[0];
  if (cs != kNmtStart && cs != kNmtStop && cs != kNmtEnterPreOp && cs != kNmtResetNode && cs != kNmtResetComm)
    return DecodeError::kUnknownNmt;
  n->cs = cs;
  n->node = f.data[1];
  return DecodeError::kOk;
}

std::uint16_t crc16(const std::uint8_t* p, std::size_t n) noexcept {
  std::uint16_t crc = 0xFFFF;
  for (std::size_t i = 0; i < n; ++i) {
    crc = static_cast<std::uint16_t>(crc ^ p[i]);
    for (int b = 0; b < 8; ++b)
      crc = (crc & 1U) ? static_cast<std::uint16_t>((crc >> 1) ^ 0xA001U)
                       : static_cast<std::uint16_t>(crc >> 1);
  }
  return crc;
}

int rtu_request_length(const std::uint8_t* buf, std::size_t n) noexcept {
  if (n < 2) return 0;
  switch (buf[1]) {
    case 0x01:
    case 0x02:
    case 0x03:
    case 0x04:
    case 0x05:
    case 0x06:
    case 0x08:
      return 8;
    case 0x07:
    case 0x0B:
    case 0x0C:
    case 0x11:
      return 4;
    case 0x0F:
    case 0x10:
      return n < 7 ? 0 : 7 + buf[6] + 2;
    case 0x16:
      return 10;
    case 0x17:
      return n < 11 ? 0 : 11 + buf[10] + 2;
    default:
      return -1;
  }
}

bool rtu_crc_ok(const std::uint8_t* buf, std::size_t n) noexcept {
  if (n < 4) return false;
  const std::uint16_t c = crc16(buf, n - 2);
  return buf[n - 2] == (c & 0xFFU) && buf[n - 1] == (c >> 8);
}

void sensor_registers(float level_m, std::uint16_t status, std::uint32_t counter,
                      std::uint16_t* ir) noexcept {
  hal::codec::put_f32(level_m, hal::codec::WordOrder::kHighFirst, ir);
  ir[2] = status;
  ir[3] = static_cast<std::uint16_t>(counter & 0xFFFFU);
}

GateWrite apply_gate_write(const std::uint8_t* pdu, std::size_t len, const std::uint16_t* hr_in,
                           std::uint16_t* hr_out) noexcept {
  if (len < 1) return GateWrite::kNotAWrite;
  std::memcpy(hr_out, hr_in, kNbHr * sizeof(std::uint16_t));
  switch (pdu[0]) {
    case 0x06: {
      if (len < 5) return GateWrite::kMalformed;
      const int addr = be16(pdu + 1);
      if (addr >= kNbHr) return GateWrite::kPassThrough;
      hr_out[addr] = be16(pdu + 3);
      return GateWrite::kOk;
    }
    case 0x10: {
      if (len < 6) return GateWrite::kMalformed;
      const int addr = be16(pdu + 1), nb = be16(pdu + 3), bc = pdu[5];
      if (nb < 1 || nb > 123 || addr + nb > kNbHr) return GateWrite::kPassThrough;
      if (bc != 2 * nb || len < 6U + us(bc)) return GateWrite::kMalformed;
      for (int i = 0; i < nb; ++i) hr_out[addr + i] = be16(pdu + 6 + 2 * i);
      return GateWrite::kOk;
    }
    case 0x16: {
      if (len < 7) return GateWrite::kMalformed;
      const int addr = be16(pdu + 1);
      if (addr >= kNbHr) return GateWrite::kPassThrough;
      const std::uint16_t a = be16(pdu + 3), o = be16(pdu + 5);
      hr_out[addr] = static_cast<std::uint16_t>((hr_in[addr] & a) | (o & ~a));
      return GateWrite::kOk;
    }
    case 0x17: {
      if (len < 10) return GateWrite::kMalformed;
      const int raddr = be16(pdu + 1), rnb = be16(pdu + 3), waddr = be16(pdu + 5), wnb = be16(pdu + 7),
                bc = pdu[9];
      if (rnb < 1 || rnb > 125 || wnb < 1 || wnb > 121 || raddr + rnb > kNbHr || waddr + wnb > kNbHr)
        return GateWrite::kPassThrough;
      if (bc != 2 * wnb || len < 10U + us(bc)) return GateWrite::kMalformed;
      for (int i = 0; i < wnb; ++i) hr_out[waddr + i] = be16(pdu + 10 + 2 * i);
      return GateWrite::kOk;
    }
    default:
      return GateWrite::kNotAWrite;
  }
}

std::vector<std::string> split_words(const std::string& line) {
  std::vector<std::string> w;
  std::istringstream is(line);
  std::string s;
  while (is >> s) w.push_back(s);
  return w;
}

}  // namespace acequia::rig
