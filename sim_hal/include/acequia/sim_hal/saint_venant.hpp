#pragma once
// The canal as physics: a 1-D Saint-Venant solver for a chain of pools (paper Eq. 1-2, 8).
//
//   reservoir --gate 1--> pool 1 --gate 2--> pool 2 --gate 3--> ... pool N --> spillway
//
// Each pool is a prismatic channel (rectangular or trapezoidal, Manning friction, any bed slope
// including zero) with its own bed elevation, so bed drops at the gates are allowed. The upstream
// reservoir holds a fixed or scheduled (piecewise-linear) water-surface elevation. Each pool may
// have an offtake at its downstream end: a head-dependent orifice (input = its opening, m) or a
// prescribed flow (input = m3/s).
//
// Conventions
// - Elevations (bed, water surface Z, reservoir level) are in one datum of the file's choosing.
// - level_m(p) is the DEPTH above the local bed at the downstream end of pool p (the sensor
//   position), so a site's level_op_m = 0.80 means 0.80 m of water at the sensor.
// - Pools, gates and nodes are 0-based in the API; messages say "pool 2" and "gate 2" 1-based, as
//   the site file's names do, and "node j" 0-based from the pool's upstream end.
// - Flows are positive downstream. A gate never passes negative flow (heads reversed: held at 0).
//
// Life cycle: configure() (allocates, once), then init_steady() or init_still(), then step()
// repeatedly. step() is noexcept, allocation-free, deterministic and does no I/O. A failed step
// leaves the last good state in place (never a NaN level) and the plant stays failed: every later
// step() returns false with the same message.
//
// The scheme (derivation in saint_venant.cpp): Preissmann four-point box, time weight theta,
// space weight 1/2, Newton iterations on the whole chain each step, and a banded (bandwidth 2+2)
// LU solve with partial pivoting on the unknowns ordered Z_0, Q_0, Z_1, Q_1, ... along the chain.
#include <array>
#include <cstdint>
#include <string>
#include <vector>
#include "acequia/control/index.hpp"

namespace acequia::sim_hal {

inline constexpr double kGravity_m_s2 = 9.81;

enum class OfftakeMode : std::uint8_t {
  kNone,     // no offtake: the input is ignored
  kOrifice,  // Q = cd * width * opening * sqrt(2 g (Z - z_outlet)), input = opening [m]
  kFlow,     // Q = input [m3/s], whatever the level (the run stops if the pool runs dry)
};

struct OfftakeSpec {
  OfftakeMode mode = OfftakeMode::kNone;
  double width_m = 0.0;          // orifice width
  double cd = 0.6;               // orifice discharge coefficient
  double outlet_height_m = 0.0;  // free-outfall level above the local bed (the head's datum)
};

// How a scenario's offtake event on a pool is applied by the simulated HAL's Saint-Venant plant
// (plant.hpp): as a prescribed outflow, or as the opening of the pool's offtake orifice that passes
// the same flow at the operating level (then the flow falls with the level, as a real one does).
enum class OfftakeEvent : std::uint8_t { kFlow, kOrifice };

struct PoolSpec {
  std::string name;
  double length_m = 0.0;
  double bottom_width_m = 0.0;
  double side_slope = 0.0;  // horizontal per vertical of each bank; 0 = rectangular
  double manning_n = 0.015;
  double bed_elevation_m = 0.0;  // bed at the upstream end of the pool
  double bed_slope = 0.0;        // positive when the bed falls downstream
  OfftakeSpec offtake{};         // at the downstream end (a lateral outflow on the last reach)
  OfftakeEvent offtake_event = OfftakeEvent::kFlow;  // the simulated HAL's mapping; the solver ignores it
};

// Gate g sits at the upstream end of pool g; its sill is the bed just upstream of it (pool g-1's
// bed at its downstream end; for gate 0, pool 0's bed at its upstream end).
struct GateSpec {
  std::string name;
  double width_m = 0.0;
  double cd = 0.6;   // discharge coefficient of the orifice law, free and submerged
  double cc = 0.61;  // jet contraction: free flow while the tailwater is below cc * opening
};

// Q = cd * width * sqrt(2 g) * (Z - crest)^1.5, zero below the crest (free overfall).
struct SpillwaySpec {
  double crest_height_m = 0.0;  // above the last pool's bed at its downstream end
  double width_m = 0.0;
  double cd = 0.42;
};

struct ReservoirSpec {
  double level_m = 0.0;  // water-surface elevation when no schedule is given
  // Optional schedule: level_m(t) piecewise linear through (t_s[i], level_m[i]), held outside.
  std::vector<double> schedule_t_s;
  std::vector<double> schedule_level_m;
};

struct SolverSpec {
  double theta = 0.6;             // Preissmann time weight, 0.5..1 (0.5: second order, no damping)
  double dx_m = 2.0;              // target node spacing; each pool gets round(L / dx) reaches (>= 2)
  double dt_s = 1.0;              // time step of step() without an explicit dt
  double newton_tol_m = 1e-9;     // converged when every level update is below this...
  double newton_tol_m3_s = 1e-9;  // ...and every flow update below this
  int max_iterations = 20;
  double min_depth_m = 0.01;    // a depth below this stops the run
  double max_froude = 0.9;      // a Froude number above this stops the run (subcritical scheme)
  double smooth_head_m = 1e-3;  // below this head the square root of the gate law is smoothed
};

// The operating point a hydraulics file was calibrated for (documentation and a start-up check:
// init_steady at these openings should give these levels).
struct OperatingPoint {
  std::vector<double> gate_opening_m;  // per gate (empty: not given)
  std::vector<double> level_m;         // per pool, depth at the sensor
};

struct Hydraulics {
  std::string name;
  double g_m_s2 = kGravity_m_s2;
  ReservoirSpec reservoir{};
  std::vector<PoolSpec> pools;
  std::vector<GateSpec> gates;  // as many as pools
  SpillwaySpec spillway{};      // ends the last pool
  SolverSpec solver{};
  OperatingPoint operating{};
};

// ---- The structure laws, exposed for unit tests and for the documentation's figures ----

// sqrt(x) for x >= eps; 0 for x <= 0; between, the cubic s (2.5 u^2 - 1.5 u^3), u = x/eps,
// s = sqrt(eps): equal value and slope at eps, zero value and slope at 0. So the law is C1 and
// Newton sees no infinite derivative where a head passes through zero.
double smooth_sqrt(double x, double eps, double* dfdx) noexcept;

enum class GateRegime : std::uint8_t { kClosed, kFree, kSubmerged, kReversed };
const char* gate_regime_name(GateRegime r) noexcept;

struct StructureFlow {
  double q_m3_s = 0.0;
  double dq_dzu = 0.0;  // d Q / d Z upstream
  double dq_dzd = 0.0;  // d Q / d Z downstream
  GateRegime regime = GateRegime::kClosed;
};

// Orifice law (paper Eq. 8) with free and submerged flow:
//   hu = Zu - sill, hd = Zd - sill, a' = min(opening, hu) (a gate lifted clear of the water
//   passes at most its upstream depth),
//   Q = cd * width * a' * sqrt(2 g (hu - max(hd, cc a'))),
// free while hd <= cc a' (the tailwater below the contracted jet), submerged above; both branches
// agree at hd = cc a', so Q is continuous. Zero when closed or when hu <= max(hd, cc a').
StructureFlow gate_law(const GateSpec& g, double opening_m, double z_up_m, double z_down_m, double sill_m,
                       double g_m_s2, double eps_m) noexcept;

// Weir law Q = cd b sqrt(2g) H^1.5, H = Z - crest (C1 at H = 0 as it stands).
StructureFlow weir_law(const SpillwaySpec& w, double z_m, double crest_elev_m, double g_m_s2) noexcept;

// ---- The solver ----

struct VolumeBalance {
  double inflow_m3 = 0.0;   // through gate 1 from the reservoir
  double spill_m3 = 0.0;    // over the spillway (the chain's only downstream outflow)
  double offtake_m3 = 0.0;  // all offtakes
};

class SaintVenant {
 public:
  static constexpr int kMaxChainPools = 8;
  static constexpr std::size_t kMessageSize = 256;

  // Validates and sizes everything (the only allocation). On false, *err says why.
  bool configure(const Hydraulics& h, std::string* err);

  // The steady state for these gate openings and offtake inputs (nullptr: all zero) with the
  // reservoir at its level at t = 0: the operating point a simulation starts from. Solves the
  // discrete steady equations exactly (the ones step() keeps), by marching up from the spillway
  // and adjusting its head until the reservoir level matches. Needs every gate open.
  bool init_steady(const double* gate_opening_m, const double* offtake_input, std::string* err);
  // Still water: no flow, each pool's surface level with depth_m[p] at its downstream end.
  bool init_still(const double* depth_m, std::string* err);

  // RT-safe. One time step with the inputs (openings, offtake inputs; nullptr: all zero) reached
  // at the end of the step. Returns false on failure; error() names the pool, node and time.
  bool step(const double* gate_opening_m, const double* offtake_input) noexcept;
  bool step(double dt_s, const double* gate_opening_m, const double* offtake_input) noexcept;

  [[nodiscard]] bool failed() const noexcept { return failed_; }
  [[nodiscard]] const char* error() const noexcept { return msg_.data(); }

  [[nodiscard]] int n_pools() const noexcept { return n_pools_; }
  [[nodiscard]] int n_gates() const noexcept { return n_pools_; }
  [[nodiscard]] double time_s() const noexcept { return t_s_; }
  [[nodiscard]] double dt_s() const noexcept { return dt_default_s_; }
  [[nodiscard]] int n_nodes_total() const noexcept { return n_nodes_; }
  [[nodiscard]] int last_iterations() const noexcept { return last_iter_; }
  [[nodiscard]] long total_iterations() const noexcept { return total_iter_; }

  // Depth at the downstream end of pool p (the sensor): the level a controller sees.
  [[nodiscard]] double level_m(int pool) const noexcept;
  [[nodiscard]] int n_nodes(int pool) const noexcept;
  [[nodiscard]] double node_x_m(int pool, int node) const noexcept;  // from the pool's upstream end
  [[nodiscard]] double node_depth_m(int pool, int node) const noexcept;
  [[nodiscard]] double node_surface_m(int pool, int node) const noexcept;  // Z, elevation
  [[nodiscard]] double node_flow_m3_s(int pool, int node) const noexcept;
  [[nodiscard]] double node_bed_m(int pool, int node) const noexcept;
  [[nodiscard]] double froude(int pool, int node) const noexcept;

  [[nodiscard]] double gate_flow_m3_s(int gate) const noexcept;
  [[nodiscard]] GateRegime gate_regime(int gate) const noexcept { return regime_[us(gate)]; }
  // Times gate g entered the reversed-heads state; notice() holds the latest such event as text
  // ("t=812.0 s gate 2: heads reversed, flow held at 0"); notices() counts every event so a caller
  // can log when the count moves.
  [[nodiscard]] long reversed_events(int gate) const noexcept { return reversed_events_[us(gate)]; }
  [[nodiscard]] long notices() const noexcept { return notices_; }
  [[nodiscard]] const char* notice() const noexcept { return notice_.data(); }
  [[nodiscard]] double offtake_flow_m3_s(int pool) const noexcept { return qoff_n_[us(pool)]; }
  [[nodiscard]] double spill_flow_m3_s() const noexcept;
  [[nodiscard]] double reservoir_level_m(double t_s) const noexcept;

  // Stored volume: the trapezoidal sum of the nodal wetted areas over each reach (the volume the
  // discrete continuity equation conserves exactly).
  [[nodiscard]] double volume_m3() const noexcept;
  [[nodiscard]] const VolumeBalance& balance() const noexcept { return bal_; }

 private:
  struct Sect {          // section properties at depth h
    double a, b, p, dp;  // area, top width, wetted perimeter, dP/dh
  };
  struct LinkEval {  // reach residuals and their partials w.r.t. (Z_i, Q_i, Z_i+1, Q_i+1)
    double c, m;
    std::array<double, 4> dc, dm;
    double a1, b1, a2, b2;  // nodal areas and top widths at the evaluated levels
  };
  Sect section(int pool, double h) const noexcept;
  double lateral(int pool, double z_end, const double* off_in, double* dql_dz) const noexcept;
  LinkEval reach(int link, double z1, double q1, double z2, double q2, double ql,
                 double dql_dz2) const noexcept;
  double sill(int gate) const noexcept;
  double crest_elev() const noexcept;
  void refresh_old_terms() noexcept;
  bool fail_at(int node, const char* what, double t_s) noexcept;
  static constexpr int kMarchOk = 0, kMarchChoked = 1, kMarchDry = 2;
  int march_up(double head_m, const double* open, const double* off, double* z_res_needed) noexcept;
  bool solve_band(int n) noexcept;
  double assemble(double dt, const double* open, const double* off, double zres) noexcept;
  // step()'s parts, in order (saint_venant_newton.cpp); a false return follows a fail_at().
  bool check_step_inputs(double dt, const double* open, const double* off, double t_s) noexcept;
  bool newton(double dt, const double* open, const double* off, double zres, double t_s,
              int* iterations) noexcept;
  double line_search(double dt, const double* open, const double* off, double zres, double alpha,
                     double norm) noexcept;
  bool check_iterate(double t_s) noexcept;
  void accept(double dt, const double* open, const double* off, double zres, double t_s) noexcept;
  int pool_of(int node) const noexcept { return pool_[us(node)]; }

  // Configuration.
  Hydraulics h_;
  int n_pools_ = 0, n_nodes_ = 0;
  double g_ = kGravity_m_s2, theta_ = 0.6, dt_default_s_ = 1.0, eps_ = 1e-3;
  std::array<int, kMaxChainPools> first_{}, last_{};  // node range of each pool
  std::array<double, kMaxChainPools> dx_{};           // reach length of each pool
  std::vector<int> pool_;                             // pool of each node
  std::vector<double> zb_, x_;                        // bed elevation, position in its pool
  std::vector<int> link_gate_;  // for link i (nodes i, i+1): gate index, or -1 for a reach

  // State at time n (accepted) and the Newton iterate for n+1.
  double t_s_ = 0.0;
  std::vector<double> z_, q_, zn_, qn_;
  std::vector<double> sc_old_, sm_old_;  // reach spatial residuals at time n (the 1 - theta part)
  std::vector<double> aold_;             // nodal areas at time n
  std::array<double, kMaxChainPools> open_old_{}, off_old_{}, qoff_n_{};
  std::array<GateRegime, kMaxChainPools> regime_{};
  std::array<long, kMaxChainPools> reversed_events_{};
  VolumeBalance bal_{};

  // Newton workspace: band matrix rows (window of columns r-2 .. r+4) and right-hand side.
  std::vector<double> band_, rhs_, dlt_;
  std::vector<double> zs_, qs_;  // the iterate a line search starts from

  bool ready_ = false, failed_ = false;
  int last_iter_ = 0;
  long total_iter_ = 0, notices_ = 0;
  std::array<char, kMessageSize> msg_{}, notice_{};
};

}  // namespace acequia::sim_hal
