// Saint-Venant chain of pools: Preissmann scheme, Newton, banded LU. See saint_venant.hpp.
//
// ---- Equations (paper Eq. 1-2, Z the water-surface elevation, h = Z - z_b the depth) ----
//   dA/dt + dQ/dx = q_l                                                   (continuity)
//   dQ/dt + d(Q^2/A)/dx + g A dZ/dx + g A S_f = k q_l V,  S_f = n^2 Q|Q| / (A^2 R^(4/3))   (momentum)
// with R = A/P; so g A S_f = g n^2 Q|Q| P^(4/3) / A^(7/3) =: Phi(h, Q). k = 1 for an outflow (the water
// leaves with the stream's velocity, so it neither speeds up nor slows down what stays), 0 for an
// inflow. Writing the pressure term as g A dZ/dx (not g A dh/dx - g A S0) keeps a lake at rest
// exactly at rest on any bed: dZ/dx = 0 makes it vanish identically.
//
// ---- Preissmann four-point box (Cunge, Holly & Verwey 1980, ch. 3) ----
// On the reach between nodes j and j+1 (length dx) and the step n -> n+1 (length dt), with space
// weight 1/2 and time weight theta:
//   df/dt ~ [(f_j^{n+1} - f_j^n) + (f_{j+1}^{n+1} - f_{j+1}^n)] / (2 dt)
//   every spatial term S ~ theta S(u^{n+1}) + (1 - theta) S(u^n)
// where S(u) is the steady operator of the reach evaluated on one time level:
//   S_c(u) = (Q_{j+1} - Q_j)/dx - q_l
//   S_m(u) = (Q_{j+1}^2/A_{j+1} - Q_j^2/A_j)/dx + g Abar (Z_{j+1} - Z_j)/dx + (Phi_j + Phi_{j+1})/2
//            - k q_l Vbar,      Abar = (A_j + A_{j+1})/2,  Vbar = (V_j + V_{j+1})/2.
// The time derivative of continuity acts on the nodal areas A(h) (not on B dZ), so summing
// dx * continuity over the reaches of a pool telescopes the flows: the discrete volume
// sum dx (A_j + A_{j+1})/2 changes by exactly dt [theta (Q_in - Q_out - Q_off)^{n+1} + (1 - theta) (...)^n].
// Mass is conserved to the Newton tolerance, and the balance below accumulates with the same weights.
// A steady state of the time stepping satisfies S(u) = 0 exactly whatever theta and dt: the box
// (trapezoidal) discretisation of dQ/dx = q_l and of the gradually-varied-flow equation
//   d(Q^2/A)/dx + g A dZ/dx + g A S_f = 0  <=>  dh/dx = (S0 - S_f) / (1 - Fr^2),  Fr^2 = Q^2 B / (g A^3).
//
// ---- Internal and end conditions (algebraic, enforced at n+1) ----
//   upstream:           Q_0 = G_1(Z_res(t), Z_0, a_1)                     (gate 1 from the reservoir)
//   gate k between pools (last node i of pool k-1, first node i+1 of pool k):
//                       Q_i = Q_{i+1}                                    (no storage in the gate)
//                       Q_i = G_k(Z_i, Z_{i+1}, a_k)                     (orifice law, gate_law())
//   downstream:         Q_last = W(Z_last)                               (spillway, weir_law())
// Offtakes are the lateral outflow q_l = -Q_off / dx of each pool's last reach (Q_off from the orifice
// law on the end node's level, or prescribed). Unknowns: 2 per node; equations: 2 per reach or gate
// link, plus the two ends: a square system.
//
// ---- Newton and the banded system ----
// Unknowns ordered along the chain as x = (Z_0, Q_0, Z_1, Q_1, ...), rows as (upstream, link 0 eq 1,
// link 0 eq 2, link 1 eq 1, ..., downstream). Row r touches columns r-2 .. r+2 only (a link's two
// rows touch its two nodes), so J is banded with kl = ku = 2. Gaussian elimination with partial
// pivoting among the kl rows below keeps U within r .. r+4; each row is stored as a window of
// columns r-2 .. r+4 (7 doubles), no dense matrix. This is the double sweep of Preissmann made
// robust to the zero pivots that closed gates and zero flows produce. Each Newton iteration solves
// J dx = -R; an update that would more than halve a depth is scaled back (the depth stays positive,
// and a pool that is really running dry is reported as such), then halved while it does not reduce
// the squared residual (backtracking: a gate head passing through zero otherwise makes Newton
// cycle between the zero-flow and the flowing branch). Converged when the full Newton step has
// every |dZ| and |dQ| below their tolerances. Continuity rows are scaled by dx and momentum rows by
// dx/g, so that both are volumes or flows of comparable size.
//
// ---- Where the code is ----
// saint_venant.cpp: configure(), the steady state (init_steady, init_still) and the accessors;
// saint_venant_assembly.cpp: the section geometry, the reach equations and the residuals and Jacobian
// of a step; saint_venant_newton.cpp: step(), the Newton loop and the banded solve;
// structure_laws.cpp: the gate and weir laws and the smoothed square root.
#include "acequia/sim_hal/saint_venant.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

#include "saint_venant_detail.hpp"

namespace acequia::sim_hal {

using detail::finite;
using detail::kBandWidth;

// ---------------------------------------------------------------------------------------------

bool SaintVenant::configure(const Hydraulics& h, std::string* err) {
  ready_ = false;
  const auto bad = [&](const std::string& m) {
    *err = m;
    return false;
  };
  const int np = static_cast<int>(h.pools.size());
  if (np < 1 || np > kMaxChainPools)
    return bad(fmt::format("hydraulics: 1..{} pools, got {}", kMaxChainPools, np));
  if (h.gates.size() != h.pools.size())
    return bad(fmt::format("hydraulics: {} gates for {} pools (gate k feeds pool k)", h.gates.size(), np));
  const SolverSpec& s = h.solver;
  if (!(s.theta >= 0.5 && s.theta <= 1.0))
    return bad(fmt::format("solver.theta must be in [0.5, 1], got {}", s.theta));
  if (!(s.dx_m > 0.0)) return bad(fmt::format("solver.dx_m must be > 0, got {}", s.dx_m));
  if (!(s.dt_s > 0.0)) return bad(fmt::format("solver.dt_s must be > 0, got {}", s.dt_s));
  if (!(s.newton_tol_m > 0.0) || !(s.newton_tol_m3_s > 0.0))
    return bad("solver: Newton tolerances must be > 0");
  if (s.max_iterations < 1)
    return bad(fmt::format("solver.max_iterations must be >= 1, got {}", s.max_iterations));
  if (!(s.min_depth_m > 0.0))
    return bad(fmt::format("solver.min_depth_m must be > 0, got {}", s.min_depth_m));
  if (!(s.max_froude > 0.0 && s.max_froude < 1.0))
    return bad(fmt::format("solver.max_froude must be in (0, 1), got {}", s.max_froude));
  if (!(s.smooth_head_m >= 0.0)) return bad("solver.smooth_head_m must be >= 0");
  if (!(h.g_m_s2 > 0.0)) return bad("hydraulics: g must be > 0");
  for (int p = 0; p < np; ++p) {
    const PoolSpec& ps = h.pools[us(p)];
    if (!(ps.length_m > 0.0)) return bad(fmt::format("pool {}: length_m must be > 0", p + 1));
    if (!(ps.bottom_width_m > 0.0)) return bad(fmt::format("pool {}: bottom_width_m must be > 0", p + 1));
    if (!(ps.side_slope >= 0.0)) return bad(fmt::format("pool {}: side_slope must be >= 0", p + 1));
    if (!(ps.manning_n > 0.0)) return bad(fmt::format("pool {}: manning_n must be > 0", p + 1));
    if (ps.offtake.mode == OfftakeMode::kOrifice && !(ps.offtake.width_m > 0.0 && ps.offtake.cd > 0.0))
      return bad(fmt::format("pool {}: an orifice offtake needs width_m > 0 and cd > 0", p + 1));
    const GateSpec& gs = h.gates[us(p)];
    if (!(gs.width_m > 0.0 && gs.cd > 0.0 && gs.cc > 0.0 && gs.cc <= 1.0))
      return bad(fmt::format("gate {}: needs width_m > 0, cd > 0, 0 < cc <= 1", p + 1));
  }
  if (!(h.spillway.width_m > 0.0 && h.spillway.cd > 0.0)) return bad("spillway: width_m and cd must be > 0");
  const ReservoirSpec& rs = h.reservoir;
  if (rs.schedule_t_s.size() != rs.schedule_level_m.size())
    return bad("reservoir: schedule_t_s and schedule_level_m differ in length");
  for (std::size_t i = 1; i < rs.schedule_t_s.size(); ++i)
    if (!(rs.schedule_t_s[i] > rs.schedule_t_s[i - 1])) return bad("reservoir: schedule_t_s must increase");

  h_ = h;
  n_pools_ = np;
  g_ = h.g_m_s2;
  theta_ = s.theta;
  dt_default_s_ = s.dt_s;
  eps_ = s.smooth_head_m;
  int n = 0;
  for (int p = 0; p < np; ++p) {
    const PoolSpec& ps = h.pools[us(p)];
    const int reaches = std::max(2, static_cast<int>(std::lround(ps.length_m / s.dx_m)));
    first_[us(p)] = n;
    last_[us(p)] = n + reaches;
    dx_[us(p)] = ps.length_m / reaches;
    n += reaches + 1;
  }
  n_nodes_ = n;
  const std::size_t un = us(n);
  pool_.assign(un, 0);
  zb_.assign(un, 0.0);
  x_.assign(un, 0.0);
  link_gate_.assign(un, -1);
  for (int p = 0; p < np; ++p) {
    const PoolSpec& ps = h.pools[us(p)];
    for (int j = first_[us(p)]; j <= last_[us(p)]; ++j) {
      pool_[us(j)] = p;
      x_[us(j)] = dx_[us(p)] * (j - first_[us(p)]);
      zb_[us(j)] = ps.bed_elevation_m - ps.bed_slope * x_[us(j)];
    }
    if (p + 1 < np) link_gate_[us(last_[us(p)])] = p + 1;  // the link after the pool's last node
  }
  z_.assign(un, 0.0);
  q_.assign(un, 0.0);
  zn_.assign(un, 0.0);
  qn_.assign(un, 0.0);
  sc_old_.assign(un, 0.0);
  sm_old_.assign(un, 0.0);
  aold_.assign(un, 0.0);
  band_.assign(2 * un * kBandWidth, 0.0);
  rhs_.assign(2 * un, 0.0);
  dlt_.assign(2 * un, 0.0);
  zs_.assign(un, 0.0);
  qs_.assign(un, 0.0);
  failed_ = false;
  msg_[0] = '\0';
  notice_[0] = '\0';
  ready_ = true;
  return true;
}

double SaintVenant::reservoir_level_m(double t) const noexcept {
  const auto& ts = h_.reservoir.schedule_t_s;
  const auto& zs = h_.reservoir.schedule_level_m;
  if (ts.empty()) return h_.reservoir.level_m;
  if (t <= ts.front()) return zs.front();
  if (t >= ts.back()) return zs.back();
  std::size_t i = 1;
  while (ts[i] < t) ++i;
  const double w = (t - ts[i - 1]) / (ts[i] - ts[i - 1]);
  return zs[i - 1] + w * (zs[i] - zs[i - 1]);
}

// ---------------------------------------------------------------------------------------------
// Steady state by marching up from the spillway: given the head over the crest, every node's level
// and flow follow link by link from the same discrete equations step() uses (continuity gives Q_j,
// a scalar momentum solve gives Z_j on the subcritical branch, a gate inversion gives the level
// upstream of each gate), ending with the reservoir level gate 1 needs. That level increases with
// the head, so a bisection on the head matches it to the actual reservoir level.

namespace {
// Root of a function increasing or decreasing, bracketed by lo, hi (f(lo), f(hi) of opposite signs),
// by safeguarded Newton (Newton inside the bracket, bisection otherwise).
template <class F>
double rtsafe(F f, double lo, double hi, double tol) {
  double flo = 0, d = 0;
  flo = f(lo, &d);
  double x = 0.5 * (lo + hi);
  for (int k = 0; k < 200; ++k) {
    const double fx = f(x, &d);
    if (fx == 0.0) return x;
    if ((fx > 0.0) == (flo > 0.0)) {
      lo = x;
      flo = fx;
    } else {
      hi = x;
    }
    double xn = (d != 0.0) ? x - fx / d : 0.5 * (lo + hi);
    if (!(xn > std::min(lo, hi) && xn < std::max(lo, hi))) xn = 0.5 * (lo + hi);
    if (std::fabs(xn - x) < tol) return xn;
    x = xn;
  }
  return x;
}
}  // namespace

// Fills zn_, qn_ upstream from the spillway with `head_m` over its crest. Returns kMarchOk with the
// reservoir level gate 1 needs, kMarchChoked when the flow cannot pass subcritically (too much
// head), kMarchDry when a pool upstream has no water (too little: only with no flow at a bed drop).
int SaintVenant::march_up(double head_m, const double* open, const double* off,
                          double* z_res_needed) noexcept {
  const SolverSpec& s = h_.solver;
  const int last = n_nodes_ - 1;
  zn_[us(last)] = crest_elev() + head_m;
  qn_[us(last)] = weir_law(h_.spillway, zn_[us(last)], crest_elev(), g_).q_m3_s;
  // 0 subcritical, kMarchDry, kMarchChoked.
  const auto regime = [&](int i, double z, double q) {
    const double hd = z - zb_[us(i)];
    if (!(hd > 0.0)) return kMarchDry;
    const Sect sc = section(pool_of(i), hd);
    return std::fabs(q) / sc.a / std::sqrt(g_ * sc.a / sc.b) < 1.0 ? kMarchOk : kMarchChoked;
  };
  // Level upstream of gate g passing q with z_down downstream.
  const auto invert_gate = [&](int g, double q, double zd, double* zu) {
    const double sl = sill(g);
    const double lo = std::max(zd, sl);
    if (q <= 0.0) {
      *zu = lo;
      return true;
    }
    if (!(open[g] > 0.0)) return false;
    const auto f = [&](double z, double* d) {
      const StructureFlow r = gate_law(h_.gates[us(g)], open[g], z, zd, sl, g_, eps_);
      *d = r.dq_dzu;
      return r.q_m3_s - q;
    };
    double hi = lo + 0.01, d = 0;
    for (int k = 0; k < 60 && f(hi, &d) < 0.0; ++k) hi = lo + (hi - lo) * 2.0;
    if (f(hi, &d) < 0.0) return false;
    *zu = rtsafe(f, lo, hi, 1e-14);
    return true;
  };
  for (int i = last - 1; i >= 0; --i) {
    const std::size_t ui = us(i);
    const int g = link_gate_[ui];
    if (g >= 0) {
      qn_[ui] = qn_[ui + 1];
      if (!invert_gate(g, qn_[ui], zn_[ui + 1], &zn_[ui])) return kMarchChoked;
      const int r = regime(i, zn_[ui], qn_[ui]);
      if (r != kMarchOk) return r;
      continue;
    }
    const int p = pool_of(i);
    double ql = 0.0, dql = 0.0;
    if (i + 1 == last_[us(p)]) ql = lateral(p, zn_[ui + 1], off, &dql);
    qn_[ui] = qn_[ui + 1] - ql * dx_[us(p)];
    const double q1 = qn_[ui], z2 = zn_[ui + 1], q2 = qn_[ui + 1];
    if (regime(i + 1, z2, q2) == kMarchDry) return kMarchDry;
    const auto f = [&](double z, double* d) {
      const LinkEval e = reach(i, z, q1, z2, q2, ql, 0.0);
      *d = e.dm[0];
      return e.m;
    };
    // Bracket on the subcritical branch, where the momentum residual decreases with Z_j: hi above
    // the root (residual < 0), lo below it (residual > 0) but still subcritical.
    const double zmin = zb_[ui] + 1e-9;
    double hi = std::max(z2, zmin + s.min_depth_m), d = 0.0;
    double step = 0.01;
    for (int k = 0; k < 60 && f(hi, &d) > 0.0; ++k) {
      hi += step;
      step *= 2.0;
    }
    if (f(hi, &d) > 0.0) return kMarchChoked;
    double lo = hi;
    bool found = false;
    for (int k = 0; k < 400; ++k) {
      lo = zmin + 0.9 * (lo - zmin);
      if (regime(i, lo, q1) != kMarchOk) break;
      if (f(lo, &d) > 0.0) {
        found = true;
        break;
      }
    }
    if (!found) return q1 > 0.0 ? kMarchChoked : kMarchDry;  // no subcritical depth passes this flow
    zn_[ui] = rtsafe(f, lo, hi, 1e-14);
    const int r = regime(i, zn_[ui], q1);
    if (r != kMarchOk) return r;
  }
  return invert_gate(0, qn_[0], zn_[0], z_res_needed) ? kMarchOk : kMarchChoked;
}

bool SaintVenant::init_steady(const double* open, const double* off, std::string* err) {
  if (!ready_) {
    *err = "init_steady before configure";
    return false;
  }
  for (int g = 0; g < n_pools_; ++g)
    if (!(open[g] > 0.0) || !finite(open[g])) {
      *err = fmt::format(
          "init_steady: gate {} opening {} m: every gate must be open (with a closed gate the "
          "steady level is not unique; use init_still)",
          g + 1, open[g]);
      return false;
    }
  const double zres = reservoir_level_m(0.0);
  // Too little head: the chain needs less than the reservoir gives (or a pool is dry); too much:
  // it needs more, or the flow chokes.
  double zr = 0.0;
  const auto too_little = [&](double head) {
    const int r = march_up(head, open, off, &zr);
    return r == kMarchDry || (r == kMarchOk && zr < zres);
  };
  if (!too_little(0.0)) {
    *err = fmt::format(
        "init_steady: reservoir level {} m is not above what the chain needs with no spill ({} m)", zres, zr);
    return false;
  }
  double lo = 0.0, hi = 0.05;
  for (int k = 0; k < 40 && too_little(hi); ++k) {
    lo = hi;
    hi *= 2.0;
  }
  while (hi - lo > 1e-13 * std::max(1.0, hi)) {
    const double mid = 0.5 * (lo + hi);
    if (too_little(mid))
      lo = mid;
    else
      hi = mid;
  }
  if (march_up(lo, open, off, &zr) != kMarchOk || std::fabs(zr - zres) > 1e-6) {
    *err = fmt::format("init_steady: no subcritical steady flow for reservoir level {} m (closest {} m)",
                       zres, zr);
    return false;
  }
  for (int i = 0; i < n_nodes_; ++i) {
    const double hd = zn_[us(i)] - zb_[us(i)];
    const Sect sc = section(pool_of(i), hd);
    const double fr = std::fabs(qn_[us(i)]) / sc.a / std::sqrt(g_ * sc.a / sc.b);
    const int p = pool_of(i);
    if (!(hd >= h_.solver.min_depth_m) || !(fr <= h_.solver.max_froude)) {
      *err = fmt::format("init_steady: pool {} node {}: depth {} m, Froude {} outside the limits", p + 1,
                         i - first_[us(p)], hd, fr);
      return false;
    }
  }
  std::copy(zn_.begin(), zn_.end(), z_.begin());
  std::copy(qn_.begin(), qn_.end(), q_.begin());
  t_s_ = 0.0;
  bal_ = VolumeBalance{};
  for (int p = 0; p < n_pools_; ++p) {
    double d = 0.0;
    qoff_n_[us(p)] = -lateral(p, z_[us(last_[us(p)])], off, &d) * dx_[us(p)];
    off_old_[us(p)] = off != nullptr ? off[p] : 0.0;
    open_old_[us(p)] = open[p];
    const double zu = p == 0 ? zres : z_[us(last_[us(p - 1)])];
    regime_[us(p)] = gate_law(h_.gates[us(p)], open[p], zu, z_[us(first_[us(p)])], sill(p), g_, eps_).regime;
    reversed_events_[us(p)] = 0;
  }
  failed_ = false;
  msg_[0] = '\0';
  notices_ = 0;
  total_iter_ = 0;
  refresh_old_terms();
  return true;
}

bool SaintVenant::init_still(const double* depth_m, std::string* err) {
  if (!ready_) {
    *err = "init_still before configure";
    return false;
  }
  for (int p = 0; p < n_pools_; ++p) {
    const double zs = zb_[us(last_[us(p)])] + depth_m[p];
    for (int i = first_[us(p)]; i <= last_[us(p)]; ++i) {
      if (!(zs - zb_[us(i)] >= h_.solver.min_depth_m)) {
        *err = fmt::format("init_still: pool {} node {}: depth {} m below min_depth_m", p + 1,
                           i - first_[us(p)], zs - zb_[us(i)]);
        return false;
      }
      z_[us(i)] = zs;
      q_[us(i)] = 0.0;
    }
    qoff_n_[us(p)] = 0.0;
    off_old_[us(p)] = 0.0;
    open_old_[us(p)] = 0.0;
    regime_[us(p)] = GateRegime::kClosed;
    reversed_events_[us(p)] = 0;
  }
  t_s_ = 0.0;
  bal_ = VolumeBalance{};
  failed_ = false;
  msg_[0] = '\0';
  notices_ = 0;
  total_iter_ = 0;
  refresh_old_terms();
  return true;
}

// ---------------------------------------------------------------------------------------------

double SaintVenant::level_m(int pool) const noexcept {
  const std::size_t i = us(last_[us(pool)]);
  return z_[i] - zb_[i];
}
int SaintVenant::n_nodes(int pool) const noexcept {
  return last_[us(pool)] - first_[us(pool)] + 1;
}
double SaintVenant::node_x_m(int pool, int node) const noexcept {
  return x_[us(first_[us(pool)] + node)];
}
double SaintVenant::node_depth_m(int pool, int node) const noexcept {
  const std::size_t i = us(first_[us(pool)] + node);
  return z_[i] - zb_[i];
}
double SaintVenant::node_surface_m(int pool, int node) const noexcept {
  return z_[us(first_[us(pool)] + node)];
}
double SaintVenant::node_flow_m3_s(int pool, int node) const noexcept {
  return q_[us(first_[us(pool)] + node)];
}
double SaintVenant::node_bed_m(int pool, int node) const noexcept {
  return zb_[us(first_[us(pool)] + node)];
}
double SaintVenant::froude(int pool, int node) const noexcept {
  const std::size_t i = us(first_[us(pool)] + node);
  const Sect sc = section(pool, z_[i] - zb_[i]);
  return std::fabs(q_[i]) / sc.a / std::sqrt(g_ * sc.a / sc.b);
}
double SaintVenant::gate_flow_m3_s(int gate) const noexcept {
  return q_[us(first_[us(gate)])];
}
double SaintVenant::spill_flow_m3_s() const noexcept {
  return q_[us(n_nodes_ - 1)];
}

double SaintVenant::volume_m3() const noexcept {
  double v = 0.0;
  for (int i = 0; i + 1 < n_nodes_; ++i) {
    if (link_gate_[us(i)] >= 0) continue;
    const int p = pool_of(i);
    v += 0.5 * dx_[us(p)] *
         (section(p, z_[us(i)] - zb_[us(i)]).a + section(p, z_[us(i + 1)] - zb_[us(i + 1)]).a);
  }
  return v;
}

}  // namespace acequia::sim_hal
