// The least-squares fits of identify(): the exact ZOH simulation of an element, its regressors, and
// PoolFitter, which fits one pool's level to its elements (variable projection: poles and delays
// searched, the gains solved exactly; then a Levenberg-Marquardt polish and the standard errors).
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <utility>
#include <vector>

#include "acequia/control/discretize.hpp"
#include "acequia/offline/identify.hpp"
#include "identify_internal.hpp"

namespace acequia::control {
namespace identify_detail {
namespace {

// ---- the ZOH simulation (ChainSim::step / level at one element, input zero before the record) ----

// x(k) of  x(k+1) = phi x(k) + gamma1 u(k-d-1) + gamma2 u(k-d),  x(0) = 0.
void zoh_state(const ZohElement& z, const double* u, long n, double* x) {
  double xk = 0.0;
  for (long k = 0; k < n; ++k) {
    x[k] = xk;
    const long j2 = k - z.d;
    const long j1 = j2 - 1;
    const double u2 = j2 >= 0 ? u[j2] : 0.0;
    const double u1 = j1 >= 0 && z.gamma1 != 0.0 ? u[j1] : 0.0;
    xk = z.phi * xk + z.gamma1 * u1 + z.gamma2 * u2;
  }
}

// Regressors of one element: phi1 = response of 1/(s+a) e^{-tau s} (b1 = 1: c = 1, y = x) and
// phi0 = response of s/(s+a) e^{-tau s} (b0 = 1: c = -a, y = -a x + u(k - ft_lag)). Both share x, and
// b0 phi0 + b1 phi1 is exactly the element's ZOH response (c = b1 - a b0).
void element_columns(const Vec& u, double a, double tau_s, double period_s, double* phi0, double* phi1) {
  const ZohElement z = discretize(Element{0, 1.0, 0.0, a, tau_s}, period_s);
  const long n = static_cast<long>(u.size());
  zoh_state(z, u.data(), n, phi1);
  const int m = z.ft_lag();
  for (long k = 0; k < n; ++k) phi0[k] = -a * phi1[k] + (k - m >= 0 ? u[ix(k - m)] : 0.0);
}

// ---- one pool's fit ----

int count_params(const std::vector<Spec>& s) {
  int p = 1;  // offset
  for (const auto& e : s) p += 2 + (e.has_b0 ? 1 : 0) + (e.first_order ? 1 : 0);
  return p;
}

// Golden-section search of a function on [lo, hi]; returns the best point evaluated.
template <class F>
std::pair<double, double> golden(F&& f, double lo, double hi, double tol) {
  const double g = 0.5 * (std::sqrt(5.0) - 1.0);
  double c = hi - g * (hi - lo), d = lo + g * (hi - lo);
  double fc = f(c), fd = f(d);
  double bx = fc <= fd ? c : d, bf = std::min(fc, fd);
  while (hi - lo > tol) {
    if (fc <= fd) {
      hi = d;
      d = c;
      fd = fc;
      c = hi - g * (hi - lo);
      fc = f(c);
      if (fc < bf) bf = fc, bx = c;
    } else {
      lo = c;
      c = d;
      fc = fd;
      d = lo + g * (hi - lo);
      fd = f(d);
      if (fd < bf) bf = fd, bx = d;
    }
  }
  return {bx, bf};
}

}  // namespace

PoolFitter::PoolFitter(const Vec& y, std::vector<Vec> du, double period_s, double a_lo, double a_hi,
                       std::vector<double> tau_hi, double frac)
    : n_(static_cast<long>(y.size())),
      T_(period_s),
      frac_(frac),
      du_(std::move(du)),
      a_lo_(a_lo),
      a_hi_(a_hi),
      tau_lo_(1e-3 * period_s),
      tau_hi_(std::move(tau_hi)) {
  m_ = static_cast<int>(du_.size());
  X_.resize(ix(n_), 2 * m_ + 2);
  X_.col(0).setOnes();
  X_.col(2 * m_ + 1) = y;
  in_x_.assign(us(m_), Spec{});
  valid_.assign(us(m_), false);
  G_.setZero(2 * m_ + 2, 2 * m_ + 2);
  dirty_.assign(us(2 * m_ + 2), true);
}

// Least squares in (offset, b0, b1) for fixed poles and delays; returns the residual sum of squares.
double PoolFitter::rss(const std::vector<Spec>& s, Vec* beta) {
  for (int e = 0; e < m_; ++e) set_columns(e, s[us(e)]);
  ++evals_;
  std::vector<Eigen::Index> idx{0};
  for (int e = 0; e < m_; ++e) {
    if (s[us(e)].has_b0) idx.push_back(1 + 2 * e);
    idx.push_back(2 + 2 * e);
  }
  // Inner products are cached: only those of columns rewritten since the last solve are recomputed.
  const Eigen::Index nc = 2 * m_ + 2, yc = nc - 1;
  for (Eigen::Index i = 0; i < nc; ++i)
    for (Eigen::Index j = 0; j <= i; ++j)
      if (dirty_[us(i)] || dirty_[us(j)]) G_(i, j) = G_(j, i) = X_.col(i).dot(X_.col(j));
  std::fill(dirty_.begin(), dirty_.end(), false);
  const auto k = static_cast<Eigen::Index>(idx.size());
  Mat A(k, k);
  Vec b(k);
  for (Eigen::Index i = 0; i < k; ++i) {
    b(i) = G_(idx[us(i)], yc);
    for (Eigen::Index j = 0; j <= i; ++j) A(i, j) = A(j, i) = G_(idx[us(i)], idx[us(j)]);
  }
  const double yy = G_(yc, yc);
  // Column scaling keeps the ramp-like integrator regressors and the offset comparable.
  Vec dsc(k);
  for (Eigen::Index i = 0; i < k; ++i) {
    if (!(A(i, i) > 0.0)) return kInf;
    dsc(i) = 1.0 / std::sqrt(A(i, i));
  }
  const Mat As = dsc.asDiagonal() * A * dsc.asDiagonal();
  Eigen::LDLT<Mat> ldlt(As);
  if (ldlt.info() != Eigen::Success || !(ldlt.rcond() > 1e-13)) return kInf;
  const Vec bs = dsc.cwiseProduct(ldlt.solve(dsc.cwiseProduct(b)));
  if (beta != nullptr) {
    beta->setZero(2 * m_ + 1);
    for (Eigen::Index i = 0; i < k; ++i) (*beta)(idx[us(i)]) = bs(i);
  }
  return std::max(yy - bs.dot(b), 0.0);
}

// Coarse search for a fresh start: every element's delay (and, for first order, its pole) on a grid
// with the others held, twice round.
void PoolFitter::global_init(std::vector<Spec>& s) {
  for (int e = 0; e < m_; ++e) {
    if (s[us(e)].first_order)
      grid_pole_delay(s, e);
    else
      search_tau(s, e, tau_lo_, tau_hi_[us(e)], 0.5 * T_);
  }
  for (int e = 0; e < m_; ++e) search_tau(s, e, s[us(e)].tau_s - 3 * T_, s[us(e)].tau_s + 3 * T_, 0.5 * T_);
}

// Joint grid over log-spaced poles (a factor 2 apart) and delays (every other sample) for element e,
// then local descents from the best few grid points in distinct delay basins: a coarse pole can make
// a wrong delay look best on the grid (a zero with b0 < 0 imitating the dead time).
// nested_start = false: a refit that must leave the integrator's basin; grid points whose element e
// has its zero in the right half plane (b0 b1 < 0) are then not starts either.
void PoolFitter::grid_pole_delay(std::vector<Spec>& s, int e, bool nested_start) {
  Spec& sp = s[us(e)];
  const double tau_was = sp.tau_s;
  const int na = 16;
  struct Pt {
    double rss, a, tau;
  };
  std::vector<Pt> pts;
  for (int i = 0; i < na; ++i) {
    const double a = a_lo_ * std::pow(a_hi_ / a_lo_, static_cast<double>(i) / (na - 1));
    for (int j = 0;; ++j) {  // delays frac T, frac T + 2 T, ... up to the element's bound
      const double tau = (frac_ + 2.0 * j) * T_;
      if (tau > tau_hi_[us(e)]) break;
      sp.a = a;
      sp.tau_s = tau;
      Vec beta;
      const double r = rss(s, &beta);
      if (!nested_start && sp.has_b0 && beta(1 + 2 * e) * beta(2 + 2 * e) < 0.0) continue;
      pts.push_back(Pt{r, a, tau});
    }
  }
  std::sort(pts.begin(), pts.end(), [](const Pt& x, const Pt& y) { return x.rss < y.rss; });
  std::vector<Pt> starts;
  for (const Pt& p : pts) {
    bool distinct = true;
    for (const Pt& q : starts) distinct = distinct && std::abs(p.tau - q.tau) > 5.0 * T_;
    if (distinct) starts.push_back(p);
    if (starts.size() == 3) break;
  }
  // Also from where the element was (an integrator: the slowest pole, its delay), so that a first
  // order never fits worse than the integrator it nests.
  if (nested_start) starts.push_back(Pt{0.0, a_lo_, tau_was});
  std::vector<Spec> best_s = s;
  double best = kInf;
  for (const Pt& p : starts) {
    std::vector<Spec> t = s;
    t[us(e)].a = p.a;
    t[us(e)].tau_s = p.tau;
    coordinate_descent(t, e);
    const double r = rss(t);
    if (r < best) best = r, best_s = t;
  }
  s = best_s;
}

// Delay of element e over [lo, hi]. With a feed-through (b0 != 0) only the whole-sample part d of
// the delay is identifiable from ZOH samples. On the cell tau = d T + theta, theta in (0, T]:
//   x(k+1) = phi x(k) + gamma1 u(k-d-1) + gamma2 u(k-d),  y(k) = c x(k) + b0 u(k-d-1).
// With x' = x - gamma2 u(k-d-1):  x'(k+1) = phi x'(k) + (phi gamma2 + gamma1) u(k-d-1), and
// phi gamma2 + gamma1 = e^{-a(T-theta)} (1 - e^{-aT})/a, so x' = e^{-a(T-theta)} X with X the state of
// the whole-sample delay d + 1, and
//   y = c e^{-a(T-theta)} X(k) + (b0 + c gamma2) u(k-d-1):
// two numbers fixed by the data for three unknowns (c, b0, theta). The search is therefore over d, with
// theta fixed at frac_ T. Without b0 the cost is smooth in tau: a grid at `step`, then a golden
// section around the best point.
bool PoolFitter::search_tau(std::vector<Spec>& s, int e, double lo, double hi, double step) {
  Spec& sp = s[us(e)];
  lo = std::max(lo, tau_lo_);
  hi = std::min(hi, tau_hi_[us(e)]);
  if (sp.has_b0) sp.tau_s = snap(sp.tau_s);
  double best_tau = sp.tau_s, best = rss(s);
  const double first = best;
  if (sp.has_b0) {
    const long d0 = std::max(0L, static_cast<long>(std::ceil(lo / T_ - frac_ - 1e-9)));
    for (long d = d0; (static_cast<double>(d) + frac_) * T_ <= hi + 1e-9 * T_; ++d) {
      sp.tau_s = (static_cast<double>(d) + frac_) * T_;
      const double r = rss(s);
      if (r < best) best = r, best_tau = sp.tau_s;
    }
    sp.tau_s = best_tau;
    return best < first * (1.0 - 1e-12);
  }
  const double tau0 = std::ceil(lo / step) * step;
  for (int j = 0;; ++j) {
    const double tau = tau0 + j * step;
    if (tau > hi + 1e-9 * T_) break;
    sp.tau_s = std::max(tau, tau_lo_);
    const double r = rss(s);
    if (r < best) best = r, best_tau = sp.tau_s;
  }
  const double wlo = std::max(lo, best_tau - step), whi = std::min(hi, best_tau + step);
  if (whi - wlo > 1e-6 * T_) {
    auto [x, fx] = golden(
        [&](double tau) {
          sp.tau_s = tau;
          return rss(s);
        },
        wlo, whi, 1e-3 * T_);
    if (fx < best) best = fx, best_tau = x;
  }
  sp.tau_s = best_tau;
  return best < first * (1.0 - 1e-12);
}

// Pole of element e: golden sections on log a, re-centred while the best point is at the bracket's
// edge.
void PoolFitter::search_a(std::vector<Spec>& s, int e) {
  Spec& sp = s[us(e)];
  const double llo = std::log(a_lo_), lhi = std::log(a_hi_);
  double la = std::log(std::clamp(sp.a, a_lo_, a_hi_));
  double best = rss(s), best_la = la;
  auto f = [&](double l) {
    sp.a = std::exp(l);
    return rss(s);
  };
  double half = std::log(4.0);
  for (int it = 0; it < 8; ++it) {
    const double a = std::max(llo, best_la - half), b = std::min(lhi, best_la + half);
    auto [x, fx] = golden(f, a, b, 1e-5);
    if (fx < best) best = fx, best_la = x;
    const bool at_edge = (x - a < 1e-3 && a > llo) || (b - x < 1e-3 && b < lhi);
    if (!at_edge) break;
  }
  sp.a = std::exp(best_la);
}

// Pole and delay searches element by element until the cost settles (only >= 0: that element alone).
void PoolFitter::coordinate_descent(std::vector<Spec>& s, int only) {
  double cur = rss(s);
  for (int sweep = 0; sweep < 12; ++sweep) {
    const double prev = cur;
    for (int e = 0; e < m_; ++e) {
      if (only >= 0 && e != only) continue;
      if (s[us(e)].first_order) search_a(s, e);
      search_tau(s, e, s[us(e)].tau_s - 3 * T_, s[us(e)].tau_s + 3 * T_, 0.5 * T_);
    }
    cur = rss(s);
    if (prev - cur <= 1e-10 * prev) break;
  }
}

// Full fit from the specs' present poles and delays (global: from grids first).
FitResult PoolFitter::fit(std::vector<Spec> s, bool global) {
  if (global) global_init(s);
  coordinate_descent(s);
  for (int round = 0; round < 3; ++round) {
    polish(s);
    bool moved = false;
    for (int e = 0; e < m_; ++e)
      moved = search_tau(s, e, s[us(e)].tau_s - 3 * T_, s[us(e)].tau_s + 3 * T_, 0.5 * T_) || moved;
    if (!moved) break;
    coordinate_descent(s);
  }
  return finish(s);
}

// The reported delay of a feed-through element in the cell of tau.
double PoolFitter::snap(double tau) const {
  const double d = std::max(0.0, std::ceil(tau / T_ - frac_ - 1e-9));
  return (d + frac_) * T_;
}

void PoolFitter::set_columns(int e, const Spec& sp) {
  Spec& cur = in_x_[us(e)];
  const double a = sp.first_order ? sp.a : 0.0;
  if (valid_[us(e)] && cur.tau_s == sp.tau_s && (cur.first_order ? cur.a : 0.0) == a) return;
  element_columns(du_[us(e)], a, sp.tau_s, T_, X_.col(1 + 2 * e).data(), X_.col(2 + 2 * e).data());
  dirty_[us(1 + 2 * e)] = dirty_[us(2 + 2 * e)] = true;
  cur = sp;
  valid_[us(e)] = true;
}

PoolFitter::Layout PoolFitter::layout(const std::vector<Spec>& s) const {
  Layout L;
  for (int e = 0; e < m_; ++e) {
    const Spec& sp = s[us(e)];
    L.b0.push_back(sp.has_b0 ? L.n++ : -1);
    L.b1.push_back(L.n++);
    L.a.push_back(sp.first_order ? L.n++ : -1);
    L.tau.push_back(sp.has_b0 ? -1 : L.n++);
  }
  L.offset = L.n++;
  return L;
}

Vec PoolFitter::response(int e, double b0, double b1, double a, double tau) const {
  Vec p0(ix(n_)), p1(ix(n_));
  element_columns(du_[us(e)], a, tau, T_, p0.data(), p1.data());
  return b0 * p0 + b1 * p1;
}

// Residual and Jacobian of the model at theta (linear columns exact, poles and delays by central
// differences, one-sided at a delay cell's edge).
void PoolFitter::jacobian(const std::vector<Spec>& s, const Layout& L, const Vec& th, Vec* r, Mat* J) const {
  const Vec& y = X_.col(2 * m_ + 1);
  *r = y - Vec::Constant(ix(n_), th(L.offset));
  J->resize(ix(n_), L.n);
  J->col(L.offset).setOnes();
  for (int e = 0; e < m_; ++e) {
    const Spec& sp = s[us(e)];
    const double b0 = sp.has_b0 ? th(L.b0[us(e)]) : 0.0, b1 = th(L.b1[us(e)]);
    const double a = sp.first_order ? th(L.a[us(e)]) : 0.0;
    const double tau = L.tau[us(e)] >= 0 ? th(L.tau[us(e)]) : sp.tau_s;
    Vec p0(ix(n_)), p1(ix(n_));
    element_columns(du_[us(e)], a, tau, T_, p0.data(), p1.data());
    *r -= b0 * p0 + b1 * p1;
    if (sp.has_b0) J->col(L.b0[us(e)]) = p0;
    J->col(L.b1[us(e)]) = p1;
    if (sp.first_order) {
      const double h = 1e-4 * a;
      J->col(L.a[us(e)]) = (response(e, b0, b1, a + h, tau) - response(e, b0, b1, a - h, tau)) / (2 * h);
    }
    if (L.tau[us(e)] >= 0) {
      const double h = 1e-4 * T_;
      const double lo = std::max(tau - h, 0.5 * tau_lo_), hi = tau + h;
      J->col(L.tau[us(e)]) = (response(e, b0, b1, a, hi) - response(e, b0, b1, a, lo)) / (hi - lo);
    }
  }
}

double PoolFitter::cost_at(const std::vector<Spec>& s, const Layout& L, const Vec& th) const {
  Vec r = X_.col(2 * m_ + 1) - Vec::Constant(ix(n_), th(L.offset));
  for (int e = 0; e < m_; ++e) {
    const Spec& sp = s[us(e)];
    r -= response(e, sp.has_b0 ? th(L.b0[us(e)]) : 0.0, th(L.b1[us(e)]),
                  sp.first_order ? th(L.a[us(e)]) : 0.0, L.tau[us(e)] >= 0 ? th(L.tau[us(e)]) : sp.tau_s);
  }
  return r.squaredNorm();
}

Vec PoolFitter::theta_of(const std::vector<Spec>& s, const Layout& L, const Vec& beta) const {
  Vec th(L.n);
  for (int e = 0; e < m_; ++e) {
    if (L.b0[us(e)] >= 0) th(L.b0[us(e)]) = beta(1 + 2 * e);
    th(L.b1[us(e)]) = beta(2 + 2 * e);
    if (L.a[us(e)] >= 0) th(L.a[us(e)]) = s[us(e)].a;
    if (L.tau[us(e)] >= 0) th(L.tau[us(e)]) = s[us(e)].tau_s;
  }
  th(L.offset) = beta(0);
  return th;
}

// Levenberg-Marquardt on all parameters at once (poles and delays move together, which coordinate
// steps do slowly when they are correlated); delays stay in their cell.
void PoolFitter::polish(std::vector<Spec>& s) {
  const Layout L = layout(s);
  Vec beta;
  if (!std::isfinite(rss(s, &beta))) return;
  Vec th = theta_of(s, L, beta);
  double cost = cost_at(s, L, th);
  double lambda = 1e-3;
  Vec r;
  Mat J;
  for (int it = 0; it < 40; ++it) {
    jacobian(s, L, th, &r, &J);
    const Mat A = J.transpose() * J;
    const Vec g = J.transpose() * r;
    Vec d(L.n);
    for (Eigen::Index i = 0; i < L.n; ++i) d(i) = A(i, i) > 0.0 ? 1.0 / std::sqrt(A(i, i)) : 1.0;
    bool accepted = false;
    while (lambda < 1e8) {
      Mat As = d.asDiagonal() * A * d.asDiagonal();
      As.diagonal().array() += lambda;
      const Vec step = d.cwiseProduct(As.ldlt().solve(d.cwiseProduct(g)));
      Vec tn = th + step;
      for (int e = 0; e < m_; ++e) {
        if (L.a[us(e)] >= 0) tn(L.a[us(e)]) = std::clamp(tn(L.a[us(e)]), a_lo_, a_hi_);
        if (const int ti = L.tau[us(e)]; ti >= 0) tn(ti) = std::clamp(tn(ti), tau_lo_, tau_hi_[us(e)]);
      }
      const double cn = cost_at(s, L, tn);
      if (cn < cost) {
        const double gain = cost - cn;
        th = tn;
        cost = cn;
        lambda = std::max(lambda / 3.0, 1e-12);
        accepted = gain > 1e-13 * cost;
        break;
      }
      lambda *= 5.0;
    }
    if (!accepted) break;
  }
  for (int e = 0; e < m_; ++e) {
    if (L.a[us(e)] >= 0) s[us(e)].a = th(L.a[us(e)]);
    if (L.tau[us(e)] >= 0) s[us(e)].tau_s = th(L.tau[us(e)]);
  }
}

FitResult PoolFitter::finish(const std::vector<Spec>& s) {
  FitResult f;
  f.specs = s;
  Vec beta;
  f.rss = rss(s, &beta);
  f.n = n_;
  f.n_params = count_params(s);
  f.offset = beta(0);
  const Layout L = layout(s);
  const Vec th = theta_of(s, L, beta);
  Vec r;
  Mat J;
  jacobian(s, L, th, &r, &J);
  f.residual = r;
  f.rss = r.squaredNorm();
  // Covariance sigma^2 (J'J)^-1, sigma^2 = RSS / (n - p), on the scaled normal matrix.
  const Mat A = J.transpose() * J;
  Vec d(L.n);
  for (Eigen::Index i = 0; i < L.n; ++i) d(i) = A(i, i) > 0.0 ? 1.0 / std::sqrt(A(i, i)) : 1.0;
  const Mat As = d.asDiagonal() * A * d.asDiagonal();
  const Mat inv = d.asDiagonal() * As.ldlt().solve(Mat::Identity(L.n, L.n)) * d.asDiagonal();
  const double s2 = f.rss / static_cast<double>(std::max<long>(n_ - L.n, 1));
  // A singular Jacobian (a parameter the record does not determine) shows as an infinite error.
  auto se = [&](int i) {
    if (i < 0) return 0.0;
    const double v = inv(i, i) * s2;
    return std::isfinite(v) ? std::sqrt(std::max(v, 0.0)) : kInf;
  };
  // A feed-through element's delay is known to its cell only: NaN marks "not a continuous estimate".
  for (int e = 0; e < m_; ++e) {
    f.b0.push_back(s[us(e)].has_b0 ? beta(1 + 2 * e) : 0.0);
    f.b1.push_back(beta(2 + 2 * e));
    // With a feed-through the delay's fraction theta is a convention and b0 carries its ambiguity:
    // b0 + c gamma2(theta) is what the samples fix, gamma2 ~ T - theta, so b0 is known to within
    // |c| T over the cell; its spread (uniform over the cell, |c| T / sqrt(12)) is added.
    const double c = beta(2 + 2 * e) - (s[us(e)].first_order ? s[us(e)].a : 0.0) * f.b0.back();
    const double cell_sd = s[us(e)].has_b0 ? std::abs(c) * T_ / std::sqrt(12.0) : 0.0;
    f.se_b0.push_back(std::hypot(se(L.b0[us(e)]), cell_sd));
    f.se_b1.push_back(se(L.b1[us(e)]));
    f.se_a.push_back(se(L.a[us(e)]));
    f.se_tau.push_back(L.tau[us(e)] >= 0 ? se(L.tau[us(e)]) : kNaN);
    const Spec& sp = s[us(e)];
    f.response.push_back(response(e, f.b0.back(), f.b1.back(), sp.first_order ? sp.a : 0.0, sp.tau_s));
  }
  f.se_offset = se(L.offset);
  return f;
}

}  // namespace identify_detail

using identify_detail::zoh_state;

std::vector<double> simulate_element(const ZohElement& z, const std::vector<double>& u) {
  const long n = static_cast<long>(u.size());
  std::vector<double> x(us(n)), y(us(n));
  zoh_state(z, u.data(), n, x.data());
  const int m = z.ft_lag();
  for (long k = 0; k < n; ++k) y[us(k)] = z.c * x[us(k)] + (k - m >= 0 ? z.b0 * u[us(k - m)] : 0.0);
  return y;
}

}  // namespace acequia::control
