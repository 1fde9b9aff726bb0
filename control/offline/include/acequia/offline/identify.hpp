#pragma once
// Offline model identification from step tests (acequia-identify; never linked into the loop, allocates
// freely). For every pool p and every gate g acting on it, fits an element of the site schema
//   G_pg(s) = (b0 s + b1) / (s + a) e^{-tau s}
// (a = 0: integrator-delay-zero; a > 0: self-regulating first order with a zero) to a record of the
// pool's level and the gate openings, by least squares on the exact ZOH simulation of discretize.hpp at
// the record's sample period (the same simulation ChainSim and the controller's model run):
//   y_p(k) = sum_e [b0_e phi0_e(k) + b1_e phi1_e(k)] + c_p + noise,
// phi0 = response of s/(s+a) e^{-tau s}, phi1 = response of 1/(s+a) e^{-tau s} to the recorded opening
// deviations. For fixed (a, tau) of every element the fit is linear in (b0, b1, c) and solved exactly
// (variable projection); the delays and poles are searched (grids, then golden sections per coordinate,
// then a Levenberg-Marquardt polish of all parameters, whose Jacobian gives the standard errors).
// Sampled with a ZOH, an element with a feed-through (b0 != 0) fixes only the whole-sample part of its
// delay: the fraction trades exactly against b0 (see search_tau in identify_fit.cpp), so such delays are
// searched by whole samples and reported at a fixed fraction of their cell; without b0 the delay is a
// continuous parameter.
#include <iosfwd>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "acequia/control/discretize.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

// The record cannot be identified from (not excited, too short, NaN, bad time axis, ...).
class IdentifyError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};
// The trace file cannot be read or does not match the site (columns, controller name, format).
class TraceError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// A step-test record: levels and gate openings, absolute values, one row per sensor sample.
struct StepRecord {
  std::string source;      // file name, for messages and provenance
  std::string controller;  // the trace's controller column for these rows
  std::vector<double> t_s;
  std::vector<std::vector<double>> level_m;    // [pool][k]
  std::vector<std::vector<double>> opening_m;  // [gate][k]
  std::vector<std::string> level_names;        // column names, for messages ("h2_m")
  std::vector<std::string> opening_names;      // ("u3_pos_m")
  std::vector<long> line;                      // file line of sample k (header = line 1); empty: k + 2
};

// acequia-sim's trace format: header "controller,t_s," then per pool p = 1..n
// "h{p}_m,w{p}_m,u{p}_cmd_m,u{p}_pos_m,d{p}_est_m_s,mode{p}". h{p}_m is pool p's measured level and
// u{g}_pos_m gate g's measured opening. Only those columns (and t_s) are read; every pool and gate of the
// site must have its column and no column may name a pool or gate the site lacks. `controller` selects the
// rows (empty: the first row's controller). Throws TraceError.
StepRecord read_trace_csv(const std::string& path, const PlantModel& site, const std::string& controller);
StepRecord parse_trace_csv(std::istream& in, const std::string& source, const PlantModel& site,
                           const std::string& controller);

enum class StructureChoice { kAuto, kIntegrator, kFirstOrder };

// What the ZOH simulation holds over the period [t_k, t_k+1) of the recorded openings. A gate moves
// continuously (a motor ramps between samples), so the held value that matches its opening over the
// period is the mean, (u_k + u_k+1)/2 for a ramp: holding the sample u_k instead lags every move by half a
// period, which the fit turns into a delay half a sample short and a front whose whole-sample position
// is then a coin toss between neighbouring cells. kSample is for gates that jump at sample instants.
enum class InputHold { kIntervalMean, kSample };

struct IdentifyOptions {
  // Window in the record's time [s]; the system must be at rest at its start (deviations are taken
  // from the window's first sample).
  double window_t0_s = -std::numeric_limits<double>::infinity();
  double window_t1_s = std::numeric_limits<double>::infinity();
  // 0-based gates acting on each pool; empty: the site's elements' gates. A gate listed twice gets a
  // second element (first order, no b0), fitted after the first pass with all the others: a second
  // time scale of the pool's answer; refused unless it is clearly better (min_rms_gain, min_bic_gain).
  std::vector<std::vector<int>> pool_gates;
  StructureChoice structure = StructureChoice::kAuto;
  InputHold input_hold = InputHold::kIntervalMean;
  double max_delay_s = 300.0;          // delay search range (0, max]
  double min_record_s = 600.0;         // shortest window accepted
  int min_samples = 100;               // and fewest samples
  double min_gate_move_m = 0.002;      // a gate must move at least this much in the window
  double gate_noise_ratio = 10.0;      // ... and this many times its own sample noise
  double settle_time_constants = 3.0;  // after its gate first moves, the window must cover
                                       // tau + this many time constants of each element
  double min_response_snr = 5.0;       // an element's peak response / residual RMS
  double min_rms_gain = 0.01;          // first order must lower the pool's residual RMS by 1 % ...
  double min_bic_gain = 10.0;          // ... and its BIC by 10 (strong evidence) to replace an integrator
  bool prune_b0 = true;                // drop b0 when the fit's BIC does not get worse without it
  // With a feed-through (b0 != 0) the ZOH samples fix only the whole-sample part d of a delay (a
  // fraction of a sample trades exactly against b0); such delays are reported as (d + this) periods.
  // 0.5, the middle of the cell, halves the worst case: tau within T/2, b0 within |b1 - a b0| T/2.
  double feedthrough_delay_fraction = 0.5;
};

struct ElementFit {
  Element element;  // identified; gate 0-based
  bool has_b0 = true;
  // Standard errors (0: fixed; se_tau_s NaN: a feed-through element's delay, known to its cell; se_b0
  // then includes the spread |b1 - a b0| T / sqrt(12) that the unknown fraction leaves in b0).
  double se_b0 = 0.0, se_b1 = 0.0, se_a = 0.0, se_tau_s = 0.0;
  double gate_move_m = 0.0;        // largest |opening deviation| of its gate in the window
  double gate_first_move_s = 0.0;  // when its gate first moved
  double response_peak_m = 0.0;    // largest |contribution| to the level
  // Residual RMS of the pool with this element as integrator and as first order (NaN: not fitted).
  double rms_integrator_m = std::numeric_limits<double>::quiet_NaN();
  double rms_first_order_m = std::numeric_limits<double>::quiet_NaN();
  std::string structure;  // "integrator-delay-zero", "integrator-delay", "first order with zero", ...
  std::string reason;     // why this structure
};

struct PoolFit {
  int pool = 0;  // 0-based
  std::vector<ElementFit> elements;
  double offset_m = 0.0, se_offset_m = 0.0;  // level at rest minus the window's first sample
  double rms_m = 0.0;
  double r2 = 0.0;
  long evaluations = 0;  // least-squares solves spent
};

struct Identification {
  std::string source, controller;
  double period_s = 0.0;
  double t0_s = 0.0, t1_s = 0.0;  // window used
  long n_samples = 0;
  std::vector<PoolFit> pools;
  PlantModel model;  // the site with the identified elements (gates, levels, offtakes as the site's)
  IdentifyOptions options;
  double seconds = 0.0;  // wall time of the fit
};

// Throws IdentifyError naming what is wrong.
Identification identify(const PlantModel& site, const StepRecord& rec, const IdentifyOptions& opt);

// How well a model reproduces a record (the small-signal test of issue 9, on a record the model was
// not fitted to): per pool, the level the model's elements simulate from the recorded openings (exact
// ZOH at the record's period, openings held as opt.input_hold says) against the measured level. Both
// are deviations from rest: the measured one from its mean before the first gate move (a single sample
// if a gate moves at once), the simulated one from the model at rest. opt's window applies; its other
// fields do not. Throws IdentifyError on a bad time axis, NaN in the window, a record with no gate move
// or a record that does not match the model.
struct PoolCheck {
  int pool = 0;                 // 0-based
  double r2 = 0.0;              // 1 - SSE / SST (SST about the deviation's mean)
  double rms_m = 0.0;           // residual RMS
  double max_abs_m = 0.0;       // largest |residual|
  double response_rms_m = 0.0;  // RMS of the measured deviation about its mean (the scale of R^2)
};
struct ModelCheck {
  std::string source;
  double period_s = 0.0;
  double t0_s = 0.0, t1_s = 0.0;  // window used
  long n_samples = 0;
  long rest_samples = 0;  // samples before the first gate move (the measured rest level)
  std::vector<PoolCheck> pools;
};
ModelCheck check_model(const PlantModel& model, const StepRecord& rec, const IdentifyOptions& opt);
std::string format_check(const ModelCheck& c, const PlantModel& model);

// The ZOH simulation of discretize.hpp over a sampled input u(0..n-1), at rest before u(0) (u = 0 there):
// y(k) as ChainSim::level() reports it after k steps.
std::vector<double> simulate_element(const ZohElement& z, const std::vector<double>& u);

// "0.5 (s + 0.007)/s e^-24s" (integrator) or "0.45 (2.5 s + 1)/(375 s + 1) e^-25s" (first order).
std::string transfer_function_text(const Element& e);
// The report: window, criterion, per pool the fit quality and per element parameters +- standard errors,
// structure and reason, transfer function.
std::string format_report(const Identification& id, const PlantModel& site);
// A complete site file (the schema of deploy/sites/*/site.toml) for the identified model; `header` is
// written as comment lines at the top.
std::string site_toml(const PlantModel& m, const std::string& description, const std::string& header);

}  // namespace acequia::control
