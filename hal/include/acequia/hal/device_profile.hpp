#pragma once
// Device register maps as data (LinuxCNC's mb2hal is the model): where a level sensor keeps its
// level, status and measurement counter, where a gate actuator takes its target and control word
// and reports its position, status and echo counter -- table, address, type, word order, scaling,
// bits. The Modbus backend reads and writes through a profile; the simulated rig lays out its
// registers from the same profile. A new vendor's device is a profile file (deploy/devices/), not
// a C++ change. The shipped default profiles are today's acequia maps (docs/RIG.md), and a test
// checks that the files in deploy/devices/ say exactly what the built-in defaults say.
//
// Values: metres = raw x scale + offset (raw in the register's type). Bits are 0..15, -1: the
// device has no such bit. All decoding is pure and RT-safe (the I/O thread calls it per reply).
#include <array>
#include <cstdint>
#include <string>

#include "acequia/hal/codec.hpp"

namespace acequia::hal {

enum class RegTable : std::uint8_t { kInput = 0, kHolding = 1 };  // FC 4 / FC 3 (writes: holding only)
enum class RegType : std::uint8_t { kFloat32 = 0, kInt32 = 1, kUint32 = 2, kInt16 = 3, kUint16 = 4 };
enum class FieldOrder : std::uint8_t { kLink = 0, kHighFirst = 1, kLowFirst = 2 };  // 32-bit word order

struct RegField {
  bool present = true;
  RegTable table = RegTable::kInput;
  int address = 0;
  RegType type = RegType::kFloat32;
  FieldOrder order = FieldOrder::kLink;
  double scale = 1.0, offset = 0.0;
  [[nodiscard]] int width() const noexcept {
    return type == RegType::kInt16 || type == RegType::kUint16 ? 1 : 2;
  }
};

struct SensorProfile {
  std::string name = "acequia-level-sensor";
  RegField level{true, RegTable::kInput, 0, RegType::kFloat32};
  RegField status{true, RegTable::kInput, 2, RegType::kUint16};
  int fault_bit = 0, out_of_range_bit = 1;
  RegField counter{true, RegTable::kInput, 3, RegType::kUint16};
};

struct GateProfile {
  std::string name = "acequia-gate-actuator";
  RegField target{true, RegTable::kHolding, 0, RegType::kFloat32};
  RegField control{true, RegTable::kHolding, 2, RegType::kUint16};
  int enable_bit = 0, halt_bit = 1, fault_reset_bit = 7;
  RegField position{true, RegTable::kInput, 0, RegType::kFloat32};
  RegField status{true, RegTable::kInput, 2, RegType::kUint16};
  int moving_bit = 0, reached_bit = 1, fault_bit = 2, local_bit = 3, open_limit_bit = 4, closed_limit_bit = 5;
  RegField echo{true, RegTable::kInput, 3, RegType::kUint16};  // present = false: the device has none
};

// The registers of one table a device's fields need, as one contiguous request.
struct RegSpan {
  int first = 0, count = 0;  // count 0: nothing in this table
};
RegSpan read_span(const SensorProfile& p, RegTable t) noexcept;
RegSpan read_span(const GateProfile& p, RegTable t) noexcept;  // position, status, echo
// The holding registers of one command write: the target and the control word, one request if they
// are contiguous, else two (false: *second holds the control word's span).
bool write_spans(const GateProfile& p, RegSpan* first, RegSpan* second) noexcept;

// Decodes a field from the registers of its table read as `span` (raw x scale + offset).
double decode_field(const RegField& f, const std::uint16_t* regs, const RegSpan& span,
                    codec::WordOrder link_order) noexcept;
// The raw value the other word order would give (commissioning hints); NaN for 16-bit fields.
double decode_field_swapped(const RegField& f, const std::uint16_t* regs, const RegSpan& span,
                            codec::WordOrder link_order) noexcept;
// Encodes metres into a field (rounded and saturated for integer types); false if not representable.
bool encode_field(const RegField& f, double value, std::uint16_t* regs, const RegSpan& span,
                  codec::WordOrder link_order) noexcept;
// Reads a 16-bit field's raw value.
std::uint16_t field_u16(const RegField& f, const std::uint16_t* regs, const RegSpan& span) noexcept;

// The device's status word as acequia's canonical bits (codec::kSt*, kSensorFault, kSensorRange).
std::uint16_t canonical_gate_status(const GateProfile& p, std::uint16_t device_status) noexcept;
std::uint16_t device_gate_status(const GateProfile& p, std::uint16_t canonical) noexcept;
// The canonical control word (codec::kCtl*) as the device's bits, and back.
std::uint16_t device_control(const GateProfile& p, std::uint16_t canonical) noexcept;
std::uint16_t canonical_control(const GateProfile& p, std::uint16_t device_word) noexcept;
inline constexpr std::uint16_t kSensorFault = 1U << 0, kSensorRange = 1U << 1;  // canonical sensor status
std::uint16_t canonical_sensor_status(const SensorProfile& p, std::uint16_t device_status) noexcept;
std::uint16_t device_sensor_status(const SensorProfile& p, std::uint16_t canonical) noexcept;

// A field can be written only in the holding table; every address must fit a Modbus request.
// Empty if the profile is usable, else why not (names the field).
std::string check_profile(const SensorProfile& p);
std::string check_profile(const GateProfile& p);

}  // namespace acequia::hal
