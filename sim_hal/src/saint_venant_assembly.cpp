// Saint-Venant chain of pools: the discretisation. The cross-section geometry, the structures'
// levels, the reach equations of the Preissmann box, and the residuals and Jacobian of one time step
// (the banded system Newton solves). The derivation is the comment block at the top of
// saint_venant.cpp.
#include <algorithm>
#include <cmath>

#include "acequia/sim_hal/saint_venant.hpp"
#include "saint_venant_detail.hpp"

namespace acequia::sim_hal {

using detail::kBandWidth;

SaintVenant::Sect SaintVenant::section(int pool, double h) const noexcept {
  const PoolSpec& ps = h_.pools[us(pool)];
  const double b0 = ps.bottom_width_m, m = ps.side_slope;
  const double k = std::sqrt(1.0 + m * m);
  return Sect{(b0 + m * h) * h, b0 + 2.0 * m * h, b0 + 2.0 * h * k, 2.0 * k};
}

double SaintVenant::sill(int gate) const noexcept {
  return gate == 0 ? zb_[0] : zb_[us(last_[us(gate - 1)])];
}

double SaintVenant::crest_elev() const noexcept {
  return zb_[us(n_nodes_ - 1)] + h_.spillway.crest_height_m;
}

// Lateral inflow per unit length on the pool's last reach (negative: an offtake), and its
// derivative with respect to the end node's level.
double SaintVenant::lateral(int pool, double z_end, const double* off_in, double* dql_dz) const noexcept {
  *dql_dz = 0.0;
  const OfftakeSpec& o = h_.pools[us(pool)].offtake;
  const double in = off_in != nullptr ? off_in[pool] : 0.0;
  const double dx = dx_[us(pool)];
  switch (o.mode) {
    case OfftakeMode::kNone:
      return 0.0;
    case OfftakeMode::kFlow:
      return -in / dx;
    case OfftakeMode::kOrifice: {
      const double a = std::max(0.0, in);
      const double zo = zb_[us(last_[us(pool)])] + o.outlet_height_m;
      double df = 0.0;
      const double f = smooth_sqrt(z_end - zo, eps_, &df);
      const double c = o.cd * o.width_m * a * std::sqrt(2.0 * g_);
      *dql_dz = -c * df / dx;
      return -c * f / dx;
    }
  }
  return 0.0;
}

SaintVenant::LinkEval SaintVenant::reach(int i, double z1, double q1, double z2, double q2, double ql,
                                         double dql_dz2) const noexcept {
  const int p = pool_of(i);
  const double dx = dx_[us(p)];
  const double n = h_.pools[us(p)].manning_n;
  const Sect s1 = section(p, z1 - zb_[us(i)]);
  const Sect s2 = section(p, z2 - zb_[us(i + 1)]);
  // Phi = g n^2 Q|Q| P^(4/3) / A^(7/3); dPhi/dh = Phi (4/3 P'/P - 7/3 B/A).
  const auto friction = [&](const Sect& s, double q, double* dq, double* dh) {
    const double k = g_ * n * n * s.p * std::cbrt(s.p) / (s.a * s.a * std::cbrt(s.a));
    const double phi = k * q * std::fabs(q);
    *dq = 2.0 * k * std::fabs(q);
    *dh = phi * (4.0 / 3.0 * s.dp / s.p - 7.0 / 3.0 * s.b / s.a);
    return phi;
  };
  double p1q = 0, p1h = 0, p2q = 0, p2h = 0;
  const double phi1 = friction(s1, q1, &p1q, &p1h);
  const double phi2 = friction(s2, q2, &p2q, &p2h);
  const double v1 = q1 / s1.a, v2 = q2 / s2.a;
  const double f1 = q1 * v1, f2 = q2 * v2;  // Q^2/A
  const double abar = 0.5 * (s1.a + s2.a), vbar = 0.5 * (v1 + v2);
  const double dz = z2 - z1;
  const double k = ql < 0.0 ? 1.0 : 0.0;
  LinkEval e{};
  e.a1 = s1.a;
  e.b1 = s1.b;
  e.a2 = s2.a;
  e.b2 = s2.b;
  e.c = (q2 - q1) / dx - ql;
  e.dc = {0.0, -1.0 / dx, -dql_dz2, 1.0 / dx};
  e.m = (f2 - f1) / dx + g_ * abar * dz / dx + 0.5 * (phi1 + phi2) - k * ql * vbar;
  // d(Q^2/A)/dh = -V^2 B, d(Q^2/A)/dQ = 2V; dV/dh = -V B/A, dV/dQ = 1/A.
  e.dm[0] = v1 * v1 * s1.b / dx + 0.5 * g_ * s1.b * dz / dx - g_ * abar / dx + 0.5 * p1h +
            0.5 * k * ql * v1 * s1.b / s1.a;
  e.dm[1] = -2.0 * v1 / dx + 0.5 * p1q - 0.5 * k * ql / s1.a;
  e.dm[2] = -v2 * v2 * s2.b / dx + 0.5 * g_ * s2.b * dz / dx + g_ * abar / dx + 0.5 * p2h +
            0.5 * k * ql * v2 * s2.b / s2.a - k * dql_dz2 * vbar;
  e.dm[3] = 2.0 * v2 / dx + 0.5 * p2q - 0.5 * k * ql / s2.a;
  return e;
}

// The 1 - theta part of the reach equations and the old areas, from the accepted state.
void SaintVenant::refresh_old_terms() noexcept {
  for (int i = 0; i < n_nodes_; ++i) aold_[us(i)] = section(pool_of(i), z_[us(i)] - zb_[us(i)]).a;
  for (int i = 0; i + 1 < n_nodes_; ++i) {
    if (link_gate_[us(i)] >= 0) continue;
    const int p = pool_of(i);
    const double ql = (i + 1 == last_[us(p)]) ? -qoff_n_[us(p)] / dx_[us(p)] : 0.0;
    const LinkEval e = reach(i, z_[us(i)], q_[us(i)], z_[us(i + 1)], q_[us(i + 1)], ql, 0.0);
    sc_old_[us(i)] = e.c;
    sm_old_[us(i)] = e.m;
  }
}

// Residuals R (stored as -R in rhs_) and the Jacobian (band_) of the step's equations at the
// iterate (zn_, qn_); returns the sum of the squared residuals.
double SaintVenant::assemble(double dt, const double* open, const double* off, double zres) noexcept {
  const int nu = 2 * n_nodes_;
  const double rt = 0.5 / dt;
  const auto J = [this](int r, int c) -> double& { return band_[us(r) * us(kBandWidth) + us(c - r + 2)]; };
  std::fill(band_.begin(), band_.end(), 0.0);
  {  // upstream: gate 1 from the reservoir
    const StructureFlow f = gate_law(h_.gates[0], open[0], zres, zn_[0], sill(0), g_, eps_);
    rhs_[0] = -(qn_[0] - f.q_m3_s);
    J(0, 0) = -f.dq_dzd;
    J(0, 1) = 1.0;
  }
  for (int i = 0; i + 1 < n_nodes_; ++i) {
    const std::size_t ui = us(i);
    const int r1 = 2 * i + 1, r2 = 2 * i + 2, cz1 = 2 * i, cq1 = 2 * i + 1, cz2 = 2 * i + 2, cq2 = 2 * i + 3;
    const int g = link_gate_[ui];
    if (g >= 0) {
      rhs_[us(r1)] = -(qn_[ui] - qn_[ui + 1]);
      J(r1, cq1) = 1.0;
      J(r1, cq2) = -1.0;
      const StructureFlow f = gate_law(h_.gates[us(g)], open[g], zn_[ui], zn_[ui + 1], sill(g), g_, eps_);
      rhs_[us(r2)] = -(qn_[ui] - f.q_m3_s);
      J(r2, cz1) = -f.dq_dzu;
      J(r2, cq1) = 1.0;
      J(r2, cz2) = -f.dq_dzd;
      continue;
    }
    const int p = pool_of(i);
    const double dx = dx_[us(p)];
    double ql = 0.0, dql = 0.0;
    if (i + 1 == last_[us(p)]) ql = lateral(p, zn_[ui + 1], off, &dql);
    const LinkEval e = reach(i, zn_[ui], qn_[ui], zn_[ui + 1], qn_[ui + 1], ql, dql);
    rhs_[us(r1)] =
        -dx * ((e.a1 - aold_[ui] + e.a2 - aold_[ui + 1]) * rt + theta_ * e.c + (1.0 - theta_) * sc_old_[ui]);
    J(r1, cz1) = dx * (e.b1 * rt + theta_ * e.dc[0]);
    J(r1, cq1) = dx * theta_ * e.dc[1];
    J(r1, cz2) = dx * (e.b2 * rt + theta_ * e.dc[2]);
    J(r1, cq2) = dx * theta_ * e.dc[3];
    const double sm = dx / g_;
    rhs_[us(r2)] = -sm * ((qn_[ui] - q_[ui] + qn_[ui + 1] - q_[ui + 1]) * rt + theta_ * e.m +
                          (1.0 - theta_) * sm_old_[ui]);
    J(r2, cz1) = sm * theta_ * e.dm[0];
    J(r2, cq1) = sm * (rt + theta_ * e.dm[1]);
    J(r2, cz2) = sm * theta_ * e.dm[2];
    J(r2, cq2) = sm * (rt + theta_ * e.dm[3]);
  }
  {  // downstream: the spillway
    const int i = n_nodes_ - 1;
    const StructureFlow f = weir_law(h_.spillway, zn_[us(i)], crest_elev(), g_);
    rhs_[us(nu - 1)] = -(qn_[us(i)] - f.q_m3_s);
    J(nu - 1, nu - 2) = -f.dq_dzu;
    J(nu - 1, nu - 1) = 1.0;
  }
  double ss = 0.0;
  for (int r = 0; r < nu; ++r) ss += rhs_[us(r)] * rhs_[us(r)];
  return ss;
}

}  // namespace acequia::sim_hal
