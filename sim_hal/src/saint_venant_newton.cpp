// Saint-Venant chain of pools: one time step. step() checks the inputs, runs Newton on the whole
// chain (the banded solve, the depth safeguard and the backtracking line search), checks the
// solution and accepts it. The derivation (the equations, the Newton iteration and the banded
// system) is the comment block at the top of saint_venant.cpp. Real-time code: noexcept, no
// allocation, no I/O.
#include <algorithm>
#include <cmath>
#include <cstdio>

#include "acequia/sim_hal/saint_venant.hpp"
#include "saint_venant_detail.hpp"

namespace acequia::sim_hal {

using detail::finite;
using detail::kBandWidth;

bool SaintVenant::fail_at(int node, const char* what, double t) noexcept {
  const int p = pool_of(node);
  const int j = node - first_[us(p)];
  std::snprintf(msg_.data(), msg_.size(), "t=%.3f s: pool %d node %d of %d (x=%.2f m): %s", t, p + 1, j,
                last_[us(p)] - first_[us(p)], x_[us(node)], what);
  failed_ = true;
  return false;
}

// Gaussian elimination with partial pivoting on the band (see the comment at the top of
// saint_venant.cpp); the solution replaces rhs_. False on a zero pivot.
bool SaintVenant::solve_band(int n) noexcept {
  double* a = band_.data();
  double* b = rhs_.data();
  const auto at = [a](int r, int c) -> double& {
    return a[static_cast<std::size_t>(r * kBandWidth + c - r + 2)];
  };
  for (int r = 0; r < n; ++r) {
    const int rmax = std::min(r + 2, n - 1);
    const int cmax = std::min(r + 4, n - 1);
    int piv = r;
    double best = std::fabs(at(r, r));
    for (int i = r + 1; i <= rmax; ++i)
      if (std::fabs(at(i, r)) > best) {
        best = std::fabs(at(i, r));
        piv = i;
      }
    if (!(best > 0.0)) return false;
    if (piv != r) {
      for (int c = r; c <= cmax; ++c) std::swap(at(r, c), at(piv, c));
      std::swap(b[r], b[piv]);
    }
    const double inv = 1.0 / at(r, r);
    for (int i = r + 1; i <= rmax; ++i) {
      const double f = at(i, r) * inv;
      if (f == 0.0) continue;
      at(i, r) = 0.0;
      for (int c = r + 1; c <= cmax; ++c) at(i, c) -= f * at(r, c);
      b[i] -= f * b[r];
    }
  }
  for (int r = n - 1; r >= 0; --r) {
    double s = b[r];
    const int cmax = std::min(r + 4, n - 1);
    for (int c = r + 1; c <= cmax; ++c) s -= at(r, c) * b[c];
    b[r] = s / at(r, r);
  }
  return true;
}

bool SaintVenant::step(const double* gate_opening_m, const double* offtake_input) noexcept {
  return step(dt_default_s_, gate_opening_m, offtake_input);
}

bool SaintVenant::step(double dt, const double* open, const double* off) noexcept {
  if (!ready_) {
    std::snprintf(msg_.data(), msg_.size(), "step before configure/init");
    failed_ = true;
    return false;
  }
  if (failed_) return false;
  const double t1 = t_s_ + dt;
  if (!check_step_inputs(dt, open, off, t1)) return false;
  const double zres = reservoir_level_m(t1);
  std::copy(z_.begin(), z_.end(), zn_.begin());
  std::copy(q_.begin(), q_.end(), qn_.begin());
  int it = 0;
  if (!newton(dt, open, off, zres, t1, &it)) return false;
  last_iter_ = it;
  total_iter_ += it;
  // Refuse garbage before accepting: depth and Froude number at every node.
  if (!check_iterate(t1)) return false;
  accept(dt, open, off, zres, t1);
  refresh_old_terms();
  return true;
}

// The step's inputs: a positive time step, finite openings and offtake inputs.
bool SaintVenant::check_step_inputs(double dt, const double* open, const double* off, double t1) noexcept {
  char what[192];
  if (!(dt > 0.0) || !finite(dt)) {
    std::snprintf(what, sizeof what, "time step %g s is not > 0", dt);
    return fail_at(0, what, t1);
  }
  for (int g = 0; g < n_pools_; ++g)
    if (!finite(open[g])) {
      std::snprintf(what, sizeof what, "gate %d opening is not finite", g + 1);
      return fail_at(g == 0 ? 0 : last_[us(g - 1)], what, t1);
    }
  if (off != nullptr)
    for (int p = 0; p < n_pools_; ++p)
      if (!finite(off[p])) {
        std::snprintf(what, sizeof what, "offtake input is not finite");
        return fail_at(last_[us(p)], what, t1);
      }
  return true;
}

// Newton on the step's equations from the iterate (zn_, qn_), which step() starts at the accepted
// state; on success the iterate is the solution and *iterations the iterations it took.
bool SaintVenant::newton(double dt, const double* open, const double* off, double zres, double t1,
                         int* iterations) noexcept {
  char what[192];
  const SolverSpec& s = h_.solver;
  const int n = n_nodes_;
  double norm = assemble(dt, open, off, zres);
  bool converged = false;
  int it = 0;
  double worst_target_h = 1e300;
  int worst_node = 0;
  double last_dz = 0.0, last_dq = 0.0;
  int last_node = 0;
  for (it = 1; it <= s.max_iterations; ++it) {
    if (!finite(norm)) {
      std::snprintf(what, sizeof what, "non-finite residual in Newton iteration %d", it);
      return fail_at(0, what, t1);
    }
    if (!solve_band(2 * n)) {
      std::snprintf(what, sizeof what, "singular Newton matrix in iteration %d", it);
      return fail_at(0, what, t1);
    }
    std::copy(rhs_.begin(), rhs_.end(), dlt_.begin());
    // The full Newton step: its size says how far the iterate still is from the solution.
    double maxdz = 0.0, maxdq = 0.0, alpha = 1.0;
    int node_dz = 0;
    for (int i = 0; i < n; ++i) {
      const double dz = dlt_[us(2 * i)], dq = dlt_[us(2 * i + 1)];
      if (std::fabs(dz) > maxdz) {
        maxdz = std::fabs(dz);
        node_dz = i;
      }
      maxdq = std::max(maxdq, std::fabs(dq));
      // Scale back so that no depth more than halves in one iteration.
      const double hcur = zn_[us(i)] - zb_[us(i)];
      if (hcur + dz < worst_target_h) {
        worst_target_h = hcur + dz;
        worst_node = i;
      }
      if (dz < -0.5 * hcur) alpha = std::min(alpha, 0.5 * hcur / -dz);
    }
    last_dz = maxdz;
    last_dq = maxdq;
    last_node = node_dz;
    std::copy(zn_.begin(), zn_.end(), zs_.begin());
    std::copy(qn_.begin(), qn_.end(), qs_.begin());
    if (alpha == 1.0 && maxdz <= s.newton_tol_m && maxdq <= s.newton_tol_m3_s) {
      for (int i = 0; i < n; ++i) {
        zn_[us(i)] += dlt_[us(2 * i)];
        qn_[us(i)] += dlt_[us(2 * i + 1)];
      }
      converged = true;
      break;
    }
    // Backtracking on the squared residual: where a structure law switches branch (a gate whose
    // head passes through zero, free to submerged) the full step can overshoot into a 2-cycle.
    norm = line_search(dt, open, off, zres, alpha, norm);
    for (int i = 0; i < n; ++i)
      if (!finite(zn_[us(i)]) || !finite(qn_[us(i)])) {
        std::snprintf(what, sizeof what, "non-finite level or flow in Newton iteration %d", it);
        return fail_at(i, what, t1);
      }
  }
  if (!converged) {
    const int nodeh = worst_node;
    if (worst_target_h < s.min_depth_m) {
      std::snprintf(what, sizeof what, "depth would fall to %.4g m (min_depth_m = %g): the pool runs dry",
                    worst_target_h, s.min_depth_m);
      return fail_at(nodeh, what, t1);
    }
    std::snprintf(what, sizeof what,
                  "Newton did not converge in %d iterations (last |dZ| = %.3g m, |dQ| = %.3g m3/s; "
                  "newton_tol_m = %g)",
                  s.max_iterations, last_dz, last_dq, s.newton_tol_m);
    return fail_at(last_node, what, t1);
  }
  *iterations = it;
  return true;
}

// The line search of a Newton iteration: the iterate (zs_, qs_) + alpha * dlt_, alpha halved until
// the squared residual falls below (1 - 1e-4 alpha) * norm (at most ten times). Leaves the system
// assembled at the last trial and returns its squared residual.
double SaintVenant::line_search(double dt, const double* open, const double* off, double zres, double alpha,
                                double norm) noexcept {
  const int n = n_nodes_;
  double trial = 0.0;
  for (int ls = 0;; ++ls) {
    for (int i = 0; i < n; ++i) {
      zn_[us(i)] = zs_[us(i)] + alpha * dlt_[us(2 * i)];
      qn_[us(i)] = qs_[us(i)] + alpha * dlt_[us(2 * i + 1)];
    }
    trial = assemble(dt, open, off, zres);
    if ((finite(trial) && trial <= (1.0 - 1e-4 * alpha) * norm) || ls == 10) break;
    alpha *= 0.5;
  }
  return trial;
}

// Every node of the converged iterate: a depth of at least min_depth_m, a Froude number of at most
// max_froude.
bool SaintVenant::check_iterate(double t1) noexcept {
  char what[192];
  const SolverSpec& s = h_.solver;
  for (int i = 0; i < n_nodes_; ++i) {
    const double hd = zn_[us(i)] - zb_[us(i)];
    if (!(hd >= s.min_depth_m)) {
      std::snprintf(what, sizeof what, "depth %.4g m below min_depth_m = %g", hd, s.min_depth_m);
      return fail_at(i, what, t1);
    }
    const Sect sc = section(pool_of(i), hd);
    const double fr = std::fabs(qn_[us(i)]) / sc.a / std::sqrt(g_ * sc.a / sc.b);
    if (!(fr <= s.max_froude)) {
      std::snprintf(what, sizeof what,
                    "Froude number %.3f above max_froude = %g (the scheme is for subcritical flow)", fr,
                    s.max_froude);
      return fail_at(i, what, t1);
    }
  }
  return true;
}

// Accept: volumes with the scheme's own time weights, then the new state.
void SaintVenant::accept(double dt, const double* open, const double* off, double zres, double t1) noexcept {
  const int last = n_nodes_ - 1;
  bal_.inflow_m3 += dt * (theta_ * qn_[0] + (1.0 - theta_) * q_[0]);
  bal_.spill_m3 += dt * (theta_ * qn_[us(last)] + (1.0 - theta_) * q_[us(last)]);
  for (int p = 0; p < n_pools_; ++p) {
    double d = 0.0;
    const double qoff = -lateral(p, zn_[us(last_[us(p)])], off, &d) * dx_[us(p)];
    bal_.offtake_m3 += dt * (theta_ * qoff + (1.0 - theta_) * qoff_n_[us(p)]);
    qoff_n_[us(p)] = qoff;
    off_old_[us(p)] = off != nullptr ? off[p] : 0.0;
  }
  std::swap(z_, zn_);
  std::swap(q_, qn_);
  t_s_ = t1;
  for (int g = 0; g < n_pools_; ++g) {
    open_old_[us(g)] = open[g];
    const double zu = g == 0 ? zres : z_[us(last_[us(g - 1)])];
    const double zd = z_[us(first_[us(g)])];
    const GateRegime r = gate_law(h_.gates[us(g)], open[g], zu, zd, sill(g), g_, eps_).regime;
    if (r == GateRegime::kReversed && regime_[us(g)] != GateRegime::kReversed) {
      ++reversed_events_[us(g)];
      ++notices_;
      std::snprintf(notice_.data(), notice_.size(), "t=%.1f s gate %d: heads reversed, flow held at 0", t_s_,
                    g + 1);
    }
    regime_[us(g)] = r;
  }
}

}  // namespace acequia::sim_hal
