#include "acequia/offline/identify.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>
#include <unistd.h>
#include <charconv>

#include <Eigen/Dense>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <istream>
#include <map>
#include <sstream>

namespace acequia::control {
namespace {

using Vec = Eigen::VectorXd;
using Mat = Eigen::MatrixXd;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

using acequia::us;
Eigen::Index ix(long i) {
  return static_cast<Eigen::Index>(i);
}

// "G12": the paper's name of gate g's element on pool p (1-based).
std::string element_name(int pool, int gate) {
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

class PoolFitter {
 public:
  PoolFitter(const Vec& y, std::vector<Vec> du, double period_s, double a_lo, double a_hi,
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

  long evaluations() const { return evals_; }

  // Least squares in (offset, b0, b1) for fixed poles and delays; returns the residual sum of squares.
  double rss(const std::vector<Spec>& s, Vec* beta = nullptr) {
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
  void global_init(std::vector<Spec>& s) {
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
  void grid_pole_delay(std::vector<Spec>& s, int e, bool nested_start = true) {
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
  bool search_tau(std::vector<Spec>& s, int e, double lo, double hi, double step) {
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
  void search_a(std::vector<Spec>& s, int e) {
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
  void coordinate_descent(std::vector<Spec>& s, int only = -1) {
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
  FitResult fit(std::vector<Spec> s, bool global) {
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

 private:
  // The reported delay of a feed-through element in the cell of tau.
  double snap(double tau) const {
    const double d = std::max(0.0, std::ceil(tau / T_ - frac_ - 1e-9));
    return (d + frac_) * T_;
  }

  void set_columns(int e, const Spec& sp) {
    Spec& cur = in_x_[us(e)];
    const double a = sp.first_order ? sp.a : 0.0;
    if (valid_[us(e)] && cur.tau_s == sp.tau_s && (cur.first_order ? cur.a : 0.0) == a) return;
    element_columns(du_[us(e)], a, sp.tau_s, T_, X_.col(1 + 2 * e).data(), X_.col(2 + 2 * e).data());
    dirty_[us(1 + 2 * e)] = dirty_[us(2 + 2 * e)] = true;
    cur = sp;
    valid_[us(e)] = true;
  }

  // Parameters of the polish and of the covariance: per element [b0], b1, [a], [tau] (tau only without
  // a feed-through: with one it is a whole-sample search); then the offset.
  struct Layout {
    std::vector<int> b0, b1, a, tau;
    int offset = 0;
    int n = 0;
  };
  Layout layout(const std::vector<Spec>& s) const {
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

  Vec response(int e, double b0, double b1, double a, double tau) const {
    Vec p0(ix(n_)), p1(ix(n_));
    element_columns(du_[us(e)], a, tau, T_, p0.data(), p1.data());
    return b0 * p0 + b1 * p1;
  }

  // Residual and Jacobian of the model at theta (linear columns exact, poles and delays by central
  // differences, one-sided at a delay cell's edge).
  void jacobian(const std::vector<Spec>& s, const Layout& L, const Vec& th, Vec* r, Mat* J) const {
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

  double cost_at(const std::vector<Spec>& s, const Layout& L, const Vec& th) const {
    Vec r = X_.col(2 * m_ + 1) - Vec::Constant(ix(n_), th(L.offset));
    for (int e = 0; e < m_; ++e) {
      const Spec& sp = s[us(e)];
      r -= response(e, sp.has_b0 ? th(L.b0[us(e)]) : 0.0, th(L.b1[us(e)]),
                    sp.first_order ? th(L.a[us(e)]) : 0.0, L.tau[us(e)] >= 0 ? th(L.tau[us(e)]) : sp.tau_s);
    }
    return r.squaredNorm();
  }

  Vec theta_of(const std::vector<Spec>& s, const Layout& L, const Vec& beta) const {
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
  void polish(std::vector<Spec>& s) {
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

  FitResult finish(const std::vector<Spec>& s) {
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

std::string structure_name(const Spec& s) {
  if (s.first_order) return s.has_b0 ? "first order with zero" : "first order";
  return s.has_b0 ? "integrator-delay-zero" : "integrator-delay";
}

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

std::string join(const std::vector<std::string>& v, const std::string& sep) {
  std::string s;
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? sep : "") + v[i];
  return s;
}

// Refusal with every problem found, one per line.
[[noreturn]] void refuse(const std::string& source, const std::vector<std::string>& problems) {
  std::string msg = fmt::format("{}: cannot identify from this record:", source);
  for (const auto& p : problems) msg += "\n  - " + p;
  throw IdentifyError(msg);
}

std::string toml_double(double v) {
  std::string s = fmt::format("{}", v);
  if (s.find_first_of(".eEn") == std::string::npos) s += ".0";
  return s;
}
std::string toml_string(const std::string& s) {
  std::string o = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\')
      o += std::string("\\") + c;
    else if (static_cast<unsigned char>(c) < 0x20)
      o += fmt::format("\\u{:04x}", static_cast<unsigned>(c));
    else
      o += c;
  }
  return o + "\"";
}
std::string element_toml(const Element& e, bool with_gate) {
  std::string s = "{ ";
  if (with_gate) s += fmt::format("gate = {}, ", e.gate + 1);
  if (e.b0 != 0.0 || with_gate) s += fmt::format("b0 = {}, ", toml_double(e.b0));
  s += fmt::format("b1 = {}, a = {}, tau_s = {} }}", toml_double(e.b1), toml_double(e.a),
                   toml_double(e.tau_s));
  return s;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------

std::vector<double> simulate_element(const ZohElement& z, const std::vector<double>& u) {
  const long n = static_cast<long>(u.size());
  std::vector<double> x(us(n)), y(us(n));
  zoh_state(z, u.data(), n, x.data());
  const int m = z.ft_lag();
  for (long k = 0; k < n; ++k) y[us(k)] = z.c * x[us(k)] + (k - m >= 0 ? z.b0 * u[us(k - m)] : 0.0);
  return y;
}

// ---- the trace file ----

StepRecord parse_trace_csv(std::istream& in, const std::string& source, const PlantModel& site,
                           const std::string& controller) {
  auto split = [](const std::string& line) {
    std::vector<std::string> cells;
    std::string cell;
    std::stringstream ss(line);
    while (std::getline(ss, cell, ',')) cells.push_back(cell);
    if (!line.empty() && line.back() == ',') cells.emplace_back();
    return cells;
  };
  auto strip_cr = [](std::string& s) {
    if (!s.empty() && s.back() == '\r') s.pop_back();
  };
  std::string line;
  if (!std::getline(in, line)) throw TraceError(fmt::format("{}: empty file (no header)", source));
  strip_cr(line);
  const std::vector<std::string> head = split(line);
  if (head.size() < 2 || head[0] != "controller" || head[1] != "t_s")
    throw TraceError(
        fmt::format("{}: the header must start with 'controller,t_s' (acequia-sim's trace format), got '{}'",
                    source, line.substr(0, 80)));
  // Column numbers of "h{p}_m" and "u{g}_pos_m"; a number beyond the site is a mismatch.
  auto numbered = [](const std::string& s, const std::string& pre, const std::string& post) -> long {
    if (s.size() <= pre.size() + post.size() || s.compare(0, pre.size(), pre) != 0 ||
        s.compare(s.size() - post.size(), post.size(), post) != 0)
      return -1;
    const std::string mid = s.substr(pre.size(), s.size() - pre.size() - post.size());
    if (mid.empty() || mid.find_first_not_of("0123456789") != std::string::npos) return -1;
    long v = -1;
    const auto r = std::from_chars(mid.data(), mid.data() + mid.size(), v);
    return r.ec == std::errc() ? v : -1;
  };
  const int np = site.n_pools, ng = site.n_gates;
  std::vector<long> hcol(us(np), -1), ucol(us(ng), -1);
  std::vector<std::string> problems;
  for (std::size_t c = 2; c < head.size(); ++c) {
    if (const long p = numbered(head[c], "h", "_m"); p >= 1) {
      if (p > np)
        problems.push_back(fmt::format("column {} is the level of pool {}, but the site '{}' has {} pools",
                                       head[c], p, site.site_name, np));
      else
        hcol[us(p - 1)] = static_cast<long>(c);
    }
    if (const long g = numbered(head[c], "u", "_pos_m"); g >= 1) {
      if (g > ng)
        problems.push_back(fmt::format("column {} is the opening of gate {}, but the site '{}' has {} gates",
                                       head[c], g, site.site_name, ng));
      else
        ucol[us(g - 1)] = static_cast<long>(c);
    }
  }
  for (int p = 0; p < np; ++p)
    if (hcol[us(p)] < 0)
      problems.push_back(
          fmt::format("no column h{}_m (the level of pool {} '{}')", p + 1, p + 1, site.pools[us(p)].name));
  for (int g = 0; g < ng; ++g)
    if (ucol[us(g)] < 0)
      problems.push_back(fmt::format("no column u{}_pos_m (the opening of gate {} '{}')", g + 1, g + 1,
                                     site.gates[us(g)].name));
  if (!problems.empty())
    throw TraceError(fmt::format("{}: the trace does not match the site '{}':\n  - {}", source,
                                 site.site_name, join(problems, "\n  - ")));

  StepRecord r;
  r.source = source;
  r.controller = controller;
  r.level_m.assign(us(np), {});
  r.opening_m.assign(us(ng), {});
  for (int p = 0; p < np; ++p) r.level_names.push_back(head[us(hcol[us(p)])]);
  for (int g = 0; g < ng; ++g) r.opening_names.push_back(head[us(ucol[us(g)])]);
  std::vector<std::string> seen;
  long lineno = 1;
  auto number = [&](const std::string& cell, const std::string& col) {
    if (cell.empty()) return kNaN;  // a missing value: refused as NaN if it lies in the window
    char* end = nullptr;
    const double v = std::strtod(cell.c_str(), &end);
    if (end == cell.c_str() || *end != '\0')
      throw TraceError(fmt::format("{} line {}, column {}: '{}' is not a number", source, lineno, col, cell));
    return v;
  };
  while (std::getline(in, line)) {
    ++lineno;
    strip_cr(line);
    if (line.empty()) continue;
    const std::vector<std::string> cells = split(line);
    if (cells.size() != head.size())
      throw TraceError(
          fmt::format("{} line {}: {} cells, the header has {}", source, lineno, cells.size(), head.size()));
    if (std::find(seen.begin(), seen.end(), cells[0]) == seen.end()) seen.push_back(cells[0]);
    if (r.controller.empty()) r.controller = cells[0];
    if (cells[0] != r.controller) continue;
    r.t_s.push_back(number(cells[1], "t_s"));
    for (int p = 0; p < np; ++p)
      r.level_m[us(p)].push_back(number(cells[us(hcol[us(p)])], head[us(hcol[us(p)])]));
    for (int g = 0; g < ng; ++g)
      r.opening_m[us(g)].push_back(number(cells[us(ucol[us(g)])], head[us(ucol[us(g)])]));
    r.line.push_back(lineno);
  }
  if (seen.empty()) throw TraceError(fmt::format("{}: no data rows", source));
  if (r.t_s.empty())
    throw TraceError(fmt::format("{}: no rows for controller '{}' (the trace has: {})", source, r.controller,
                                 join(seen, ", ")));
  return r;
}

StepRecord read_trace_csv(const std::string& path, const PlantModel& site, const std::string& controller) {
  std::ifstream f(path);
  if (!f) throw TraceError(fmt::format("{}: cannot open file", path));
  return parse_trace_csv(f, path, site, controller);
}

// ---- identification ----

Identification identify(const PlantModel& site, const StepRecord& rec, const IdentifyOptions& opt) {
  const auto clock0 = std::chrono::steady_clock::now();
  const int np = site.n_pools, ng = site.n_gates;
  const std::string src =
      (rec.source.empty() ? std::string("record") : rec.source) +
      (rec.controller.empty() ? std::string() : fmt::format(" (controller '{}')", rec.controller));
  if (static_cast<int>(rec.level_m.size()) != np || static_cast<int>(rec.opening_m.size()) != ng)
    throw IdentifyError(
        fmt::format("{}: the record has {} level and {} opening series, the site '{}' has {} "
                    "pools and {} gates",
                    src, rec.level_m.size(), rec.opening_m.size(), site.site_name, np, ng));
  const long n_all = static_cast<long>(rec.t_s.size());
  for (const auto& v : rec.level_m)
    if (static_cast<long>(v.size()) != n_all) throw IdentifyError(src + ": series of unequal length");
  for (const auto& v : rec.opening_m)
    if (static_cast<long>(v.size()) != n_all) throw IdentifyError(src + ": series of unequal length");
  auto line = [&](long k) { return rec.line.empty() ? k + 2 : rec.line[us(k)]; };
  auto lname = [&](int p) {
    return p < static_cast<int>(rec.level_names.size()) ? rec.level_names[us(p)]
                                                        : fmt::format("h{}_m", p + 1);
  };
  auto uname = [&](int g) {
    return g < static_cast<int>(rec.opening_names.size()) ? rec.opening_names[us(g)]
                                                          : fmt::format("u{}_pos_m", g + 1);
  };
  if (n_all < 3) refuse(src, {fmt::format("only {} samples", n_all)});
  if (!(opt.feedthrough_delay_fraction > 0.0 && opt.feedthrough_delay_fraction <= 1.0))
    throw IdentifyError(
        fmt::format("feed-through delay fraction must be in (0, 1], got {}", opt.feedthrough_delay_fraction));

  // Time axis: finite, strictly increasing, uniform (within the 0.1 s of acequia-sim's printed times).
  for (long k = 0; k < n_all; ++k)
    if (!std::isfinite(rec.t_s[us(k)]))
      refuse(src, {fmt::format("line {}: t_s is {}", line(k), rec.t_s[us(k)])});
  std::vector<double> dts;
  for (long k = 1; k < n_all; ++k) {
    const double dt = rec.t_s[us(k)] - rec.t_s[us(k - 1)];
    if (!(dt > 0.0))
      refuse(src, {fmt::format("time does not increase at line {}: t_s = {} after {} on line {}", line(k),
                               rec.t_s[us(k)], rec.t_s[us(k - 1)], line(k - 1))});
    dts.push_back(dt);
  }
  const double T0 = median(dts);
  const double tol = std::min(0.3 * T0, std::max(1e-3 * T0, 0.051));
  for (long k = 1; k < n_all; ++k)
    if (std::abs(dts[us(k - 1)] - T0) > tol)
      refuse(src,
             {fmt::format("non-uniform time at line {}: step {} s from t_s = {} to {}, the record's period "
                          "is {} s (a missing, repeated or late sample?)",
                          line(k), dts[us(k - 1)], rec.t_s[us(k - 1)], rec.t_s[us(k)], T0)});
  const double T = (rec.t_s.back() - rec.t_s.front()) / static_cast<double>(n_all - 1);
  for (long k = 0; k < n_all; ++k)
    if (std::abs(rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T) > tol)
      refuse(src, {fmt::format("non-uniform time at line {}: t_s = {} is off the record's {} s grid by {} s",
                               line(k), rec.t_s[us(k)], T,
                               rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T)});

  // Window.
  long k0 = 0, k1 = n_all - 1;
  while (k0 < n_all && rec.t_s[us(k0)] < opt.window_t0_s - 1e-9) ++k0;
  while (k1 >= 0 && rec.t_s[us(k1)] > opt.window_t1_s + 1e-9) --k1;
  if (k1 - k0 + 1 < 2)
    refuse(src, {fmt::format("the window {}:{} s holds no samples of the record (t_s = {} .. {} s)",
                             opt.window_t0_s, opt.window_t1_s, rec.t_s.front(), rec.t_s.back())});
  const long n = k1 - k0 + 1;
  const double t0 = rec.t_s[us(k0)], t1 = rec.t_s[us(k1)];

  // Which gates act on which pool.
  std::vector<std::vector<int>> pg = opt.pool_gates;
  if (pg.empty()) {
    pg.assign(us(np), {});
    for (int p = 0; p < np; ++p)
      for (int i = 0; i < site.pools[us(p)].n_elements; ++i)
        pg[us(p)].push_back(site.pools[us(p)].elements[us(i)].gate);
  }
  {
    std::vector<std::string> bad;
    if (static_cast<int>(pg.size()) != np)
      bad.push_back(fmt::format("the gate assignment lists {} pools, the site has {}", pg.size(), np));
    std::vector<bool> used(us(ng), false);
    for (std::size_t p = 0; p < pg.size() && static_cast<int>(p) < np; ++p) {
      if (pg[p].empty() || static_cast<int>(pg[p].size()) > kMaxElementsPerPool)
        bad.push_back(fmt::format("pool {}: needs 1..{} gates acting on it, got {}", p + 1,
                                  kMaxElementsPerPool, pg[p].size()));
      for (std::size_t i = 0; i < pg[p].size(); ++i) {
        const int g = pg[p][i];
        if (g < 0 || g >= ng) {
          bad.push_back(fmt::format("pool {}: gate {} does not exist (the site has {})", p + 1, g + 1, ng));
          continue;
        }
        if (std::count(pg[p].begin(), pg[p].begin() + static_cast<std::ptrdiff_t>(i), g) >= 2)
          bad.push_back(
              fmt::format("pool {}: gate {} listed three times (twice: a second time scale)", p + 1, g + 1));
        used[us(g)] = true;
      }
    }
    for (int g = 0; g < ng && bad.empty(); ++g)
      if (!used[us(g)])
        bad.push_back(fmt::format("gate {} acts on no pool (the site file would be refused)", g + 1));
    if (!bad.empty()) refuse(src, bad);
  }

  // Data: NaN rows, length, excitation.
  std::vector<std::string> problems;
  {
    long nan_rows = 0;
    for (long k = k0; k <= k1; ++k) {
      std::vector<std::string> cols;
      for (int p = 0; p < np; ++p)
        if (!std::isfinite(rec.level_m[us(p)][us(k)])) cols.push_back(lname(p));
      for (int g = 0; g < ng; ++g)
        if (!std::isfinite(rec.opening_m[us(g)][us(k)])) cols.push_back(uname(g));
      if (cols.empty()) continue;
      if (++nan_rows <= 5)
        problems.push_back(fmt::format("line {} (t_s = {}): {} {} NaN or missing", line(k), rec.t_s[us(k)],
                                       join(cols, ", "), cols.size() == 1 ? "is" : "are"));
    }
    if (nan_rows > 5) problems.push_back(fmt::format("... {} rows with NaN in the window in all", nan_rows));
    if (nan_rows > 0) problems.push_back("choose a --window that avoids them, or repair the record");
    if (!problems.empty()) refuse(src, problems);
  }
  const double dur = t1 - t0;
  if (dur < opt.min_record_s || n < opt.min_samples)
    refuse(src,
           {fmt::format("the record is too short: the window {} .. {} s is {} s ({} samples), identification "
                        "needs at least {} s and {} samples",
                        t0, t1, dur, n, opt.min_record_s, opt.min_samples)});

  std::vector<Vec> du(us(ng));
  std::vector<double> move(us(ng)), first_move(us(ng), kNaN), noise(us(ng));
  std::vector<bool> gate_used(us(ng), false);
  for (const auto& v : pg)
    for (int g : v) gate_used[us(g)] = true;
  for (int g = 0; g < ng; ++g) {
    Vec d(ix(n));
    const double u0 = rec.opening_m[us(g)][us(k0)];
    for (long k = 0; k < n; ++k) d(ix(k)) = rec.opening_m[us(g)][us(k0 + k)] - u0;
    // Sample noise of the opening: the robust spread of first differences (steps are rare).
    std::vector<double> diffs;
    for (long k = 1; k < n; ++k) diffs.push_back(std::abs(d(ix(k)) - d(ix(k - 1))));
    noise[us(g)] = 1.4826 * median(diffs) / std::sqrt(2.0);
    move[us(g)] = d.cwiseAbs().maxCoeff();
    for (long k = 0; k < n; ++k)
      if (std::abs(d(ix(k))) > 0.25 * move[us(g)] && move[us(g)] > 0.0) {
        first_move[us(g)] = rec.t_s[us(k0 + k)];
        break;
      }
    du[us(g)] = d;
    if (opt.input_hold == InputHold::kIntervalMean)
      for (long k = 0; k + 1 < n; ++k) du[us(g)](ix(k)) = 0.5 * (d(ix(k)) + d(ix(k + 1)));
    const double need = std::max(opt.min_gate_move_m, opt.gate_noise_ratio * noise[us(g)]);
    if (gate_used[us(g)] && !(move[us(g)] >= need)) {
      std::vector<std::string> els;
      for (int p = 0; p < np; ++p)
        for (int gg : pg[us(p)])
          if (gg == g) els.push_back(element_name(p, g));
      problems.push_back(
          fmt::format("gate {} ('{}', column {}) moves at most {:.4g} m in the window {} .. {} s (needs >= "
                      "{:.4g} m: {} m and "
                      "{}x its sample noise {:.2g} m): the step test does not excite {}",
                      g + 1, site.gates[us(g)].name, uname(g), move[us(g)], t0, t1, need, opt.min_gate_move_m,
                      opt.gate_noise_ratio, noise[us(g)], join(els, ", ")));
    }
  }
  if (!problems.empty()) refuse(src, problems);

  Identification id;
  id.source = src;
  id.controller = rec.controller;
  id.period_s = T;
  id.t0_s = t0;
  id.t1_s = t1;
  id.n_samples = n;
  id.options = opt;
  id.model = site;

  // Pole range: from a time constant of 20 windows (indistinguishable from an integrator) to 2 samples.
  const double a_lo = 0.05 / dur, a_hi = 0.5 / T;
  // A delay must leave at least half of what follows its gate's first move to show the response.
  const auto delay_bound = [&](int g) {
    return std::max(2.0 * T, std::min(opt.max_delay_s, 0.5 * (t1 - first_move[us(g)])));
  };
  for (int p = 0; p < np; ++p) {
    // A gate listed twice for the pool: its second element is fitted after the others (below).
    std::vector<int> gates, second;
    for (int g : pg[us(p)])
      (std::find(gates.begin(), gates.end(), g) == gates.end() ? gates : second).push_back(g);
    int m = static_cast<int>(gates.size());
    Vec y(ix(n));
    const double y0 = rec.level_m[us(p)][us(k0)];
    for (long k = 0; k < n; ++k) y(ix(k)) = rec.level_m[us(p)][us(k0 + k)] - y0;
    std::vector<Vec> dup;
    std::vector<double> tau_hi;
    for (int g : gates) {
      dup.push_back(du[us(g)]);
      tau_hi.push_back(delay_bound(g));
    }
    PoolFitter fitter(y, dup, T, a_lo, a_hi, tau_hi, opt.feedthrough_delay_fraction);
    std::vector<Spec> specs(us(m));
    for (int e = 0; e < m; ++e) {
      specs[us(e)].gate = gates[us(e)];
      specs[us(e)].tau_s = opt.feedthrough_delay_fraction * T;
      specs[us(e)].first_order = opt.structure == StructureChoice::kFirstOrder;
      specs[us(e)].a = std::sqrt(a_lo * a_hi);
    }
    FitResult cur = fitter.fit(specs, true);
    std::vector<double> rms_int(us(m), kNaN), rms_fo(us(m), kNaN);
    std::vector<std::string> why(us(m));
    for (int e = 0; e < m; ++e) {
      if (opt.structure == StructureChoice::kIntegrator) {
        rms_int[us(e)] = cur.rms();
        why[us(e)] = "forced (structure = integrator)";
      } else if (opt.structure == StructureChoice::kFirstOrder) {
        rms_fo[us(e)] = cur.rms();
        why[us(e)] = "forced (structure = first-order)";
      }
    }
    // Greedy forward selection: each round tries every remaining integrator as first order and keeps
    // the best one if it is clearly better (criterion in IdentifyOptions).
    if (opt.structure == StructureChoice::kAuto) {
      std::vector<bool> decided(us(m), false);
      for (int round = 0; round < m; ++round) {
        int best_e = -1;
        FitResult best;
        for (int e = 0; e < m; ++e) {
          if (cur.specs[us(e)].first_order) continue;
          std::vector<Spec> trial = cur.specs;
          trial[us(e)].first_order = true;
          fitter.grid_pole_delay(trial, e);
          FitResult fr = fitter.fit(trial, false);
          rms_int[us(e)] = cur.rms();
          rms_fo[us(e)] = fr.rms();
          if (best_e < 0 || fr.bic() < best.bic()) best_e = e, best = std::move(fr);
        }
        if (best_e < 0) break;
        const double gain = 1.0 - best.rms() / cur.rms();
        const double dbic = best.bic() - cur.bic();
        const bool take = gain >= opt.min_rms_gain && dbic <= -opt.min_bic_gain;
        const std::string stats = fmt::format(
            "residual RMS {:.4g} mm as integrator, {:.4g} mm as first order ({:+.2f} %, needs <= {:+.2f} %), "
            "BIC "
            "{:+.1f} (needs <= {:+.1f})",
            1e3 * cur.rms(), 1e3 * best.rms(), -100.0 * gain, -100.0 * opt.min_rms_gain, dbic,
            -opt.min_bic_gain);
        if (!take) {
          // No remaining element is clearly better as first order.
          for (int e = 0; e < m; ++e)
            if (!cur.specs[us(e)].first_order && !decided[us(e)]) {
              const double ge = 1.0 - rms_fo[us(e)] / rms_int[us(e)];
              why[us(e)] = e == best_e ? "first order is not clearly better: " + stats
                                       : fmt::format(
                                             "first order is not clearly better: residual RMS "
                                             "{:.4g} -> {:.4g} mm ({:+.2f} %)",
                                             1e3 * rms_int[us(e)], 1e3 * rms_fo[us(e)], -100.0 * ge);
            }
          break;
        }
        why[us(best_e)] = "first order is clearly better: " + stats;
        decided[us(best_e)] = true;
        cur = std::move(best);
      }
    }
    // An integrator whose zero lies in the right half plane (b0 and b1 of opposite signs: the level
    // jumps one way, then ramps the other) is no pool's own answer: its ramp holds a slower mode of
    // another path (on the hydraulic canal G12's slow recovery as pool 2 refills), and its pole at
    // z = 1 with a tiny b1 is nearly uncontrollable, which the designer cannot place. Such an element
    // is taken as first order with its zero in the left half plane (the fast answer the controller
    // needs), fitted from the grid without the integrator's start; kept only if none is found.
    if (opt.structure == StructureChoice::kAuto) {
      for (int e = 0; e < m; ++e) {
        const Spec& sp = cur.specs[us(e)];
        if (sp.first_order || !sp.has_b0 || !(cur.b0[us(e)] * cur.b1[us(e)] < 0.0)) continue;
        std::vector<Spec> trial = cur.specs;
        trial[us(e)].first_order = true;
        fitter.grid_pole_delay(trial, e, false);
        FitResult fr = fitter.fit(trial, false);
        const bool lhp = !(fr.b0[us(e)] * fr.b1[us(e)] < 0.0);
        const std::string stats = fmt::format(
            "residual RMS {:.4g} mm as integrator with zero at s = {:+.3g}, {:.4g} mm as first order",
            1e3 * cur.rms(), -cur.b1[us(e)] / cur.b0[us(e)], 1e3 * fr.rms());
        if (lhp) {
          why[us(e)] = "first order: the integrator's zero is in the right half plane (" + stats + ")";
          rms_int[us(e)] = cur.rms();
          rms_fo[us(e)] = fr.rms();
          cur = std::move(fr);
        } else {
          why[us(e)] +=
              "; its zero is in the right half plane and no first order with a left one was found (" + stats +
              ")";
        }
      }
    }
    // Simplify: drop b0 where the fit does not get worse for it by BIC.
    if (opt.prune_b0) {
      for (int round = 0; round < m; ++round) {
        int best_e = -1;
        FitResult best;
        for (int e = 0; e < m; ++e) {
          if (!cur.specs[us(e)].has_b0) continue;
          // Tried whatever its standard error: with a slow pole b0 makes a zero that trades against the
          // delay ((Tz s + 1) e^{-tau s} ~ e^{-(tau - Tz) s}), which the Jacobian at fixed delay misses.
          std::vector<Spec> trial = cur.specs;
          trial[us(e)].has_b0 = false;
          FitResult fr = fitter.fit(trial, false);
          if (best_e < 0 || fr.bic() < best.bic()) best_e = e, best = std::move(fr);
        }
        if (best_e < 0) break;
        const double dbic = best.bic() - cur.bic();
        if (!(dbic < 0.0)) break;
        why[us(best_e)] += fmt::format(
            "; b0 dropped: the fit is as good without it (BIC {:+.1f} with one parameter "
            "fewer; b0 was {:.3g})",
            dbic, cur.b0[us(best_e)]);
        cur = std::move(best);
      }
    }

    // Second time scales. A level that answers a gate through another pool (pool 1 refilling as pool 2
    // does, a wave's front and its slow tail) has two time scales, and one pole per element keeps the
    // tail out of the model: the loop then removes it as a disturbance, over minutes. A gate listed
    // twice gets a second element, first order without feed-through (a feed-through is the first
    // element's), fitted jointly with all the others from a grid for its pole and delay; it is kept
    // only if it is clearly better by the criterion of IdentifyOptions, as a first order is against an
    // integrator.
    long evals_extra = 0;
    if (!second.empty()) {
      std::vector<Vec> dup2 = dup;
      std::vector<double> tau_hi2 = tau_hi;
      for (int g : second) {
        dup2.push_back(du[us(g)]);
        tau_hi2.push_back(delay_bound(g));
      }
      PoolFitter f2(y, dup2, T, a_lo, a_hi, tau_hi2, opt.feedthrough_delay_fraction);
      std::vector<Spec> s2 = cur.specs;
      for (int g : second) {
        Spec sp;
        sp.gate = g;
        sp.first_order = true;
        sp.has_b0 = false;
        sp.a = std::sqrt(a_lo * a_hi);
        sp.tau_s = opt.feedthrough_delay_fraction * T;
        s2.push_back(sp);
      }
      for (int e = m; e < static_cast<int>(s2.size()); ++e) f2.grid_pole_delay(s2, e);
      FitResult fr = f2.fit(s2, false);
      evals_extra = f2.evaluations();
      const double gain = 1.0 - fr.rms() / cur.rms();
      const double dbic = fr.bic() - cur.bic();
      const bool take = std::isfinite(fr.rss) && gain >= opt.min_rms_gain && dbic <= -opt.min_bic_gain;
      const std::string stats = fmt::format(
          "residual RMS {:.4g} mm with one element per gate, {:.4g} mm with the second time scale "
          "({:+.2f} %, needs <= {:+.2f} %), BIC {:+.1f} (needs <= {:+.1f})",
          1e3 * cur.rms(), 1e3 * fr.rms(), -100.0 * gain, -100.0 * opt.min_rms_gain, dbic, -opt.min_bic_gain);
      if (!take)
        problems.push_back(fmt::format(
            "pool {}: a second element of gate {} does not improve the fit clearly ({}): list the gate once",
            p + 1, second.size() == 1 ? std::to_string(second[0] + 1) : std::string("s listed twice"),
            stats));
      for (std::size_t i = 0; i < second.size(); ++i) {
        rms_int.push_back(kNaN);
        rms_fo.push_back(fr.rms());
        why.push_back("second time scale of gate " + std::to_string(second[i] + 1) + ": " + stats);
      }
      cur = std::move(fr);
      m = static_cast<int>(cur.specs.size());
    }

    PoolFit pf;
    pf.pool = p;
    pf.offset_m = cur.offset;
    pf.se_offset_m = cur.se_offset;
    pf.rms_m = cur.rms();
    const double mean = y.mean();
    const double sst = (y.array() - mean).square().sum();
    pf.r2 = sst > 0.0 ? 1.0 - cur.rss / sst : kNaN;
    pf.evaluations = fitter.evaluations() + evals_extra;
    Pool& mp = id.model.pools[us(p)];
    mp.n_elements = m;
    for (int e = 0; e < m; ++e) {
      const Spec& sp = cur.specs[us(e)];
      ElementFit ef;
      ef.element = Element{sp.gate, cur.b0[us(e)], cur.b1[us(e)], sp.first_order ? sp.a : 0.0, sp.tau_s};
      ef.has_b0 = sp.has_b0;
      ef.se_b0 = cur.se_b0[us(e)];
      ef.se_b1 = cur.se_b1[us(e)];
      ef.se_a = cur.se_a[us(e)];
      ef.se_tau_s = cur.se_tau[us(e)];
      ef.gate_move_m = move[us(sp.gate)];
      ef.gate_first_move_s = first_move[us(sp.gate)];
      ef.response_peak_m = cur.response[us(e)].cwiseAbs().maxCoeff();
      ef.rms_integrator_m = rms_int[us(e)];
      ef.rms_first_order_m = rms_fo[us(e)];
      ef.structure = structure_name(sp);
      ef.reason = why[us(e)];
      mp.elements[us(e)] = ef.element;
      pf.elements.push_back(ef);
    }
    id.pools.push_back(pf);
  }

  // After the fit: each element must stand out of the noise, and the window must hold its response.
  for (const auto& pf : id.pools)
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      const std::string nm = fmt::format(
          "{} (gate {} on pool {})",
          element_label(pf.pool, pf.elements, i, [](const ElementFit& f) { return f.element.gate; }),
          e.gate + 1, pf.pool + 1);
      if (ef.response_peak_m < opt.min_response_snr * pf.rms_m)
        problems.push_back(fmt::format(
            "{}: its response peaks at {:.3g} mm, under {}x the residual RMS {:.3g} mm: the step "
            "test does not excite it enough to identify it (or gate {} does not act on pool {})",
            nm, 1e3 * ef.response_peak_m, opt.min_response_snr, 1e3 * pf.rms_m, e.gate + 1, pf.pool + 1));
      // Time constant: the pole's if the window shows it, else (an integrator, or a pole slower than the
      // window, which acts as one) the time the ramp needs to match the immediate step, |b0/b1|.
      // An integrator whose ramp is slow against its jump (|b0/b1| long: a near-static element, as a
      // hydraulic pool's fast answer to its downstream gate is) need not be followed that long: it is
      // enough that the ramp grows out of the noise, to min_response_snr residual RMS.
      const bool pole_seen = e.a > 0.0 && 1.0 / e.a <= t1 - t0;
      double need = e.tau_s;
      if (pole_seen) {
        need += opt.settle_time_constants / e.a;
      } else if (e.b1 != 0.0) {
        const double t_jump = opt.settle_time_constants * std::abs(e.b0 / e.b1);
        const double t_seen = opt.min_response_snr * pf.rms_m / (std::abs(e.b1) * ef.gate_move_m);
        need += std::min(t_jump, t_seen);
      }
      const double tc = (need - e.tau_s) / opt.settle_time_constants;
      const double have = t1 - ef.gate_first_move_s;
      if (have < need)
        problems.push_back(
            fmt::format("the record is too short for {}: it needs tau + {} time constants = {:.0f} + {} x "
                        "{:.0f} = {:.0f} s after "
                        "gate {} first moves (t = {} s), the window ends {:.0f} s later",
                        nm, opt.settle_time_constants, e.tau_s, opt.settle_time_constants, tc, need,
                        e.gate + 1, ef.gate_first_move_s, have));
    }
  if (!problems.empty()) refuse(src, problems);
  id.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - clock0).count();
  return id;
}

// ---- checking a model against a record ----

ModelCheck check_model(const PlantModel& model, const StepRecord& rec, const IdentifyOptions& opt) {
  const int np = model.n_pools, ng = model.n_gates;
  const std::string src = rec.source.empty() ? std::string("record") : rec.source;
  if (static_cast<int>(rec.level_m.size()) != np || static_cast<int>(rec.opening_m.size()) != ng)
    throw IdentifyError(
        fmt::format("{}: {} level and {} opening series, the model '{}' has {} pools and {} gates", src,
                    rec.level_m.size(), rec.opening_m.size(), model.site_name, np, ng));
  const long n_all = static_cast<long>(rec.t_s.size());
  if (n_all < 3) throw IdentifyError(fmt::format("{}: only {} samples", src, n_all));
  const double T = (rec.t_s.back() - rec.t_s.front()) / static_cast<double>(n_all - 1);
  for (long k = 0; k < n_all; ++k)
    if (!(std::abs(rec.t_s[us(k)] - rec.t_s.front() - static_cast<double>(k) * T) <=
          std::max(0.051, 1e-3 * T)))
      throw IdentifyError(fmt::format("{}: non-uniform time at sample {} (t_s = {}), period {} s", src, k,
                                      rec.t_s[us(k)], T));
  long k0 = 0, k1 = n_all - 1;
  while (k0 < n_all && rec.t_s[us(k0)] < opt.window_t0_s - 1e-9) ++k0;
  while (k1 >= 0 && rec.t_s[us(k1)] > opt.window_t1_s + 1e-9) --k1;
  if (k1 - k0 + 1 < 3) throw IdentifyError(fmt::format("{}: the window holds fewer than 3 samples", src));
  const long n = k1 - k0 + 1;
  for (long k = k0; k <= k1; ++k) {
    for (int p = 0; p < np; ++p)
      if (!std::isfinite(rec.level_m[us(p)][us(k)]))
        throw IdentifyError(
            fmt::format("{}: t_s = {}: the level of pool {} is NaN or missing", src, rec.t_s[us(k)], p + 1));
    for (int g = 0; g < ng; ++g)
      if (!std::isfinite(rec.opening_m[us(g)][us(k)]))
        throw IdentifyError(fmt::format("{}: t_s = {}: the opening of gate {} is NaN or missing", src,
                                        rec.t_s[us(k)], g + 1));
  }
  // Inputs as deviations from the window's start; rest ends when a gate first moves by 0.1 mm.
  std::vector<std::vector<double>> du(us(ng), std::vector<double>(us(n)));
  long rest = n;
  for (int g = 0; g < ng; ++g) {
    const double u0 = rec.opening_m[us(g)][us(k0)];
    for (long k = 0; k < n; ++k) {
      du[us(g)][us(k)] = rec.opening_m[us(g)][us(k0 + k)] - u0;
      if (std::abs(du[us(g)][us(k)]) > 1e-4) rest = std::min(rest, k);
    }
    if (opt.input_hold == InputHold::kIntervalMean)
      for (long k = 0; k + 1 < n; ++k)
        du[us(g)][us(k)] = 0.5 * (du[us(g)][us(k)] + rec.opening_m[us(g)][us(k0 + k + 1)] - u0);
  }
  if (rest == n) throw IdentifyError(fmt::format("{}: no gate moves in the window: nothing to check", src));
  ModelCheck c;
  c.source = src;
  c.period_s = T;
  c.t0_s = rec.t_s[us(k0)];
  c.t1_s = rec.t_s[us(k1)];
  c.n_samples = n;
  c.rest_samples = std::max(rest, 1L);
  for (int p = 0; p < np; ++p) {
    const Pool& pl = model.pools[us(p)];
    std::vector<double> sim(us(n), 0.0);
    for (int i = 0; i < pl.n_elements; ++i) {
      const Element& e = pl.elements[us(i)];
      const std::vector<double> y = simulate_element(discretize(e, T), du[us(e.gate)]);
      for (long k = 0; k < n; ++k) sim[us(k)] += y[us(k)];
    }
    double y0 = 0.0;
    for (long k = 0; k < c.rest_samples; ++k) y0 += rec.level_m[us(p)][us(k0 + k)];
    y0 /= static_cast<double>(c.rest_samples);
    double mean = 0.0;
    for (long k = 0; k < n; ++k) mean += rec.level_m[us(p)][us(k0 + k)] - y0;
    mean /= static_cast<double>(n);
    PoolCheck pc;
    pc.pool = p;
    double sse = 0.0, sst = 0.0;
    for (long k = 0; k < n; ++k) {
      const double y = rec.level_m[us(p)][us(k0 + k)] - y0;
      const double r = y - sim[us(k)];
      sse += r * r;
      sst += (y - mean) * (y - mean);
      pc.max_abs_m = std::max(pc.max_abs_m, std::abs(r));
    }
    pc.r2 = sst > 0.0 ? 1.0 - sse / sst : kNaN;
    pc.rms_m = std::sqrt(sse / static_cast<double>(n));
    pc.response_rms_m = std::sqrt(sst / static_cast<double>(n));
    c.pools.push_back(pc);
  }
  return c;
}

std::string format_check(const ModelCheck& c, const PlantModel& model) {
  std::string s = fmt::format(
      "Check of model '{}' against {}: window {} .. {} s, {} samples at {} s, rest level from the first {} "
      "samples\n",
      model.site_name, c.source, c.t0_s, c.t1_s, c.n_samples, c.period_s, c.rest_samples);
  for (const auto& pc : c.pools)
    s += fmt::format(
        "  pool {} '{}': R^2 = {:.6f}, residual RMS {:.4g} mm, max |residual| {:.4g} mm "
        "(response RMS {:.4g} mm)\n",
        pc.pool + 1, model.pools[us(pc.pool)].name, pc.r2, 1e3 * pc.rms_m, 1e3 * pc.max_abs_m,
        1e3 * pc.response_rms_m);
  return s;
}

// ---- output ----

std::string transfer_function_text(const Element& e) {
  auto delay = [&] { return e.tau_s > 0.0 ? fmt::format(" e^-{:.4g}s", e.tau_s) : std::string(); };
  auto plus = [](double v) { return v >= 0.0 ? fmt::format("+ {:.4g}", v) : fmt::format("- {:.4g}", -v); };
  if (e.a == 0.0) {
    if (e.b0 == 0.0) return fmt::format("{:.4g}/s{}", e.b1, delay());
    return fmt::format("{:.4g} (s {})/s{}", e.b0, plus(e.b1 / e.b0), delay());
  }
  const double k = e.b1 / e.a, tp = 1.0 / e.a;
  if (e.b0 == 0.0) return fmt::format("{:.4g}/({:.4g} s + 1){}", k, tp, delay());
  if (e.b1 == 0.0) return fmt::format("{:.4g} s/(s + {:.4g}){}", e.b0, e.a, delay());
  return fmt::format("{:.4g} ({:.4g} s + 1)/({:.4g} s + 1){}  [= {:.4g} (s {})/(s + {:.4g})]", k, e.b0 / e.b1,
                     tp, delay(), e.b0, plus(e.b1 / e.b0), e.a);
}

std::string format_report(const Identification& id, const PlantModel& site) {
  const IdentifyOptions& o = id.options;
  std::string s;
  s += fmt::format("Identification of site '{}' from {} (controller '{}')\n", site.site_name, id.source,
                   id.controller);
  s += fmt::format("  window {} .. {} s: {} samples at {} s; deviations from the window's first sample\n",
                   id.t0_s, id.t1_s, id.n_samples, id.period_s);
  s += fmt::format(
      "  model per pool: y = sum_e (b0 s + b1)/(s + a) e^(-tau s) u_e + offset, least squares on the exact "
      "ZOH\n"
      "  simulation at the record's period, openings held at {}; standard errors from the\n"
      "  Jacobian at the optimum (sigma^2 (J'J)^-1)\n"
      "  delays: without b0 searched on a half-sample grid and refined continuously; with b0 only the whole\n"
      "  samples are identifiable (a fraction theta of a sample trades exactly against b0: the samples fix\n"
      "  b0 + c gamma2(theta), c = b1 - a b0), so they are searched by whole samples and reported at {} of\n"
      "  their cell ('cell'), and b0's standard error includes |c| T / sqrt(12) for it\n",
      o.input_hold == InputHold::kIntervalMean ? "their mean over the period ((u_k + u_k+1)/2)"
                                               : "the sample u_k",
      o.feedthrough_delay_fraction);
  switch (o.structure) {
    case StructureChoice::kAuto:
      s += fmt::format(
          "  structure: integrator unless first order (a > 0) lowers the pool's residual RMS by >= {} % and "
          "its BIC "
          "by >= {} (n ln(RSS/n) + p ln n); {}\n",
          100.0 * o.min_rms_gain, o.min_bic_gain,
          o.prune_b0 ? "b0 dropped where BIC does not get worse without it" : "b0 always kept");
      break;
    case StructureChoice::kIntegrator:
      s += "  structure: integrator forced\n";
      break;
    case StructureChoice::kFirstOrder:
      s += "  structure: first order forced\n";
      break;
  }
  s += fmt::format("  fit time {:.2f} s\n", id.seconds);
  for (const auto& pf : id.pools) {
    const Pool& pl = site.pools[us(pf.pool)];
    s += fmt::format(
        "\npool {} '{}': residual RMS {:.4g} mm, R^2 = {:.6f}, offset {:.4g} +- {:.2g} mm, {} LS solves\n",
        pf.pool + 1, pl.name, 1e3 * pf.rms_m, pf.r2, 1e3 * pf.offset_m, 1e3 * pf.se_offset_m, pf.evaluations);
    s += fmt::format("  {:<6} {:>4}  {:>24}  {:>24}  {:>24}  {:>18}\n", "elem", "gate", "b0 [m/m]",
                     "b1 [m/(m s)]", "a [1/s]", "tau [s]");
    const auto gate_of = [](const ElementFit& f) { return f.element.gate; };
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      auto pm = [](double v, double se, bool fixed) {
        return fixed ? fmt::format("{:.6g} (fixed)", v) : fmt::format("{:.6g} +- {:.2g}", v, se);
      };
      s += fmt::format(
          "  {:<6} {:>4}  {:>24}  {:>24}  {:>24}  {:>18}\n", element_label(pf.pool, pf.elements, i, gate_of),
          e.gate + 1, pm(e.b0, ef.se_b0, !ef.has_b0), pm(e.b1, ef.se_b1, false), pm(e.a, ef.se_a, e.a == 0.0),
          std::isnan(ef.se_tau_s) ? fmt::format("{:.4g} (cell)", e.tau_s)
                                  : fmt::format("{:.4f} +- {:.2g}", e.tau_s, ef.se_tau_s));
    }
    for (std::size_t i = 0; i < pf.elements.size(); ++i) {
      const ElementFit& ef = pf.elements[i];
      const Element& e = ef.element;
      s += fmt::format("  {} = {}\n", element_label(pf.pool, pf.elements, i, gate_of),
                       transfer_function_text(e));
      s += fmt::format("      {}: {}\n", ef.structure, ef.reason);
      s += fmt::format("      gate {} moved {:.4g} m from t = {} s; response peak {:.4g} mm\n", e.gate + 1,
                       ef.gate_move_m, ef.gate_first_move_s, 1e3 * ef.response_peak_m);
    }
  }
  return s;
}

std::string site_toml(const PlantModel& m, const std::string& description, const std::string& header) {
  std::string s;
  std::stringstream hs(header);
  for (std::string l; std::getline(hs, l);) s += l.empty() ? "#\n" : "# " + l + "\n";
  s += fmt::format("\n[site]\nname = {}\ndescription = {}\n", toml_string(m.site_name),
                   toml_string(description));
  for (int g = 0; g < m.n_gates; ++g) {
    const Gate& gt = m.gates[us(g)];
    s += fmt::format(
        "\n[[gates]]\nname = {}\nopening_op_m = {}\nmin_opening_m = {}\nmax_opening_m = {}\nmax_rate_m_s = "
        "{}\n",
        toml_string(gt.name), toml_double(gt.opening_op_m), toml_double(gt.min_opening_m),
        toml_double(gt.max_opening_m), toml_double(gt.max_rate_m_s));
  }
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pl = m.pools[us(p)];
    s += fmt::format("\n[[pools]]\nname = {}\nlevel_op_m = {}\nsensor_min_m = {}\nsensor_max_m = {}\n",
                     toml_string(pl.name), toml_double(pl.level_op_m), toml_double(pl.sensor_min_m),
                     toml_double(pl.sensor_max_m));
    // The sensor as the site declares it: the supervision's allowances and a noise-designed observer
    // follow it, so a site deployed from this file must not lose it (0, undeclared, is left out).
    if (pl.sensor_noise_std_m != 0.0)
      s += fmt::format("sensor_noise_std_m = {}\n", toml_double(pl.sensor_noise_std_m));
    if (pl.sensor_quantum_m != 0.0)
      s += fmt::format("sensor_quantum_m = {}\n", toml_double(pl.sensor_quantum_m));
    s += "elements = [\n";
    for (int i = 0; i < pl.n_elements; ++i) {
      const Element& e = pl.elements[us(i)];
      s += fmt::format("  {},  # {} = {}\n", element_toml(e, true),
                       element_label(p, pl.elements, us(i), [](const Element& x) { return x.gate; }),
                       transfer_function_text(e));
    }
    s += "]\n";
    if (pl.has_offtake) s += fmt::format("offtake = {}\n", element_toml(pl.offtake, false));
  }
  return s;
}

}  // namespace acequia::control
