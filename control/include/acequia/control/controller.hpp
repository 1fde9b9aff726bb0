#pragma once
// Runtime control laws over static gains: GPC (dynamic-matrix form), GPC + GPI observers, PI.
// Pure maths: no I/O, no clock, no logging; after init() nothing allocates and nothing throws.
//
// Call order per sensor tick (period gains.sensor_period_s):   on_sensor(y)
// and, every ts_s / sensor_period_s ticks, right after it:       on_control(w, law, u)
// All values are deviations from the operating point: levels y [m], setpoints w [m], openings u [m].
//
// The internal model runs at the sensor rate on the applied (limited) openings, reached at the motors'
// rated speed (as the gates travel), so clipping never
// winds anything up; the residual r = y - y_model is what the observers and the GPC's disturbance
// prediction see.
#include <array>
#include <cmath>
#include <cstdint>
#include <string>

#include "acequia/control/capacity.hpp"
#include "acequia/control/chain_sim.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

enum class Law : std::uint8_t { kGpcGpi = 0, kGpc = 1, kPi = 2, kHold = 3 };
const char* law_name(Law l) noexcept;
bool parse_law(const std::string& s, Law* law) noexcept;  // "gpc-gpi", "gpc", "pi", "hold"
// What is wrong with a pool's plain-GPC disturbance model (Gains::disturbance_tau_s and
// disturbance_filter_tau_s), nullptr if nothing: both >= 0 and finite, a filter only with a disturbance
// time constant, and below it. *filter_key: the message is about the filter's key (else the other's).
const char* disturbance_model_error(double tau_s, double filter_tau_s, bool* filter_key) noexcept;

// What one gate does at a control tick.
struct GateDirective {
  enum class Kind : std::uint8_t {
    kLaw,      // the control law `law` moves it (within the limits)
    kTowards,  // move towards value_m at the rate limit (manual opening, fail-safe preset)
    kFollow,   // not ours to move (stopped, in local): the internal model takes value_m as applied
  };
  Kind kind = Kind::kLaw;
  Law law = Law::kGpcGpi;
  double value_m = 0.0;  // deviation from the operating opening
};

struct GateLimitsDev {  // gate limits in deviation coordinates
  double min_m = 0.0;
  double max_m = 0.0;
  double max_move_m = 0.0;  // per control period (rate limit x Ts)
};

// How the GPC's moves meet the gate limits.
enum class LimitMode : std::uint8_t {
  // The unconstrained move, clipped to the rate limit and then to the travel (the old law; kept as
  // the baseline it is measured against).
  kClip = 0,
  // Constraint-aware (the default): gates that this law does not drive (held, in local, in manual,
  // faulted, on another law) and gates that would leave their travel are taken out of the problem
  // with their known first move, and the others' moves come from the gain set precomputed for that
  // pattern of held gates (Gains::k_pattern). At most n_gates + 1 evaluations of n_gates x n_rows
  // products per control tick; no iteration count depends on the data beyond that bound.
  kPatterns = 1,
  // An external solver of the same constrained problem (MoveSolver): offline baselines only.
  kSolver = 2,
};
const char* limit_mode_name(LimitMode m) noexcept;
bool parse_limit_mode(const std::string& s, LimitMode* m) noexcept;  // "clip", "patterns", "qp"

// The GPC problem of one control tick for an external solver (the online QP baseline): minimise
// |G du - err|^2_delta + |du|^2_lambda over every gate's moves within the rate and travel limits,
// with the fixed gates' first move given and their later moves zero.
struct MoveProblem {
  const double* err = nullptr;     // n_rows: w - f - dist
  const double* u_prev = nullptr;  // n_gates: applied openings (deviation)
  const GateLimitsDev* lim = nullptr;
  const bool* fixed = nullptr;       // n_gates: not driven by this law ...
  const double* fixed_du = nullptr;  // ... and its known first move
  int n_gates = 0;
  int n_rows = 0;
};
class MoveSolver {
 public:
  virtual ~MoveSolver() = default;
  // du[g]: the first move of every gate (the fixed gates' are ignored). Not RT (may allocate).
  virtual void solve(const MoveProblem& p, double* du) = 0;
};

class Controller {
 public:
  // Start-up: checks the gains against the model and builds the internal model. May allocate.
  bool init(const PlantModel& model, const Gains& gains, std::string* err);

  // RT-safe. Bumpless (re)initialisation from measured levels and gate openings: the internal model
  // is put at rest at the measured openings and the residual starts at the measured offset; a
  // reference trajectory starts from the measured level.
  void reset(const double* y, const double* u_applied) noexcept;

  // RT-safe. Restart one pool's residual and observer from a measurement (a re-armed sensor).
  void reset_pool(int p, double y) noexcept;

  // RT-safe. The gate did not take the command (monitor-only operation, a refused write): the
  // internal model gets the opening it really has for the period just commanded.
  void override_applied(int g, double u) noexcept {
    if (!std::isfinite(u)) return;
    u_applied_[idx(g)] = u;
    u_motor_[idx(g)] = u;  // it did not travel either
    u_hist_[idx(g)][0] = u;
  }

  // Start-up: warm the period-averaged rate estimate of pool p (persisted state).
  void restore_rate(int p, double rate) noexcept {
    if (std::isfinite(rate)) psi_f_[idx(p)] = rate;
  }

  // RT-safe. Advance the internal model over the sensor period that just ended (openings held), so
  // that model_level() is the model's level now. Once per tick; on_sensor() calls it if nobody did.
  void advance_model() noexcept;

  // RT-safe. One sensor tick. valid[p] == false: that pool's observer holds (a bad value never
  // enters it) and the residual keeps its last good value.
  void on_sensor(const double* y, const bool* valid) noexcept;

  // RT-safe. One control tick (right after on_sensor at the same instant). Writes the limited
  // commands to u and returns them as the applied input of the internal model.
  void on_control(const double* w, Law law, double* u) noexcept;
  // RT-safe. The same with one directive per gate: the laws may differ per gate, and gates held,
  // in manual or in local feed their real opening to the internal model (every transfer bumpless).
  void on_control(const double* w, const GateDirective* dir, double* u) noexcept;

  // How moves meet the limits (RT-safe; kSolver needs a solver, else it acts as kPatterns).
  void set_limit_mode(LimitMode m) noexcept { limit_mode_ = m; }
  void set_move_solver(MoveSolver* s) noexcept { solver_ = s; }
  [[nodiscard]] LimitMode limit_mode() const noexcept { return limit_mode_; }
  // Control ticks on which the constraint-aware law planned around a held gate (a gate it does not
  // drive, or one on its travel limit), and the most passes one tick took (at most n_gates + 1).
  [[nodiscard]] long constrained_ticks() const noexcept { return constrained_ticks_; }
  [[nodiscard]] int max_passes() const noexcept { return max_passes_; }

  // Read-outs for snapshots and tests.
  [[nodiscard]] double residual(int p) const noexcept { return r_[idx(p)]; }
  [[nodiscard]] double disturbance_rate(int p) const noexcept { return psi_f_[idx(p)]; }
  [[nodiscard]] double model_level(int p) const noexcept { return model_.level(p); }
  [[nodiscard]] double applied(int g) const noexcept { return u_applied_[idx(g)]; }
  // Where pool p's reference trajectory is now (the setpoint itself without one).
  [[nodiscard]] double reference(int p) const noexcept { return w_ref_[idx(p)]; }
  // Plain GPC's predicted change of pool p's residual over the next period (0 without its model).
  [[nodiscard]] double disturbance_change(int p) const noexcept { return dist_v_[idx(p)]; }
  [[nodiscard]] const GateLimitsDev& limits(int g) const noexcept { return lim_[idx(g)]; }
  [[nodiscard]] int sensor_ticks_per_control() const noexcept { return m_; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  // The moves of the gates `mine` drives under GPC (use_gpi: with the observers' disturbance
  // prediction), limited; fixed[g]: a gate this law does not drive, moving by du[g] (known).
  void gpc_moves(const double* w, bool use_gpi, const bool* mine, const bool* fixed, double* du) noexcept;
  void pi_moves(const double* w, double* du) noexcept;
  [[nodiscard]] double limited(int g, double d) const noexcept;  // rate, then travel
  void reset_disturbance(int p) noexcept;

  const Gains* g_ = nullptr;
  int n_pools_ = 0;
  int n_gates_ = 0;
  int m_ = 1;       // sensor ticks per control period
  ChainSim model_;  // internal model at the sensor rate
  std::array<GateLimitsDev, kMaxGates> lim_{};
  std::array<int, kMaxRows> row_off_{};        // a prediction row's offset in its pool's window
  std::array<double, kMaxGates> u_applied_{};  // the commanded (limited) opening: the GPC's input
  std::array<double, kMaxGates> u_motor_{};    // where the gate motor is on its way to it (the model's)
  std::array<double, kMaxGates> rate_m_s_{};   // the motors' rated speed
  // Ts-rate input history per gate, [g][0] = u(k-1).
  std::array<std::array<double, kMaxHistoryTs>, kMaxGates> u_hist_{};
  std::array<double, kMaxPools> y_last_{};
  std::array<double, kMaxPools> r_{};
  std::array<Eigen::Vector3d, kMaxPools> xo_{};  // observer state per pool
  std::array<double, kMaxPools> psi_acc_{};      // sum of the rate estimate over the period
  std::array<int, kMaxPools> psi_n_{};
  std::array<double, kMaxPools> psi_f_{};  // period-averaged, low-passed rate
  double lpf_alpha_ = 0.0;
  // Reference trajectory (Gains::reference_tau_s): per pool the filter's pole a and its value w_f, and
  // per prediction row a^j (0 for a pool without one: its target is the setpoint itself).
  std::array<double, kMaxPools> ref_a_{};
  std::array<double, kMaxPools> w_ref_{};
  std::array<double, kMaxRows> row_ref_{};
  // Plain GPC's disturbance model (Gains::disturbance_tau_s): per pool the poles p and t, the
  // residual's period sum and count, the last period mean and the predicted change v(k+1|k); per
  // prediction row (1 - p^j) / (1 - p) (0 for a pool without one: the residual is held).
  std::array<double, kMaxPools> dist_p_{};
  std::array<double, kMaxPools> dist_t_{};
  std::array<double, kMaxPools> r_acc_{};
  std::array<int, kMaxPools> r_n_{};
  std::array<double, kMaxPools> r_mean_{};
  std::array<double, kMaxPools> dist_v_{};
  std::array<double, kMaxRows> row_dist_{};
  std::array<double, kMaxPools> pi_e_prev_{};
  std::array<bool, kMaxPools> pi_active_{};
  LimitMode limit_mode_ = LimitMode::kPatterns;
  MoveSolver* solver_ = nullptr;
  long constrained_ticks_ = 0;
  int max_passes_ = 0;
  bool started_ = false;
  bool fresh_ = false;     // no sensor tick since reset(): the model must not advance yet
  bool advanced_ = false;  // the model has advanced for this tick (advance_model())
};

}  // namespace acequia::control
