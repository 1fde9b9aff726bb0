#pragma once
// Fixed-size POD events the loop hands to the logger thread, and operator commands the control
// socket hands to the loop.
#include <cstdint>

namespace acequia::loop {

enum class EventKind : std::uint16_t {
  kStarted,
  kStopped,
  kFaultLatched,  // index: pool (level faults) or gate; code: fault bits; a: value
  kFaultCleared,  // re-armed
  kAlarmAcked,
  kModeChanged,      // index: gate (-1: box); code: new mode
  kSetpointChanged,  // index: pool; a: target [m]; b: ramp [m/s]
  kGateCommand,      // index: gate; a: target [m]; b: measured [m]; code: reason (GateReason)
  kOverrun,          // code: consecutive overruns; a: tick duration [s]
  kCommandRefused,   // code: CommandError
  kSampleRejected,   // index: pool; code: fault bit; a: value
  kBoxFault,         // code: box fault bits
  kFaultResetSent,   // re-arm: code: bit g, gate g's drive gets the fault-reset pulse
};

enum class GateReason : std::uint16_t { kControl, kManual, kHold, kFaultHold, kFaultPreset, kLocal, kStop };

struct Event {
  std::int64_t t_ns = 0;
  EventKind kind = EventKind::kStarted;
  std::int16_t index = -1;
  std::uint32_t code = 0;
  double a = 0.0, b = 0.0;
};

enum class Mode : std::uint8_t { kAuto = 0, kPi = 1, kManual = 2, kHold = 3 };
const char* mode_name(Mode m) noexcept;

enum class CommandKind : std::uint8_t { kSetpoint, kMode, kBoxMode, kManualOpening, kAck, kRearm };

struct Command {
  CommandKind kind = CommandKind::kAck;
  std::int16_t index = -1;  // pool or gate (-1: all)
  Mode mode = Mode::kAuto;
  double value = 0.0;  // setpoint [m] or opening [m]
  double ramp_m_s = 0.0;
  std::uint32_t id = 0;
};

}  // namespace acequia::loop
