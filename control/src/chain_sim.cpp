#include "acequia/control/chain_sim.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>

namespace acequia::control {

bool ChainSim::configure(const PlantModel& m, double step_s, std::string* err) {
  if (!check_period(m, step_s, kMaxHistoryFine, "the simulation step", err)) return false;
  h_ = step_s;
  n_pools_ = m.n_pools;
  n_gates_ = m.n_gates;
  n_el_ = 0;
  auto add = [&](const Element& e, int pool, int channel, const char* what) {
    ZohElement z = discretize(e, step_s);
    if (z.max_lag() >= kMaxHistoryFine) {
      *err = fmt::format("pool {} {}: dead time {} s needs {} steps of {} s, more than the capacity {}",
                         pool + 1, what, e.tau_s, z.max_lag(), step_s, kMaxHistoryFine - 1);
      return false;
    }
    if (z.ft_lag() == 0 && z.b0 != 0.0) {
      *err = fmt::format("pool {} {}: feed-through b0 = {} with no dead time is not supported", pool + 1,
                         what, e.b0);
      return false;
    }
    el_[static_cast<std::size_t>(n_el_)] = El{z, pool, channel};
    ++n_el_;
    return true;
  };
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pool = m.pools[static_cast<std::size_t>(p)];
    for (int i = 0; i < pool.n_elements; ++i) {
      const Element& e = pool.elements[static_cast<std::size_t>(i)];
      if (!add(e, p, e.gate, "gate element")) return false;
    }
  }
  n_gate_el_ = n_el_;
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pool = m.pools[static_cast<std::size_t>(p)];
    if (pool.has_offtake && !add(pool.offtake, p, kMaxGates + p, "offtake")) return false;
  }
  // The input history holds what the longest dead time needs, allocated once here (a model at the
  // sensor period needs tens of samples, the 0.1 s plant hundreds; the capacity is only a bound).
  len_ = 2;
  for (int e = 0; e < n_el_; ++e) len_ = std::max(len_, el_[static_cast<std::size_t>(e)].z.max_lag() + 1);
  hist_.assign(us(kChannels) * us(len_), 0.0);
  reset();
  return true;
}

void ChainSim::reset() noexcept {
  x_.fill(0.0);
  std::fill(hist_.begin(), hist_.end(), 0.0);
  head_ = 0;
  k_ = 0;
}

void ChainSim::reset_at_rest(const double* u) noexcept {
  reset();
  for (int g = 0; g < n_gates_; ++g)
    std::fill_n(hist_.begin() + static_cast<std::ptrdiff_t>(g) * len_, len_, u[g]);
}

double ChainSim::past_input(int ch, int lag) const noexcept {
  int idx = head_ - lag;
  if (idx < 0) idx += len_;
  return hist_[us(ch) * us(len_) + us(idx)];
}

double ChainSim::level(int p) const noexcept {
  double y = 0.0;
  for (int e = 0; e < n_el_; ++e) {
    const El& el = el_[static_cast<std::size_t>(e)];
    if (el.pool != p) continue;
    y += el.z.c * x_[static_cast<std::size_t>(e)];
    if (el.z.b0 != 0.0) y += el.z.b0 * past_input(el.channel, el.z.ft_lag());
  }
  return y;
}

void ChainSim::step(const double* u, const double* q) noexcept {
  auto current = [&](int ch) -> double {
    if (ch < kMaxGates) return u[ch];
    return q != nullptr ? q[ch - kMaxGates] : 0.0;
  };
  for (int e = 0; e < n_el_; ++e) {
    const El& el = el_[static_cast<std::size_t>(e)];
    const ZohElement& z = el.z;
    // u(k-d): the current input when d == 0; u(k-d-1): d+1 steps back.
    const double ud = z.d == 0 ? current(el.channel) : past_input(el.channel, z.d);
    const double ud1 = z.gamma1 != 0.0 ? past_input(el.channel, z.d + 1) : 0.0;
    auto& x = x_[static_cast<std::size_t>(e)];
    x = z.phi * x + z.gamma1 * ud1 + z.gamma2 * ud;
  }
  for (int g = 0; g < n_gates_; ++g) hist_[us(g) * us(len_) + us(head_)] = u[g];
  for (int p = 0; p < n_pools_; ++p)
    hist_[us(kMaxGates + p) * us(len_) + us(head_)] = q != nullptr ? q[p] : 0.0;
  head_ = head_ + 1 == len_ ? 0 : head_ + 1;
  ++k_;
}

}  // namespace acequia::control
