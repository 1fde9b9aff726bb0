#include "acequia/runtime/telemetry.hpp"

namespace acequia::runtime {

TelemetryRow telemetry_row(const loop::Snapshot& s) noexcept {
  TelemetryRow r;
  r.tick = s.tick;
  r.t_s = static_cast<double>(s.stamp_ns) * 1e-9;
  r.box_faults = s.box_faults;
  r.tick_us = 1e6 * s.timing.last_tick_s;
  r.n_pools = s.n_pools;
  r.n_gates = s.n_gates;
  for (std::size_t i = 0; i < static_cast<std::size_t>(s.n_pools); ++i) {
    const auto& p = s.pools[i];
    r.pools[i] = TelemetryRow::Pool{p.level_m, p.setpoint_m, static_cast<std::uint8_t>(p.quality), p.faults};
  }
  for (std::size_t i = 0; i < static_cast<std::size_t>(s.n_gates); ++i) {
    const auto& g = s.gates[i];
    r.gates[i] = TelemetryRow::Gate{g.command_m, g.position_m, loop::gate_label(g, s.auto_law), g.faults};
  }
  return r;
}

}  // namespace acequia::runtime
