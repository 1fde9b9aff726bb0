#include "acequia/runtime/operator_command.hpp"

#include <fmt/format.h>

#include <array>

#include "acequia/formats/strict_number.hpp"

namespace acequia::runtime {
namespace {
constexpr std::size_t kMaxWords = 8;

// Splits on spaces and tabs; false if there are more than kMaxWords words.
bool split(std::string_view line, std::array<std::string_view, kMaxWords>* w, std::size_t* n) {
  *n = 0;
  std::size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
    if (i == line.size()) break;
    std::size_t j = i;
    while (j < line.size() && line[j] != ' ' && line[j] != '\t') ++j;
    if (*n == kMaxWords) return false;
    (*w)[(*n)++] = line.substr(i, j - i);
    i = j;
  }
  return true;
}

OperatorRequest refused(std::string why) {
  OperatorRequest r;
  r.kind = OperatorRequest::Kind::kRefused;
  r.reply = "refused: " + std::move(why);
  return r;
}

std::string printable(std::string_view s) {
  std::string o;
  for (char c : s.substr(0, 40)) o += (c >= 0x20 && c < 0x7f) ? c : '?';
  return o;
}
}  // namespace

bool parse_mode(std::string_view name, loop::Mode* out) noexcept {
  for (auto m : {loop::Mode::kAuto, loop::Mode::kPi, loop::Mode::kManual, loop::Mode::kHold})
    if (name == loop::mode_name(m)) {
      *out = m;
      return true;
    }
  return false;
}

OperatorRequest parse_operator_line(std::string_view line, const control::PlantModel& site,
                                    const loop::LoopConfig& cfg) {
  if (!line.empty() && line.back() == '\r') line.remove_suffix(1);  // telnet, nc -C
  if (line.size() > kMaxOperatorLine)
    return refused(fmt::format("line longer than {} bytes", kMaxOperatorLine));
  for (char ch : line)
    if ((ch < 0x20 && ch != '\t') || ch == 0x7f) return refused("control characters in the command line");
  std::array<std::string_view, kMaxWords> w{};
  std::size_t n = 0;
  if (!split(line, &w, &n)) return refused("too many words");
  if (n == 0) return refused("empty command (status, setpoint, mode, manual, ack, rearm)");
  const std::string_view verb = w[0];
  auto index = [&](std::string_view tok, int count, const char* what, std::int16_t* out) -> std::string {
    long v = 0;
    if (!formats::parse_int(tok, 1, count, &v))
      return fmt::format("{} must be a whole number 1..{}, got '{}'", what, count, printable(tok));
    *out = static_cast<std::int16_t>(v - 1);
    return {};
  };
  auto real = [&](std::string_view tok, const char* what, double* out) -> std::string {
    if (!formats::parse_real(tok, out))
      return fmt::format("{} must be a finite number, got '{}'", what, printable(tok));
    return {};
  };
  OperatorRequest r;
  r.kind = OperatorRequest::Kind::kCommand;
  loop::Command& c = r.command;
  if (verb == "status") {
    if (n != 1) return refused("usage: status");
    r.kind = OperatorRequest::Kind::kStatus;
    return r;
  }
  if (verb == "setpoint") {
    if (n < 3 || n > 4) return refused("usage: setpoint POOL LEVEL_M [RAMP_M_S]");
    c.kind = loop::CommandKind::kSetpoint;
    if (auto e = index(w[1], site.n_pools, "POOL", &c.index); !e.empty()) return refused(e);
    if (auto e = real(w[2], "LEVEL_M", &c.value); !e.empty()) return refused(e);
    if (n == 4)
      if (auto e = real(w[3], "RAMP_M_S", &c.ramp_m_s); !e.empty()) return refused(e);
  } else if (verb == "mode") {
    if (n != 3) return refused("usage: mode GATE|all auto|pi|manual|hold");
    if (!parse_mode(w[2], &c.mode))
      return refused(fmt::format("unknown mode '{}' (auto, pi, manual, hold)", printable(w[2])));
    if (w[1] == "all") {
      c.kind = loop::CommandKind::kBoxMode;
    } else {
      c.kind = loop::CommandKind::kMode;
      if (auto e = index(w[1], site.n_gates, "GATE", &c.index); !e.empty()) return refused(e + " or all");
    }
  } else if (verb == "manual") {
    if (n != 3) return refused("usage: manual GATE OPENING_M");
    c.kind = loop::CommandKind::kManualOpening;
    if (auto e = index(w[1], site.n_gates, "GATE", &c.index); !e.empty()) return refused(e);
    if (auto e = real(w[2], "OPENING_M", &c.value); !e.empty()) return refused(e);
  } else if (verb == "ack" || verb == "rearm") {
    if (n != 1) return refused(fmt::format("usage: {}", verb));
    c.kind = verb == "ack" ? loop::CommandKind::kAck : loop::CommandKind::kRearm;
  } else {
    return refused(
        fmt::format("unknown command '{}' (status, setpoint, mode, manual, ack, rearm)", printable(verb)));
  }
  if (const auto e = loop::validate_command(c, site, cfg); e != loop::CommandError::kOk) {
    if (e == loop::CommandError::kOutOfRange && c.kind == loop::CommandKind::kSetpoint) {
      const control::Pool& pl = site.pools[static_cast<std::size_t>(c.index)];
      return refused(fmt::format("{} (pool {}'s operating band is [{}, {}] m)", loop::command_error_name(e),
                                 c.index + 1, pl.band_min_m(), pl.band_max_m()));
    }
    return refused(loop::command_error_name(e));
  }
  return r;
}

}  // namespace acequia::runtime
