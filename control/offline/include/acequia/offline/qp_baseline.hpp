#pragma once
// The online constrained QP of the GPC problem, the baseline the constraint-aware law is measured
// against (docs/RESULTS.md, "Control under real conditions"). Offline only: it allocates, uses
// dynamic Eigen and iterates to a tolerance, so it is never linked into the firmware.
//
// Each control tick it solves, over every gate's moves du (per gate g, l = 0 .. Nu_g - 1),
//   min |G du - err|^2_Q + |du|^2_R
//   s.t. |du_{g,l}| <= rate_g Ts,  u_min_g <= u_g(k-1) + sum_{i<=l} du_{g,i} <= u_max_g,
//        du_{g,0} = d_g and du_{g,l>0} = 0 for a gate the law does not drive (fixed),
// with G, Q, R rebuilt from the site and the gains' horizons and weights: the same cost whose
// unconstrained minimiser the gains hold. ADMM (the OSQP iteration: one factorisation per active
// pattern of fixed gates, over-relaxation 1.6, warm start from the previous tick) to 1e-10, then the
// active set it found is polished by solving its KKT system exactly.
#include <Eigen/Dense>
#include <string>
#include <vector>

#include "acequia/control/controller.hpp"
#include "acequia/control/gains.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

class QpBaseline final : public MoveSolver {
 public:
  // Rebuilds the problem; false with *err when it does not match the gains (rows, first moves).
  bool init(const PlantModel& m, const Gains& g, std::string* err);
  void solve(const MoveProblem& p, double* du) override;

  struct Stats {
    long solves = 0;
    long iterations = 0;         // ADMM iterations, all solves
    int max_iterations = 0;      // of one solve
    long polished = 0;           // solves whose active set was polished exactly
    double max_violation = 0.0;  // largest constraint violation of an accepted solution [m]
  };
  [[nodiscard]] const Stats& stats() const noexcept { return stats_; }

 private:
  int n_gates_ = 0, n_rows_ = 0, n_ = 0;  // n_: all moves
  Eigen::MatrixXd G_, GtQ_, P_, A_;       // A = [I; T], T: cumulative sums per gate
  std::vector<int> gate_of_, lag_of_;
  Eigen::VectorXd x_, z_, y_;  // warm start
  unsigned factored_mask_ = ~0U;
  double rho_ = 1.0;
  Eigen::VectorXd rho_v_;
  Eigen::LLT<Eigen::MatrixXd> kkt_;
  Stats stats_{};
};

}  // namespace acequia::control
