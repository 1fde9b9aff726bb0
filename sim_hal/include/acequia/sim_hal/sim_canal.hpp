#pragma once
// The simulated canal: a complete HAL (ArduPilot SITL style) bound to a separate physics model, a
// Plant (plant.hpp: the linear Eq. 10 plant or the Saint-Venant plant). The HAL itself runs at a fine
// step (0.1 s by default): gates are motors with a rate-limited travel; sensors add noise and
// quantisation; unmeasured offtakes and device faults are scheduled events, injected by the
// simulated devices themselves (a stuck or NaN sensor, a stalled gate), so the controller above
// needs no test hooks. All of that behaves the same whatever the plant.
//
// The plant steps at its own step, a whole multiple m of the fine step (m = 1 for the linear plant,
// dt / fine step for the Saint-Venant plant). Over each plant step SimCanal collects the openings
// held over the fine steps (their mean) and the openings reached at the end (plant.hpp says which
// plant uses which) and the offtake inputs in force on the last fine step. Between plant steps the
// levels are the linear continuation of the last plant step (L_n + (t - t_n) (L_n - L_n-1) / dt):
// exact at every plant step, where the sensor reads fall when the sensor period is a multiple of the
// plant step, and within O(dt^2 d2L/dt2) in between, where a hold would be O(dt dL/dt) off.
//
// If the plant refuses a step (a pool running dry, near-critical flow, Newton failing), the canal
// stops: advance() does nothing more, fatal_error() returns the plant's message (pool, node, time),
// read_inputs() returns Status::kError with every level at its last good value and quality bad --
// never NaN, never good.
//
// advance() is called by whoever owns time: the scenario runner in virtual time, a real-time
// thread in the firmware or the rig.
#include <array>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/hal/hal.hpp"
#include "acequia/sim_hal/plant.hpp"

namespace acequia::sim_hal {

enum class EventKind : std::uint8_t {
  kOfftake,      // pool: unmeasured offtake input = value
  kSensorStuck,  // pool: the sensor keeps reporting its present value (counter still runs)
  kSensorNan,    // pool: the sensor reports NaN
  kSensorSpike,  // pool: one reading off by value [m]
  kSensorStale,  // pool: the sensor stops updating (value and counter frozen)
  kSensorOk,     // pool: sensor fault cleared
  kGateStall,    // gate: the motor stops moving
  kGateOk,       // gate: stall, drift and actuator fault cleared
  kGateDrift,    // gate: moves by itself at value [m/s] (a slipping brake: uncommanded motion)
  kGateFault,    // gate: the actuator reports a fault and stops; value 0: a fault-reset clears it,
                 // value 1: the cause persists (a reset does not clear it)
  kGateLocal,    // gate: switched to local/manual at the actuator (ignores commands)
  kGateRemote,   // gate: back to remote
  kHalHang,      // the next read blocks for value [s] of wall time (a hung driver; tests the watchdog)
};
// Whether an event kind addresses a gate (else a pool).
bool is_gate_event(EventKind k) noexcept;
const char* event_kind_name(EventKind k) noexcept;
bool parse_event_kind(const std::string& s, EventKind* k) noexcept;

struct PlantEvent {
  double t_s = 0.0;
  EventKind kind = EventKind::kOfftake;
  int index = 0;  // 0-based pool or gate
  double value = 0.0;
};

struct SimSettings {
  double fine_step_s = 0.1;
  double noise_std_m = 0.0;
  double quantum_m = 0.0;
  std::uint64_t seed = 1;
};

inline constexpr int kMaxEvents = 256;

class SimCanal final : public hal::Hal, public hal::Stepped {
 public:
  // Start-up over the linear plant: `plant` is the true Eq. 10 model (it may differ from the site
  // model the controller uses).
  bool configure(const control::PlantModel& plant, const SimSettings& s,
                 const std::vector<PlantEvent>& events, std::string* err);
  // Start-up over any plant. `site` gives the gates (travel limits and rate) and the pool and gate
  // counts the plant must match; the gates start at the plant's initial openings. The plant's step
  // must be a whole multiple of s.fine_step_s.
  bool configure(const control::PlantModel& site, std::unique_ptr<Plant> plant, const SimSettings& s,
                 const std::vector<PlantEvent>& events, std::string* err);

  // RT-safe. One fine step: due events, gate motors, and every m-th step the plant.
  void advance() noexcept override;
  // RT-safe. An event now, beside the scheduled ones (its t_s is ignored): what a long test injects
  // as it goes, with no bound on how many over a run. An index the canal does not have is ignored.
  void inject(const PlantEvent& e) noexcept {
    if (e.index >= 0 && e.index < (is_gate_event(e.kind) ? site_.n_gates : site_.n_pools)) apply(e);
  }
  [[nodiscard]] double time_s() const noexcept { return static_cast<double>(k_) * h_; }
  [[nodiscard]] std::int64_t time_ns() const noexcept override { return k_ * h_ns_; }
  [[nodiscard]] double step_s() const noexcept override { return h_; }
  [[nodiscard]] double true_level_m(int p) const noexcept;  // absolute, noise-free
  [[nodiscard]] double gate_position_m(int g) const noexcept { return pos_[idx(g)]; }
  [[nodiscard]] double gate_target_m(int g) const noexcept { return target_[idx(g)]; }
  // The drive's own fault (latched until a fault-reset edge clears it, unless it persists) and the
  // fault-reset bit of the last command written.
  [[nodiscard]] bool gate_faulted(int g) const noexcept { return afault_[idx(g)]; }
  [[nodiscard]] bool last_fault_reset(int g) const noexcept { return reset_seen_[idx(g)]; }
  [[nodiscard]] double offtake(int p) const noexcept { return q_[idx(p)]; }
  [[nodiscard]] const Plant& plant() const noexcept { return *plant_; }
  [[nodiscard]] int plant_substeps() const noexcept { return m_; }  // fine steps per plant step

  // hal::Hal
  [[nodiscard]] const char* fatal_error() const noexcept override {
    return failed_ ? plant_->error() : nullptr;
  }
  [[nodiscard]] int n_pools() const noexcept override { return site_.n_pools; }
  [[nodiscard]] int n_gates() const noexcept override { return site_.n_gates; }
  [[nodiscard]] hal::Status read_inputs(hal::InputFrame& in) noexcept override;
  [[nodiscard]] hal::Status write_outputs(const hal::OutputFrame& out) noexcept override;
  void enter_safe_state() noexcept override;
  [[nodiscard]] hal::Health health() const noexcept override { return health_; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  enum class SensorFault : std::uint8_t { kNone, kStuck, kNan, kStale };
  void apply(const PlantEvent& e) noexcept;

  control::PlantModel site_;
  std::unique_ptr<Plant> plant_;
  int m_ = 1, sub_ = 0;  // fine steps per plant step; fine steps taken in the current plant step
  bool failed_ = false;
  std::array<double, hal::kMaxGates> held_sum_{}, held_mean_{};
  std::array<double, hal::kMaxPools> level_prev_{};  // plant levels one plant step back
  SimSettings s_;
  double h_ = 0.1;
  std::int64_t h_ns_ = 100'000'000;
  std::int64_t k_ = 0;
  std::array<double, hal::kMaxGates> pos_{}, target_{};
  std::array<bool, hal::kMaxGates> enabled_{}, stalled_{}, afault_{}, afault_persists_{}, local_{},
      reset_seen_{};
  std::array<double, hal::kMaxGates> drift_{};
  std::array<double, hal::kMaxPools> q_{};
  std::array<SensorFault, hal::kMaxPools> sfault_{};
  std::array<double, hal::kMaxPools> frozen_{}, spike_{};
  std::array<std::uint32_t, hal::kMaxPools> counter_{};
  std::array<std::int64_t, hal::kMaxPools> stamp_{};
  std::array<PlantEvent, kMaxEvents> events_{};
  int n_events_ = 0, next_event_ = 0;
  double hang_s_ = 0.0;
  std::mt19937_64 rng_;
  std::normal_distribution<double> noise_{0.0, 1.0};
  hal::Health health_{};
};

}  // namespace acequia::sim_hal
