#pragma once
// Supervision of level sensors and gates (RT-safe, fixed size). Every check is per channel, so a
// fault takes out one pool or one gate and the rest keeps running. Faults latch until an operator
// re-arms; a value that fails a check never reaches the observer, the GPC or a gate.
#include <array>
#include <cstdint>

#include "acequia/control/model.hpp"
#include "acequia/hal/hal.hpp"

namespace acequia::loop {

// Level faults (bits).
inline constexpr std::uint16_t kLvlNan = 1U << 0;      // not finite
inline constexpr std::uint16_t kLvlRange = 1U << 1;    // outside the sensor range
inline constexpr std::uint16_t kLvlRate = 1U << 2;     // faster than water can move (spike)
inline constexpr std::uint16_t kLvlStuck = 1U << 3;    // frozen while the canal should have moved
inline constexpr std::uint16_t kLvlStale = 1U << 4;    // no new measurement
inline constexpr std::uint16_t kLvlQuality = 1U << 5;  // device reports bad
// Gate faults (bits).
inline constexpr std::uint16_t kGateStall = 1U << 0;        // commanded, not moving
inline constexpr std::uint16_t kGateUncommanded = 1U << 1;  // moving away from its target
inline constexpr std::uint16_t kGateActuator = 1U << 2;     // actuator reports a fault
inline constexpr std::uint16_t kGateStale = 1U << 3;        // position unreadable
inline constexpr std::uint16_t kGateOverspeed = 1U << 4;    // faster than the motor can travel
// Box faults (bits).
inline constexpr std::uint16_t kBoxOverrun = 1U << 0;
inline constexpr std::uint16_t kBoxHal = 1U << 1;

const char* level_fault_name(std::uint16_t bit) noexcept;
const char* gate_fault_name(std::uint16_t bit) noexcept;

enum class FaultAction : std::uint8_t { kHoldStop, kPreset };

struct LevelSupervision {
  double max_rate_m_s = 0.002;  // faster changes are rejected (plus the noise allowance)
  double noise_m = 0.005;       // allowance for measurement noise in the rate check
  double bad_after_s = 5.0;     // rejected this long in a row: latched fault
  double stale_s = 5.0;         // no new measurement this long: latched fault
  double stuck_s = 120.0;       // an identical reading this long ...
  // ... while the controller's internal model expected the level to move this far (beyond the
  // residual's trend, see check_level): latched stuck fault.
  double stuck_change_m = 0.01;
  // The residual's trend is measured over this window before the reading froze; the expected change
  // must also exceed stuck_change_m x (elapsed / window), the trend's own uncertainty.
  double stuck_trend_window_s = 600.0;
};

// A level sensor as declared (site file, or a simulation's scenario): white noise and quantum.
struct SensorSpec {
  double noise_std_m = 0.0;
  double quantum_m = 0.0;
};
// The smallest allowances a sensor with this noise and quantum needs, derived in docs/SAFETY.md:
// noise_m = 5 sqrt(2) sigma + q (the difference of two readings: two noises, two roundings), and
// stuck_change_m = 2 q + 3 sigma (a healthy reading changes once the level has moved one quantum;
// twice that covers a plant gain 30 % below the model's).
struct LevelAllowances {
  double noise_m = 0.0;
  double stuck_change_m = 0.0;
};
LevelAllowances required_allowances(const SensorSpec& s) noexcept;
// The larger of the site's declared sensor and `actual` (a simulation's sensors; nullptr: none).
SensorSpec declared_sensor(const control::Pool& pool, const SensorSpec* actual) noexcept;

// What the controller's internal model says about a pool at this tick (deviation coordinates; only
// differences are used): its level, driven by the applied openings, with the site's dead times.
struct LevelExpectation {
  double model_m = 0.0;
  bool known = false;  // false: no model (the stuck check cannot judge and never fires)
};

struct GateSupervision {
  double stall_s = 20.0;  // commanded away but not moving this long: stall
  double stall_tol_m = 0.005;
  double uncommanded_m = 0.01;      // moved this far away from its target: uncommanded motion
  double overspeed_factor = 1.5;    // measured speed above factor x max rate ...
  double overspeed_window_s = 4.0;  // ... over at least this long (tolerates stamp jitter)
  FaultAction action = FaultAction::kHoldStop;
  double preset_opening_m = 0.0;  // absolute, for kPreset
};

struct SupervisorConfig {
  std::array<LevelSupervision, control::kMaxPools> levels{};
  std::array<GateSupervision, control::kMaxGates> gates{};
  int max_consecutive_overruns = 3;
  // A level fault judged on time since the last good tick (stale, rejected for bad_after_s)
  // latches only when it has also been seen on this many ticks in a row, so that a loop held up
  // for longer than those times does not latch every sensor on its first tick back.
  int min_ticks_to_latch = 3;
};

// Raises every pool's allowances to at least what its sensor needs (never lowers one).
void fit_to_sensors(SupervisorConfig* cfg, const control::PlantModel& site,
                    const SensorSpec* actual) noexcept;

struct LevelState {
  hal::Quality quality = hal::Quality::kGood;
  double value_m = 0.0;       // last usable value (absolute)
  double age_s = 0.0;         // since the last usable value
  std::uint16_t active = 0;   // conditions present on this tick (a fault's cause, latched or not)
  std::uint16_t latched = 0;  // latched faults
  bool acked = false;
  // This tick's sample passed every check (latch aside): a latched fault's cause is gone and a
  // re-arm would clear it.
  bool cause_gone = false;
};

struct GateState {
  std::uint16_t latched = 0;
  bool local = false;
  bool acked = false;
};

class Supervisor {
 public:
  void init(const control::PlantModel& site, const SupervisorConfig& cfg) noexcept;
  // Takes the start-up frame as the reference (nothing is judged yet).
  void start(const hal::InputFrame& in, std::int64_t now_ns) noexcept;

  // RT-safe. Judge one level sample; returns true when the value may be used this tick.
  // ex: the internal model's level for this pool at this tick (the stuck check judges against it).
  bool check_level(int p, const hal::LevelSample& s, std::int64_t now_ns,
                   const LevelExpectation& ex) noexcept;
  // RT-safe. Judge one gate against what it was told (absolute target, enabled).
  void check_gate(int g, const hal::GateSample& s, double target_m, bool enabled,
                  std::int64_t now_ns) noexcept;

  // Operator actions. RT-safe.
  void ack() noexcept;
  // Clears latched faults whose condition is gone; returns the pools whose fault cleared (bits).
  std::uint32_t rearm(const hal::InputFrame& in, std::int64_t now_ns) noexcept;

  [[nodiscard]] const LevelState& level(int p) const noexcept { return lv_[idx(p)]; }
  [[nodiscard]] const GateState& gate(int g) const noexcept { return gs_[idx(g)]; }
  [[nodiscard]] bool pool_bad(int p) const noexcept { return lv_[idx(p)].quality == hal::Quality::kBad; }
  [[nodiscard]] bool gate_faulted(int g) const noexcept { return gs_[idx(g)].latched != 0; }
  [[nodiscard]] const SupervisorConfig& config() const noexcept { return cfg_; }
  // Start-up: faults that were latched when the state was saved stay latched (an operator re-arms).
  // The faults restored are not reported again as newly latched (they were, before the restart).
  void restore_latched(int p_or_minus1, int g_or_minus1, std::uint16_t bits, bool acked = false) noexcept {
    if (p_or_minus1 >= 0) {
      lv_[idx(p_or_minus1)].latched |= bits;
      lv_[idx(p_or_minus1)].acked = acked && bits != 0;
      lt_[idx(p_or_minus1)].reported |= bits;
    }
    if (g_or_minus1 >= 0) {
      gs_[idx(g_or_minus1)].latched |= bits;
      gs_[idx(g_or_minus1)].acked = acked && bits != 0;
      gt_[idx(g_or_minus1)].reported |= bits;
    }
  }
  // Newly latched bits since the last call (for the event log).
  std::uint16_t take_new_level_faults(int p) noexcept;
  std::uint16_t take_new_gate_faults(int g) noexcept;

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  // Residual history for the stuck check's trend: one sample per kTrendSampleS.
  static constexpr int kTrendSamples = 64;
  static constexpr double kTrendSampleS = 10.0;
  struct LevelTrack {
    std::uint32_t counter = 0;
    std::int64_t fresh_ns = 0, good_ns = 0, stuck_since_ns = 0;
    double stuck_ref_m = 0.0;      // the reading that has not changed since stuck_since_ns
    double model_ref_m = 0.0;      // the model's level then
    double trend_ref_m_s = 0.0;    // the residual's trend then
    bool stuck_confirmed = false;  // the stuck condition fired; only a changed reading clears it
    bool last_sample_ok = false;   // the last new sample passed every check
    std::uint16_t reject_bits = 0, reported = 0;
    int stale_ticks = 0, bad_ticks = 0;                // ticks in a row without a new / a usable sample
    std::array<double, kTrendSamples> res_m{};         // residual (reading - model) ring ...
    std::array<std::int64_t, kTrendSamples> res_ns{};  // ... and when
    int res_head = 0, res_n = 0;
    void clear_trend() noexcept { res_head = res_n = 0; }
    void push_residual(double r, std::int64_t at_ns) noexcept;
    [[nodiscard]] double trend_m_s(double r_now, std::int64_t now_ns, double window_s) const noexcept;
  };
  struct GateTrack {
    double last_pos_m = 0.0, last_target_m = 0.0, min_err_m = 0.0, stall_ref_m = 0.0;
    std::int64_t last_ns = 0, stall_since_ns = 0, bad_since_ns = -1;
    double speed_ref_m = 0.0;       // where the current speed window started ...
    std::int64_t speed_ref_ns = 0;  // ... and when (device stamp, else loop time)
    void restart_speed_window(double pos_m, std::int64_t at_ns) noexcept {
      speed_ref_m = pos_m;
      speed_ref_ns = at_ns;
    }
    bool was_enabled = false;
    std::uint16_t reported = 0;
  };
  const control::PlantModel* site_ = nullptr;
  SupervisorConfig cfg_{};
  std::array<LevelState, control::kMaxPools> lv_{};
  std::array<LevelTrack, control::kMaxPools> lt_{};
  std::array<GateState, control::kMaxGates> gs_{};
  std::array<GateTrack, control::kMaxGates> gt_{};
};

}  // namespace acequia::loop
