#include "acequia/runtime/status_text.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

namespace acequia::runtime {
namespace {
using acequia::us;
}  // namespace

const char* quality_name(hal::Quality q) noexcept {
  switch (q) {
    case hal::Quality::kGood:
      return "good";
    case hal::Quality::kUncertain:
      return "uncertain";
    case hal::Quality::kBad:
      return "BAD";
  }
  return "?";
}
std::string level_faults_text(std::uint16_t b) {
  std::string s;
  for (std::uint16_t bit = 1; bit != 0 && bit <= 0x20; bit = static_cast<std::uint16_t>(bit << 1))
    if (b & bit) {
      if (!s.empty()) s += ',';  // (appending in place: GCC 12 misreads the operator+ form, -Wrestrict)
      s += loop::level_fault_name(bit);
    }
  return s.empty() ? "-" : s;
}
std::string gate_faults_text(std::uint16_t b) {
  std::string s;
  for (std::uint16_t bit = 1; bit != 0 && bit <= 0x10; bit = static_cast<std::uint16_t>(bit << 1))
    if (b & bit) {
      if (!s.empty()) s += ',';  // (appending in place: GCC 12 misreads the operator+ form, -Wrestrict)
      s += loop::gate_fault_name(bit);
    }
  return s.empty() ? "-" : s;
}

std::string format_status(const loop::Snapshot& s, const control::PlantModel& site) {
  std::string o =
      s.monitor_only ? "MONITOR ONLY: reading and supervising everything, commanding nothing\n" : "";
  o += fmt::format("tick {} mode {} box-faults {} commands {} events-dropped {}\n", s.tick,
                   loop::mode_name(s.box_mode), s.box_faults == 0 ? "-" : "overrun", s.commands,
                   s.events_dropped);
  o += fmt::format("timing: last {:.1f} us max {:.1f} us overruns {} skipped {} wake-latency max {:.1f} us\n",
                   1e6 * s.timing.last_tick_s, 1e6 * s.timing.max_tick_s, s.timing.overruns,
                   s.timing.skipped_periods, 1e6 * s.timing.max_wake_latency_s);
  o += fmt::format(
      "tick-time histogram: <10us {} <100us {} <1ms {} <10ms {} <100ms {} <1s {} <10s {} more {}\n",
      s.timing.hist[0], s.timing.hist[1], s.timing.hist[2], s.timing.hist[3], s.timing.hist[4],
      s.timing.hist[5], s.timing.hist[6], s.timing.hist[7]);
  o += fmt::format("phases max [us]: read {:.1f} supervise+estimate {:.1f} control {:.1f} write {:.1f}\n",
                   1e6 * s.timing.max_phase_s[0], 1e6 * s.timing.max_phase_s[1],
                   1e6 * s.timing.max_phase_s[2], 1e6 * s.timing.max_phase_s[3]);
  for (int p = 0; p < s.n_pools; ++p) {
    const auto& ps = s.pools[us(p)];
    // A latched fault says whether its cause is still there: the supervisor judges every sample
    // while the fault is latched, and a re-arm clears exactly when the last sample passed.
    std::string hint;
    if (ps.faults != 0) {
      if (ps.cause_gone)
        hint = " (cause gone: re-arm to clear)";
      else if (ps.active != 0)
        hint = " (active: " + level_faults_text(ps.active) + ")";
      else
        hint = " (active: no fresh sample yet)";
    }
    o += fmt::format(
        "pool {} ({}): level {:.4f} m setpoint {:.4f} m (target {:.4f}) quality {} age {:.1f} s faults "
        "{}{}{}\n",
        p + 1, site.pools[us(p)].name, ps.level_m, ps.setpoint_m, ps.target_m, quality_name(ps.quality),
        ps.age_s, level_faults_text(ps.faults), hint, ps.acked ? " (acknowledged)" : "");
  }
  for (int g = 0; g < s.n_gates; ++g) {
    const auto& gs = s.gates[us(g)];
    o +=
        fmt::format("gate {} ({}): mode {} driven-by {} command {:.4f} m position {:.4f} m {} faults {}{}\n",
                    g + 1, site.gates[us(g)].name, loop::mode_name(gs.mode), loop::gate_label(gs, s.auto_law),
                    gs.command_m, gs.position_m, gs.enabled ? "enabled" : "stopped",
                    gate_faults_text(gs.faults), gs.acked ? " (acknowledged)" : "");
    if (s.monitor_only) o += fmt::format("  would command {:.4f} m\n", gs.would_command_m);
  }
  return o;
}

}  // namespace acequia::runtime
