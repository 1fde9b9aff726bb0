#pragma once
// Private to acequia_identify: what its sources share (identify.cpp the flow and the record's checks,
// identify_pool.cpp one pool's structure choice, identify_fit.cpp the least-squares fits,
// identify_report.cpp the report text, identify_io.cpp the trace and site files). Not installed, not
// for the tools or the tests: their interface is acequia/offline/identify.hpp.
#include <fmt/format.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <limits>
#include <string>
#include <vector>

#include "acequia/control/index.hpp"
#include "acequia/control/model.hpp"
#include "acequia/offline/identify.hpp"

namespace acequia::control::identify_detail {

using Vec = Eigen::VectorXd;
using Mat = Eigen::MatrixXd;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

using acequia::us;
inline Eigen::Index ix(long i) {
  return static_cast<Eigen::Index>(i);
}

// "G12": the paper's name of gate g's element on pool p (1-based).
inline std::string element_name(int pool, int gate) {
  return pool < 9 && gate < 9 ? fmt::format("G{}{}", pool + 1, gate + 1)
                              : fmt::format("G{},{}", pool + 1, gate + 1);
}

// "G11'" for the second element of a gate on a pool (its second time scale).
template <class Seq, class GateOf>
std::string element_label(int pool, const Seq& els, std::size_t i, GateOf gate_of) {
  int before = 0;
  for (std::size_t j = 0; j < i; ++j) before += gate_of(els[j]) == gate_of(els[i]) ? 1 : 0;
  return element_name(pool, gate_of(els[i])) + (before > 0 ? "'" : "");
}

inline std::string join(const std::vector<std::string>& v, const std::string& sep) {
  std::string s;
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? sep : "") + v[i];
  return s;
}

// ---- one pool's fit (identify_fit.cpp) ----

struct Spec {
  int gate = 0;
  bool first_order = false;  // a > 0 searched; else a = 0
  bool has_b0 = true;
  double a = 0.0;
  double tau_s = 1.0;
};

struct FitResult {
  std::vector<Spec> specs;
  double offset = 0.0;
  std::vector<double> b0, b1;
  double rss = kInf;
  long n = 0;
  int n_params = 0;
  // Standard errors in the order of the specs.
  std::vector<double> se_b0, se_b1, se_a, se_tau;
  double se_offset = 0.0;
  Vec residual;
  std::vector<Vec> response;  // per element
  [[nodiscard]] double rms() const { return std::sqrt(rss / static_cast<double>(n)); }
  [[nodiscard]] double bic() const {
    const double nn = static_cast<double>(n);
    return nn * std::log(std::max(rss, 1e-300) / nn) + n_params * std::log(nn);
  }
};

// The fit of one pool's level to its elements' responses: linear least squares in (offset, b0, b1) for
// fixed poles and delays, searches over these, a Levenberg-Marquardt polish and the standard errors.
// Each member's comment is at its definition in identify_fit.cpp.
class PoolFitter {
 public:
  PoolFitter(const Vec& y, std::vector<Vec> du, double period_s, double a_lo, double a_hi,
             std::vector<double> tau_hi, double frac);

  long evaluations() const { return evals_; }

  // Residual sum of squares for fixed poles and delays (beta: offset, per element b0, b1).
  double rss(const std::vector<Spec>& s, Vec* beta = nullptr);
  // Coarse search of every element's delay (and pole) for a fresh start.
  void global_init(std::vector<Spec>& s);
  // Joint grid over pole and delay of element e, then local descents from its best points.
  void grid_pole_delay(std::vector<Spec>& s, int e, bool nested_start = true);
  // Delay of element e over [lo, hi]; true if the cost went down.
  bool search_tau(std::vector<Spec>& s, int e, double lo, double hi, double step);
  // Pole of element e.
  void search_a(std::vector<Spec>& s, int e);
  // Pole and delay searches element by element until the cost settles (only >= 0: that element alone).
  void coordinate_descent(std::vector<Spec>& s, int only = -1);
  // Full fit from the specs' present poles and delays (global: from grids first).
  FitResult fit(std::vector<Spec> s, bool global);

 private:
  // Parameters of the polish and of the covariance: per element [b0], b1, [a], [tau] (tau only without
  // a feed-through: with one it is a whole-sample search); then the offset.
  struct Layout {
    std::vector<int> b0, b1, a, tau;
    int offset = 0;
    int n = 0;
  };
  double snap(double tau) const;
  void set_columns(int e, const Spec& sp);
  Layout layout(const std::vector<Spec>& s) const;
  Vec response(int e, double b0, double b1, double a, double tau) const;
  void jacobian(const std::vector<Spec>& s, const Layout& L, const Vec& th, Vec* r, Mat* J) const;
  double cost_at(const std::vector<Spec>& s, const Layout& L, const Vec& th) const;
  Vec theta_of(const std::vector<Spec>& s, const Layout& L, const Vec& beta) const;
  void polish(std::vector<Spec>& s);
  FitResult finish(const std::vector<Spec>& s);

  long n_ = 0;
  double T_ = 1.0;
  double frac_ = 0.5;  // fraction of its delay cell at which a feed-through element's delay is reported
  int m_ = 0;
  std::vector<Vec> du_;
  double a_lo_, a_hi_, tau_lo_;
  std::vector<double> tau_hi_;
  Mat X_;  // offset, then per element phi0, phi1; the level deviation last
  Mat G_;  // X_' X_
  std::vector<bool> dirty_;
  std::vector<Spec> in_x_;
  std::vector<bool> valid_;
  long evals_ = 0;
};

// ---- one pool's identification (identify_pool.cpp) ----

// What the fits of every pool share: the record's window (samples k0 .. k0 + n - 1, ending at t1_s),
// the gates' opening deviations as the simulation holds them, and the search ranges.
struct FitContext {
  const StepRecord& rec;
  const IdentifyOptions& opt;
  long k0 = 0, n = 0;
  double period_s = 0.0, t1_s = 0.0;
  double a_lo = 0.0, a_hi = 0.0;          // pole range
  const std::vector<Vec>& du;             // [gate]
  const std::vector<double>& move;        // [gate] largest |opening deviation|
  const std::vector<double>& first_move;  // [gate] when it first moved
};

// Pool p's elements for the gates that act on it (a gate listed twice: a second time scale); writes
// them into model_pool and appends to problems what refuses the identification.
PoolFit fit_pool(const FitContext& c, int p, const std::vector<int>& pool_gates, Pool& model_pool,
                 std::vector<std::string>& problems);

}  // namespace acequia::control::identify_detail
