#pragma once
// One control loop for every use: the firmware on the gate controller, the scenario runner in
// virtual time, the bench at a time scale. It sees only the HAL; whoever owns time calls tick()
// once per sensor period. Each tick: commands -> read -> validate/supervise -> estimate ->
// (every Ts) control -> limit -> write -> events -> snapshot.
// init() and start() may allocate and fail; tick(), submit() and the setters are RT-safe.
#include <array>
#include <cstdint>
#include <mutex>
#include <string>

#include "acequia/control/controller.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"
#include "acequia/hal/hal.hpp"
#include "acequia/loop/events.hpp"
#include "acequia/loop/spsc.hpp"
#include "acequia/loop/supervisor.hpp"

namespace acequia::loop {

enum class CommandError : std::uint8_t {
  kOk = 0,
  kBadIndex,
  kNotFinite,
  kOutOfRange,
  kRampTooFast,
  kQueueFull,
  kStillLatched,  // re-arm: a fault's cause is still there (CommandResult::detail says which)
};
const char* command_error_name(CommandError e) noexcept;

struct LoopConfig {
  control::Law auto_law = control::Law::kGpcGpi;  // what AUTO runs
  Mode initial_mode = Mode::kAuto;
  double default_ramp_m_s = 0.0;  // 0: setpoint steps
  // Commissioning: read and supervise everything, compute what would be commanded, command nothing
  // (write_outputs is never called).
  bool monitor_only = false;
  double max_ramp_m_s = 0.01;  // operators may not ask for faster ramps
  SupervisorConfig supervision{};
  // The sensors actually there when they are not (only) the site's declared ones: a simulated canal's
  // noise and quantum. The supervision allowances follow the larger of the two (fit_to_sensors, in
  // init(): the one place the policy is applied).
  bool has_actual_sensor = false;
  SensorSpec actual_sensor{};
  // How the GPC meets the gate limits (constraint patterns; clip and an external solver are the
  // baselines it is measured against, offline).
  control::LimitMode limits = control::LimitMode::kPatterns;
  control::MoveSolver* move_solver = nullptr;  // kSolver only; not owned
};

// What the convenience init(site, gains, hal, law) runs: AUTO on `law` (kPi: every gate in PI,
// kHold: every gate held), default supervision.
LoopConfig config_for_law(control::Law law);

// The acceptance rules for an operator command on this site: the loop applies a command only if
// these pass, and every front end (operator socket, SCADA) checks them before submitting, so a
// refusal is answered at once and a group of commands can be refused whole. One definition.
CommandError validate_command(const Command& c, const control::PlantModel& site,
                              const LoopConfig& cfg) noexcept;

struct PoolSnapshot {
  double level_m = 0.0;     // last usable level (absolute)
  double setpoint_m = 0.0;  // effective (ramped) setpoint, absolute
  double target_m = 0.0;    // where the ramp goes
  double ramp_m_s = 0.0;    // the ramp's rate (0: a step)
  double residual_m = 0.0;
  double disturbance_rate_m_s = 0.0;
  double age_s = 0.0;
  hal::Quality quality = hal::Quality::kGood;
  std::uint16_t faults = 0;  // latched
  std::uint16_t active = 0;  // conditions present on the last sample (a latched fault's cause, or not)
  bool cause_gone = false;   // the last sample passed every check: a re-arm clears the latched faults
  bool acked = false;
  bool valid = false;  // the last sample was usable (and no fault latched)
};

struct GateSnapshot {
  double command_m = 0.0;                    // absolute target written
  double position_m = 0.0;                   // measured
  double manual_m = 0.0;                     // operator opening for MANUAL
  double would_command_m = 0.0;              // monitor-only: what would have been commanded
  Mode mode = Mode::kAuto;                   // operator mode
  GateReason reason = GateReason::kControl;  // what actually drives it
  bool enabled = false;
  bool local = false;
  std::uint16_t faults = 0;
  bool acked = false;
};

// How one tick went, as the scheduler saw it (runtime::PeriodicScheduler).
struct TickTiming {
  double tick_s = 0.0;            // the tick's own duration
  double wake_latency_s = 0.0;    // how late it started after its deadline
  bool overran = false;           // it ended past the next deadline
  bool late_wakeup = false;       // ... mostly because it started late (the loop was not scheduled)
  bool late_tick = false;         // ... mostly because its work took longer than the period
  std::uint64_t skipped = 0;      // periods skipped after it
  std::uint32_t consecutive = 0;  // overruns in a row, this one included
  bool escalate = false;          // that many in a row that the loop must stop every gate
};

struct TimingStats {
  std::uint64_t overruns = 0, skipped_periods = 0;
  std::uint32_t consecutive_overruns = 0;
  double last_tick_s = 0.0, max_tick_s = 0.0;
  double last_wake_latency_s = 0.0, max_wake_latency_s = 0.0;  // wake-up after the deadline
  double max_phase_s[4] = {0, 0, 0, 0};                        // read, estimate+supervise, control, write
  std::array<std::uint64_t, 8> hist{};  // tick time: <10us, <100us, <1ms, <10ms, <100ms, <1s, <10s, more
};

// The outcome of one operator command, as the loop applied it. `detail` qualifies a refusal (for
// kStillLatched: bit p for a pool, bit 8 + g for a gate, still latched; bit 16 + g: gate g's drive
// answered its fault-reset pulse and still reports its fault; bit 24 + g: gate g's drive did not
// answer the pulse within the wait).
struct CommandResult {
  std::uint32_t id = 0;
  CommandError error = CommandError::kOk;
  std::uint32_t detail = 0;
};
inline constexpr std::size_t kRecentCommandResults = 32;
// Re-arm of a tripped drive: the fault-reset bit is held for kResetPulseTicks ticks (so that every
// backend's I/O cycle sends its rising edge), then the loop waits up to kResetAnswerTicks more ticks
// for a status the drive took after the pulse fell, and only then answers (well inside the operator
// socket's 10 s).
inline constexpr int kResetPulseTicks = 2;
inline constexpr int kResetAnswerTicks = 5;
inline constexpr int kMaxRearmsWaiting = 8;
// "pool 1; gate 2: the drive still reports its fault after the reset" (front ends; allocates).
std::string describe_still_latched(std::uint32_t detail, int n_pools, int n_gates);

struct Snapshot {
  std::int64_t stamp_ns = 0;
  std::uint64_t tick = 0;
  bool control_tick = false;
  Mode box_mode = Mode::kAuto;
  bool monitor_only = false;
  std::uint16_t box_faults = 0;
  control::Law auto_law = control::Law::kGpcGpi;
  std::uint64_t invalid_samples = 0, hal_errors = 0, events_dropped = 0, commands = 0;
  std::uint32_t last_command_id = 0;
  CommandError last_command_result = CommandError::kOk;
  // The last kRecentCommandResults commands applied, newest at recent_results[(recent_head - 1) % N]:
  // several front ends can each find their own command's outcome.
  std::array<CommandResult, kRecentCommandResults> recent_results{};
  std::uint32_t recent_head = 0;
  // Advances whenever something that must survive a restart changes: a command applied (setpoint,
  // mode, manual opening, ack, re-arm), a fault latched or cleared, a box fault. The state keeper
  // (runtime::StateKeeper) saves the snapshot and reports the generation it made durable; a front
  // end answers "ok" only once its command's generation is durable.
  std::uint64_t state_gen = 0;
  TimingStats timing{};
  std::array<PoolSnapshot, control::kMaxPools> pools{};
  std::array<GateSnapshot, control::kMaxGates> gates{};
  int n_pools = 0, n_gates = 0;
};

class ControlLoop {
 public:
  bool init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal,
            const LoopConfig& cfg, std::string* err);
  // Convenience for simulations: AUTO runs `law` (kPi: every gate in PI), default supervision.
  bool init(const control::PlantModel& site, const control::Gains& gains, hal::Hal& hal, control::Law law,
            std::string* err);
  // Reads the present levels and gate openings and initialises the controller from them: nothing
  // moves at start-up (the first commands are the measured openings).
  bool start(std::int64_t now_ns, std::string* err);
  bool start(std::string* err) { return start(0, err); }
  // RT-safe. One sensor period; now_ns is the monotonic time of this tick (0: use the HAL stamp).
  void tick(std::int64_t now_ns = 0) noexcept;
  // Operator commands from non-RT threads (socket, schedule), applied at the next tick. Producers
  // are serialised by a mutex the loop never touches; the loop pops lock-free.
  bool submit(const Command& c) noexcept {
    std::lock_guard<std::mutex> g(submit_mu_);
    return commands_.push(c);
  }
  // All of them or none (one SCADA write that names several items).
  bool submit_all(const Command* c, std::size_t n) noexcept {
    std::lock_guard<std::mutex> g(submit_mu_);
    if (commands_.free_slots() < n) return false;
    for (std::size_t k = 0; k < n; ++k) commands_.push(c[k]);
    return true;
  }
  // Optional monotonic clock for per-phase timing (the firmware sets it; simulations leave it off).
  void set_phase_clock(std::int64_t (*clock)() noexcept) noexcept { phase_clock_ = clock; }
  // Start-up: a persisted disturbance-rate estimate warms the observers (measurements still win
  // for the levels and openings).
  void restore_disturbance(const double* rate) noexcept {
    for (int p = 0; p < n_pools_; ++p) ctl_.restore_rate(p, rate[p]);
  }
  // RT-safe shortcuts used by simulations (applied immediately).
  void set_setpoint_m(int pool, double level_m, double ramp_m_s = 0.0) noexcept;
  void set_law(control::Law law) noexcept;
  // RT-safe: the scheduler reports how each tick went; an escalation latches the box fault.
  void note_timing(const TickTiming& t) noexcept;
  // Start-up: re-latch faults from a persisted state (they stay until an operator re-arms), with
  // their acknowledgement (bit p of level_acked, bit g of gate_acked).
  void restore_faults(const std::uint16_t* level, const std::uint16_t* gate, std::uint16_t box,
                      std::uint32_t level_acked = 0, std::uint32_t gate_acked = 0) noexcept {
    for (int p = 0; p < n_pools_; ++p) sup_.restore_latched(p, -1, level[p], ((level_acked >> p) & 1U) != 0);
    for (int g = 0; g < n_gates_; ++g) sup_.restore_latched(-1, g, gate[g], ((gate_acked >> g) & 1U) != 0);
    snap_.box_faults |= box;
    for (int p = 0; p < n_pools_; ++p) {
      snap_.pools[idx(p)].faults = sup_.level(p).latched;
      snap_.pools[idx(p)].acked = sup_.level(p).acked;
    }
    for (int g = 0; g < n_gates_; ++g) {
      snap_.gates[idx(g)].faults = sup_.gate(g).latched;
      snap_.gates[idx(g)].acked = sup_.gate(g).acked;
    }
  }
  // Start-up only (before the first tick, not concurrently with it): a command applied at once,
  // through the same rules as a submitted one (the persisted setpoints and modes).
  CommandError apply_now(const Command& c) noexcept {
    apply(c);
    return snap_.last_command_result;
  }
  // RT-safe: stop every motor where it stands (shutdown, fatal error).
  void safe_stop() noexcept;

  [[nodiscard]] const Snapshot& snapshot() const noexcept { return snap_; }
  [[nodiscard]] const control::Controller& controller() const noexcept { return ctl_; }
  [[nodiscard]] int ticks_per_control() const noexcept { return m_; }
  // The logger thread drains these.
  SpscRing<Event, 1024>& events() noexcept { return events_; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  void apply(const Command& c) noexcept;
  void record(std::uint32_t id, CommandError e, std::uint32_t detail) noexcept;
  void progress_rearm() noexcept;
  // The phases of tick(), in its order.
  void supervise_gates() noexcept;
  void supervise_levels() noexcept;
  void latch_new_gate_faults() noexcept;
  void decide_gate(int g) noexcept;
  void write_gates(bool control_tick) noexcept;
  void finish_rearm() noexcept;
  void emit(EventKind k, int index, std::uint32_t code, double a = 0.0, double b = 0.0) noexcept;

  const control::PlantModel* site_ = nullptr;
  const control::Gains* gains_ = nullptr;
  hal::Hal* hal_ = nullptr;
  LoopConfig cfg_{};
  control::Controller ctl_;
  Supervisor sup_;
  int m_ = 1;
  int n_pools_ = 0, n_gates_ = 0;
  double dt_s_ = 1.0;
  std::int64_t now_ns_ = 0;
  hal::InputFrame in_{};
  hal::OutputFrame out_{};
  std::array<double, control::kMaxPools> y_dev_{}, w_dev_{}, ramp_{};
  std::array<bool, control::kMaxPools> valid_{};
  std::array<double, control::kMaxGates> u_dev_{};
  std::array<control::GateDirective, control::kMaxGates> dir_{};
  SpscRing<Command, 64> commands_;
  std::mutex submit_mu_;
  std::int64_t (*phase_clock_)() noexcept = nullptr;
  SpscRing<Event, 1024> events_;
  Snapshot snap_{};
  // A re-arm waiting for the drives' answer to the fault-reset pulse.
  std::array<std::uint32_t, kMaxRearmsWaiting> rearm_ids_{};
  int n_rearms_ = 0;
  int rearm_ticks_ = 0;            // ticks since the pulse rose
  std::uint32_t reset_gates_ = 0;  // bit g: gate g gets the pulse
  std::int64_t pulse_end_ns_ = 0;  // the tick the pulse fell
  bool stopped_ = false;
};

// The outcome of command `id` if it is among the recent ones (RT-safe, any thread with a copy).
bool find_command_result(const Snapshot& s, std::uint32_t id, CommandResult* out) noexcept;

// What drives a gate, for logs, telemetry and traces ("gpc-gpi", "manual", "fault-hold", ...).
const char* gate_label(const GateSnapshot& g, control::Law auto_law) noexcept;

}  // namespace acequia::loop
