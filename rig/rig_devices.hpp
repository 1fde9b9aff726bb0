#pragma once
// Device-side helpers of the simulated rig (acequia-rig): what the field devices of the PAC-UPC
// bench do with bytes. hal/codec.hpp is written from the controller's side (it encodes commands
// and decodes status); the rig is the other end, so it decodes commands and NMT, encodes status,
// and frames Modbus RTU itself. Pure functions, no I/O (unit-testable).
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "acequia/hal/codec.hpp"

namespace acequia::rig {

// ---- CAN (layouts in hal/codec.hpp) ----
struct CanCommand {
  double target_m = 0.0;
  std::uint16_t control = 0;
  std::uint8_t seq = 0;
};
// Command frame 0x200+node: refused (kOutOfRange) when the target lies outside [min_m, max_m];
// kShort/kLong on a wrong length.
hal::codec::DecodeError decode_command(int node, const hal::codec::Frame& f, double min_m, double max_m,
                                       CanCommand* c) noexcept;
hal::codec::Frame encode_status(int node, double opening_m, std::uint16_t status, std::uint8_t echo_seq,
                                std::uint8_t error) noexcept;

// NMT (id 0x000, 2 bytes: command specifier, node or 0 for all).
inline constexpr std::uint8_t kNmtStart = 0x01, kNmtStop = 0x02, kNmtEnterPreOp = 0x80, kNmtResetNode = 0x81,
                              kNmtResetComm = 0x82, kNmtStopped = 0x04;
struct NmtCommand {
  std::uint8_t cs = 0;
  std::uint8_t node = 0;
};
hal::codec::DecodeError decode_nmt(const hal::codec::Frame& f, NmtCommand* n) noexcept;

// Error codes in the status frame's last byte.
inline constexpr std::uint8_t kErrNone = 0x00, kErrLossOfSignal = 0x01, kErrStall = 0x02, kErrFault = 0x03,
                              kErrRefused = 0x04, kErrLocal = 0x05;

// ---- Modbus ----
// CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF); on the wire low byte first.
std::uint16_t crc16(const std::uint8_t* p, std::size_t n) noexcept;
// Length of an RTU *request* ADU (unit id, function, data, CRC) starting at buf[0], from its
// function code: >0 the total length; 0 not enough bytes yet to tell; -1 unknown function code
// (the frame then ends at the inter-frame silence).
int rtu_request_length(const std::uint8_t* buf, std::size_t n) noexcept;
// Whether buf[0..n) is a complete RTU ADU with a correct CRC.
bool rtu_crc_ok(const std::uint8_t* buf, std::size_t n) noexcept;

// Sensor input registers 0..3: level float32 high word first, status word, counter (16 bits).
inline constexpr std::uint16_t kSensorFault = 1U << 0, kSensorOutOfRange = 1U << 1;
void sensor_registers(float level_m, std::uint16_t status, std::uint32_t counter, std::uint16_t* ir) noexcept;

// A write request to a gate's holding registers 0..2, applied to a copy of them so the new target
// can be checked before libmodbus stores it. `pdu` starts at the function code.
enum class GateWrite : std::uint8_t {
  kNotAWrite,    // not a register write: let libmodbus answer
  kPassThrough,  // a write libmodbus refuses itself (address or count out of range): nothing stored
  kMalformed,    // byte count and length disagree: refuse with ILLEGAL_DATA_VALUE (libmodbus would not)
  kOk,           // hr_out holds HR 0..2 after the write
};
GateWrite apply_gate_write(const std::uint8_t* pdu, std::size_t pdu_len, const std::uint16_t* hr_in,
                           std::uint16_t* hr_out) noexcept;

// ---- control socket ----
// Splits a command line into words (spaces and tabs).
std::vector<std::string> split_words(const std::string& line);

}  // namespace acequia::rig
