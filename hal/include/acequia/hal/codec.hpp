#pragma once
// Byte-level codecs for the field devices (no I/O; RT-safe; the bus backends build on these).
//
// Modbus registers: 16-bit words; 32-bit values span two registers in either word order. The
// project's own converters (libmodbus 3.1.6's float helpers have word-order bugs).
//
// CAN (CANopen-style) gate actuator i:
//   command 0x200+i, 8 bytes: target opening int32 LE [um]; control word u16 LE (bit 0 enable,
//           bit 1 halt, bit 2 no target, bit 7 fault reset); sequence u8; reserved 0. With bit 2
//           the target field is not a target: the drive stops where it stands and keeps no new
//           target (the controller does not know the gate's opening, e.g. `acequia safe-stop`
//           after a crash); the field then carries INT32_MIN (0x80000000), outside every travel,
//           so a drive that does not know bit 2 refuses the frame rather than moving. Bit 2 never
//           comes with bit 0.
//   status  0x180+i, 8 bytes: actual opening int32 LE [um]; status word u16 LE (bit 0 moving,
//           bit 1 target reached, bit 2 fault, bit 3 local, bit 4 open limit, bit 5 closed limit);
//           echo of the last command sequence u8; error code u8
//   heartbeat 0x700+i, 1 byte NMT state (0x05 operational, 0x7F pre-operational)
//   NMT start: id 0x000, {0x01, node}
#include <array>
#include <cstdint>

namespace acequia::hal::codec {

enum class WordOrder : std::uint8_t { kHighFirst, kLowFirst };

void put_u32(std::uint32_t v, WordOrder o, std::uint16_t* regs) noexcept;
std::uint32_t get_u32(const std::uint16_t* regs, WordOrder o) noexcept;
void put_f32(float v, WordOrder o, std::uint16_t* regs) noexcept;
float get_f32(const std::uint16_t* regs, WordOrder o) noexcept;
inline std::int16_t get_i16(std::uint16_t r) noexcept {
  return static_cast<std::int16_t>(r);
}
inline std::int32_t get_i32(const std::uint16_t* regs, WordOrder o) noexcept {
  return static_cast<std::int32_t>(get_u32(regs, o));
}

// ---- CAN ----
inline constexpr std::uint32_t kCobCommand = 0x200, kCobStatus = 0x180, kCobHeartbeat = 0x700,
                               kCobNmt = 0x000;
inline constexpr std::uint16_t kCtlEnable = 1U << 0, kCtlHalt = 1U << 1, kCtlFaultReset = 1U << 7;
// No target (CAN: the command's target field is INT32_MIN and means nothing; Modbus: only the
// control word is written). Set with kCtlHalt by a halt for a gate whose opening is not known.
inline constexpr std::uint16_t kCtlNoTarget = 1U << 2;
inline constexpr std::int32_t kNoTargetUm = INT32_MIN;
inline constexpr std::uint16_t kStMoving = 1U << 0, kStReached = 1U << 1, kStFault = 1U << 2,
                               kStLocal = 1U << 3, kStOpenLimit = 1U << 4, kStClosedLimit = 1U << 5;
inline constexpr std::uint8_t kNmtOperational = 0x05, kNmtPreOperational = 0x7F;

struct Frame {           // what a SocketCAN can_frame carries, without the kernel header
  std::uint32_t id = 0;  // 11-bit standard id (flags stripped)
  std::uint8_t dlc = 0;
  std::array<std::uint8_t, 8> data{};
};

enum class DecodeError : std::uint8_t { kOk, kWrongId, kShort, kLong, kOutOfRange, kUnknownNmt };

// Command for node `node` (1..127): target opening in m -> int32 um (rounded), refused when not
// finite or outside [min_m, max_m]. With kCtlNoTarget in `control` the target is not used (the
// field is kNoTargetUm); refused if kCtlEnable is set too.
DecodeError encode_command(int node, double target_m, std::uint16_t control, std::uint8_t seq, double min_m,
                           double max_m, Frame* f) noexcept;

struct GateStatus {
  double opening_m = 0.0;
  std::uint16_t status = 0;
  std::uint8_t echo_seq = 0, error = 0;
};
DecodeError decode_status(int node, const Frame& f, GateStatus* s) noexcept;
DecodeError decode_heartbeat(int node, const Frame& f, std::uint8_t* nmt) noexcept;
Frame encode_nmt_start(int node) noexcept;
Frame encode_heartbeat(int node, std::uint8_t state) noexcept;

// SocketCAN error frames (CAN_ERR_FLAG set): what the controller must react to.
struct BusErrors {
  bool warning = false, passive = false, bus_off = false, restarted = false, other = false;
};
// `err_class` is can_id & CAN_ERR_MASK, `data` the frame's 8 data bytes.
BusErrors classify_error_frame(std::uint32_t err_class, const std::array<std::uint8_t, 8>& data) noexcept;

}  // namespace acequia::hal::codec
