#pragma once
// The operator socket's command language, parsed as a pure function (one line in, a request out)
// so that it can be tested and fuzzed without a socket:
//   status
//   setpoint POOL LEVEL_M [RAMP_M_S]
//   mode GATE|all auto|pi|manual|hold
//   manual GATE OPENING_M
//   ack | rearm
// Numbers are parsed strictly (the whole token; pool and gate numbers are whole, 1..n, never
// truncated), extra words are refused, and the command must pass the loop's own acceptance rules
// (loop::validate_command) before it is queued.
#include <string>
#include <string_view>

#include "acequia/control/model.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

struct OperatorRequest {
  enum class Kind : std::uint8_t { kStatus, kCommand, kRefused };
  Kind kind = Kind::kRefused;
  loop::Command command{};  // kCommand: validated, id not yet set
  std::string reply;        // kRefused: "refused: <why>"
};

// Longest command line accepted (bytes, without the newline).
inline constexpr std::size_t kMaxOperatorLine = 512;

OperatorRequest parse_operator_line(std::string_view line, const control::PlantModel& site,
                                    const loop::LoopConfig& cfg);

bool parse_mode(std::string_view name, loop::Mode* out) noexcept;  // auto, pi, manual, hold

}  // namespace acequia::runtime
