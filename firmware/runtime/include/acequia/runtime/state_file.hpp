#pragma once
// Persisted operator state: setpoints, modes, manual openings, latched faults, last gate openings.
// Written atomically (temp file, fsync, rename, fsync of the directory) with a version and a
// sha256; on restart it is used only if it is whole, matches the running config/gains hash and is
// recent. Measurements always win over it: levels and openings are read fresh at start-up.
#include <array>
#include <cstdint>
#include <optional>
#include <string>

#include "acequia/control/capacity.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

inline constexpr int kStateVersion = 1;

struct PersistedState {
  std::string config_hash;
  double saved_unix_s = 0.0;  // CLOCK_REALTIME at save (for the age check only)
  int n_pools = 0, n_gates = 0;
  loop::Mode box_mode = loop::Mode::kAuto;
  std::array<double, control::kMaxPools> setpoint_m{}, ramp_m_s{}, disturbance_rate_m_s{};
  std::array<std::uint16_t, control::kMaxPools> level_faults{};
  std::array<loop::Mode, control::kMaxGates> gate_mode{};
  std::array<double, control::kMaxGates> manual_m{}, last_opening_m{};
  std::array<std::uint16_t, control::kMaxGates> gate_faults{};
  std::uint16_t box_faults = 0;
};

PersistedState state_from_snapshot(const loop::Snapshot& s, const std::string& config_hash,
                                   double now_unix_s);
std::string state_to_text(const PersistedState& st);
// Atomic write; returns false with *err on failure (the old file stays).
bool write_state(const std::string& path, const PersistedState& st, std::string* err);

enum class StateLoad { kOk, kMissing, kTorn, kMismatch, kStale };
const char* state_load_name(StateLoad s) noexcept;
StateLoad read_state(const std::string& path, const std::string& config_hash, double now_unix_s,
                     double max_age_s, PersistedState* out, std::string* why);
// The same on the file's text (`path` names it in messages): tests and the fuzzer. Never kMissing.
StateLoad parse_state(const std::string& path, const std::string& text, const std::string& config_hash,
                      double now_unix_s, double max_age_s, PersistedState* out, std::string* why);

}  // namespace acequia::runtime
