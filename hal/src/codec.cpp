#include "acequia/hal/codec.hpp"

#include <linux/can.h>
#include <linux/can/error.h>

#include <cmath>
#include <cstring>

namespace acequia::hal::codec {

void put_u32(std::uint32_t v, WordOrder o, std::uint16_t* regs) noexcept {
  const auto hi = static_cast<std::uint16_t>(v >> 16), lo = static_cast<std::uint16_t>(v & 0xFFFFU);
  regs[0] = o == WordOrder::kHighFirst ? hi : lo;
  regs[1] = o == WordOrder::kHighFirst ? lo : hi;
}

std::uint32_t get_u32(const std::uint16_t* regs, WordOrder o) noexcept {
  const std::uint32_t a = regs[0], b = regs[1];
  return o == WordOrder::kHighFirst ? (a << 16) | b : (b << 16) | a;
}

void put_f32(float v, WordOrder o, std::uint16_t* regs) noexcept {
  std::uint32_t bits = 0;
  std::memcpy(&bits, &v, sizeof bits);
  put_u32(bits, o, regs);
}

float get_f32(const std::uint16_t* regs, WordOrder o) noexcept {
  const std::uint32_t bits = get_u32(regs, o);
  float v = 0.0F;
  std::memcpy(&v, &bits, sizeof v);
  return v;
}

namespace {
void put_le32(std::int32_t v, std::uint8_t* p) noexcept {
  const auto u = static_cast<std::uint32_t>(v);
  for (int i = 0; i < 4; ++i) p[i] = static_cast<std::uint8_t>(u >> (8 * i));
}
std::int32_t get_le32(const std::uint8_t* p) noexcept {
  std::uint32_t u = 0;
  for (int i = 0; i < 4; ++i) u |= static_cast<std::uint32_t>(p[i]) << (8 * i);
  return static_cast<std::int32_t>(u);
}
bool node_ok(int node) noexcept {
  return node >= 1 && node <= 127;
}
}  // namespace

DecodeError encode_command(int node, double target_m, std::uint16_t control, std::uint8_t seq, double min_m,
                           double max_m, Frame* f) noexcept {
  if (!node_ok(node)) return DecodeError::kWrongId;
  std::int32_t field = kNoTargetUm;
  if ((control & kCtlNoTarget) != 0) {
    if ((control & kCtlEnable) != 0) return DecodeError::kOutOfRange;  // enabled without a target
  } else {
    if (!std::isfinite(target_m) || target_m < min_m || target_m > max_m) return DecodeError::kOutOfRange;
    const double um = std::round(target_m * 1e6);
    if (um < -2147483648.0 || um > 2147483647.0) return DecodeError::kOutOfRange;
    field = static_cast<std::int32_t>(um);
  }
  *f = Frame{};
  f->id = kCobCommand + static_cast<std::uint32_t>(node);
  f->dlc = 8;
  put_le32(field, f->data.data());
  f->data[4] = static_cast<std::uint8_t>(control & 0xFFU);
  f->data[5] = static_cast<std::uint8_t>(control >> 8);
  f->data[6] = seq;
  f->data[7] = 0;
  return DecodeError::kOk;
}

DecodeError decode_status(int node, const Frame& f, GateStatus* s) noexcept {
  if (!node_ok(node) || f.id != kCobStatus + static_cast<std::uint32_t>(node)) return DecodeError::kWrongId;
  if (f.dlc < 8) return DecodeError::kShort;
  if (f.dlc > 8) return DecodeError::kLong;
  s->opening_m = static_cast<double>(get_le32(f.data.data())) * 1e-6;
  s->status = static_cast<std::uint16_t>(f.data[4] | (f.data[5] << 8));
  s->echo_seq = f.data[6];
  s->error = f.data[7];
  return DecodeError::kOk;
}

DecodeError decode_heartbeat(int node, const Frame& f, std::uint8_t* nmt) noexcept {
  if (!node_ok(node) || f.id != kCobHeartbeat + static_cast<std::uint32_t>(node))
    return DecodeError::kWrongId;
  if (f.dlc < 1) return DecodeError::kShort;
  if (f.dlc > 1) return DecodeError::kLong;
  const std::uint8_t st = f.data[0] & 0x7FU;
  if (st != kNmtOperational && st != kNmtPreOperational && st != 0x04 && st != 0x00)
    return DecodeError::kUnknownNmt;
  *nmt = st;
  return DecodeError::kOk;
}

Frame encode_nmt_start(int node) noexcept {
  Frame f;
  f.id = kCobNmt;
  f.dlc = 2;
  f.data[0] = 0x01;
  f.data[1] = static_cast<std::uint8_t>(node);
  return f;
}

Frame encode_heartbeat(int node, std::uint8_t state) noexcept {
  Frame f;
  f.id = kCobHeartbeat + static_cast<std::uint32_t>(node);
  f.dlc = 1;
  f.data[0] = state;
  return f;
}

BusErrors classify_error_frame(std::uint32_t err_class, const std::array<std::uint8_t, 8>& data) noexcept {
  BusErrors e;
  if (err_class & CAN_ERR_BUSOFF) e.bus_off = true;
  if (err_class & CAN_ERR_RESTARTED) e.restarted = true;
  if (err_class & CAN_ERR_CRTL) {
    const std::uint8_t c = data[1];
    if (c & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING)) e.warning = true;
    if (c & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)) e.passive = true;
  }
  if (err_class &
      (CAN_ERR_TX_TIMEOUT | CAN_ERR_LOSTARB | CAN_ERR_PROT | CAN_ERR_TRX | CAN_ERR_ACK | CAN_ERR_BUSERROR))
    e.other = true;
  return e;
}

}  // namespace acequia::hal::codec
