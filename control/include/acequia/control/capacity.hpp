#pragma once
// Compile-time capacities. Every runtime structure is sized by these, so nothing in the loop allocates.
namespace acequia::control {
inline constexpr int kMaxPools = 8;
inline constexpr int kMaxGates = 8;
inline constexpr int kMaxElementsPerPool = 4;
inline constexpr int kMaxElements = kMaxPools * kMaxElementsPerPool;
// Longest prediction horizon per pool (samples) and the resulting stacked prediction rows.
inline constexpr int kMaxHorizon = 64;
inline constexpr int kMaxRows = kMaxPools * kMaxHorizon;
// Input history kept per gate in the Ts-rate controller state (samples of Ts).
inline constexpr int kMaxHistoryTs = 24;
// Controller state: one state per element plus the per-gate input history.
inline constexpr int kMaxStates = kMaxElements + kMaxGates * kMaxHistoryTs;
// Input history per gate for the fine-step simulators (steps of the simulator's own period).
inline constexpr int kMaxHistoryFine = 8192;
// Control moves stacked over the control horizons (offline design only uses this as a bound).
inline constexpr int kMaxMoves = kMaxGates * kMaxHorizon;
inline constexpr int kObsOrder = 3;  // GPI observer: residual, its rate, the rate's derivative
}  // namespace acequia::control
