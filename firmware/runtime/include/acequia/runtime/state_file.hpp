#pragma once
// Persisted operator state: setpoints (and a ramp in progress), modes, manual openings, latched
// faults and their acknowledgement, the last gate openings and disturbance estimates. Written
// atomically (formats::write_file_atomic: temp file, fsync, rename, fsync of the directory) with a
// version and a sha256, by the state keeper (runtime::StateKeeper) whenever the loop's state
// generation moves, before a front end acknowledges the change.
//
// Its freshness is never judged on the wall clock (an RTC reset to 1970, a clock a day back or in
// 2099 must not erase a latched fault): each save carries a sequence number, the kernel's boot id
// and CLOCK_BOOTTIME; the wall clock is written only to be reported. Setpoints, modes and latched
// faults are restored whatever the file's age; only the disturbance estimates (a warm start of the
// observers) need a known, recent age: the same boot and a CLOCK_BOOTTIME age below
// `state.max_age_s`. Measurements always win over the file: levels and openings are read fresh.
#include <array>
#include <cstdint>
#include <optional>
#include <string>

#include "acequia/control/capacity.hpp"
#include "acequia/loop/control_loop.hpp"

namespace acequia::runtime {

inline constexpr int kStateVersion = 2;

struct PersistedState {
  std::string config_hash;
  int version = kStateVersion;  // of the file it was read from (1: an older firmware's)
  std::uint64_t seq = 0;        // the save's number: each save is the last one's + 1
  std::string boot_id;          // /proc/sys/kernel/random/boot_id at save
  double boot_s = 0.0;          // CLOCK_BOOTTIME at save (an age only within the same boot)
  double wall_unix_s = 0.0;     // CLOCK_REALTIME at save: reported, never trusted
  int n_pools = 0, n_gates = 0;
  loop::Mode box_mode = loop::Mode::kAuto;
  std::array<double, control::kMaxPools> setpoint_m{}, target_m{}, ramp_m_s{}, disturbance_rate_m_s{};
  std::array<std::uint16_t, control::kMaxPools> level_faults{};
  std::array<bool, control::kMaxPools> level_acked{};
  std::array<loop::Mode, control::kMaxGates> gate_mode{};
  std::array<double, control::kMaxGates> manual_m{}, last_opening_m{};
  std::array<std::uint16_t, control::kMaxGates> gate_faults{};
  std::array<bool, control::kMaxGates> gate_acked{};
  std::uint16_t box_faults = 0;
};

// Where and when a save happens: the identity of this boot and its clocks.
struct SaveStamp {
  std::uint64_t seq = 0;
  std::string boot_id;
  double boot_s = 0.0, wall_unix_s = 0.0;
};
// This boot's id (empty if the kernel does not tell) and the present clocks.
SaveStamp stamp_now(std::uint64_t seq);
std::string this_boot_id();
double boottime_s() noexcept;

PersistedState state_from_snapshot(const loop::Snapshot& s, const std::string& config_hash,
                                   const SaveStamp& stamp);
std::string state_to_text(const PersistedState& st);
// Atomic write; returns false with *err on failure (the old file stays whole).
bool write_state(const std::string& path, const PersistedState& st, std::string* err);

enum class StateLoad { kOk, kMissing, kTorn, kMismatch };
const char* state_load_name(StateLoad s) noexcept;
StateLoad read_state(const std::string& path, const std::string& config_hash, PersistedState* out,
                     std::string* why);
// The same on the file's text (`path` names it in messages): tests and the fuzzer. Never kMissing.
StateLoad parse_state(const std::string& path, const std::string& text, const std::string& config_hash,
                      PersistedState* out, std::string* why);

// How old a loaded state is, as far as can be known without the wall clock.
struct StateAge {
  bool same_boot = false;  // saved during this boot (boot ids equal and known)
  double age_s = -1.0;     // CLOCK_BOOTTIME age; only when same_boot
  bool recent = false;     // same boot and age_s <= max_age_s: the disturbance estimates are used
  std::string note;        // one line for the log: age or boot, and the wall clocks (reported only)
};
StateAge judge_age(const PersistedState& st, const SaveStamp& now, double max_age_s);

}  // namespace acequia::runtime
