#pragma once
// Telemetry rows, one per loop tick, handed from the loop thread to the logger thread through a
// lock-free ring (the loop never waits for a disk): every tick is written, and a row the logger
// could not take in time is counted as dropped and reported, never lost silently.
#include <array>
#include <cstdint>

#include "acequia/control/capacity.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"

namespace acequia::runtime {

struct TelemetryRow {
  std::uint64_t tick = 0;
  double t_s = 0.0;
  std::uint16_t box_faults = 0;
  double tick_us = 0.0;
  int n_pools = 0, n_gates = 0;
  struct Pool {
    double level_m = 0.0, setpoint_m = 0.0;
    std::uint8_t quality = 0;
    std::uint16_t faults = 0;
  };
  struct Gate {
    double command_m = 0.0, position_m = 0.0;
    const char* label = "";  // a static string (loop::gate_label)
    std::uint16_t faults = 0;
  };
  std::array<Pool, control::kMaxPools> pools{};
  std::array<Gate, control::kMaxGates> gates{};
};

// 2^10 rows: 17 minutes of ticks at 1 s, 20 s at 50x real time, before the logger must have caught up.
using TelemetryRing = loop::SpscRing<TelemetryRow, 1024>;

// RT-safe: the row of a snapshot (fixed-size copy).
TelemetryRow telemetry_row(const loop::Snapshot& s) noexcept;

}  // namespace acequia::runtime
