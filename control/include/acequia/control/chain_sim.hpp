#pragma once
// Fine-step simulation of a chain of pools, exact for inputs that are constant over each step
// (the same discretisation as discretize.hpp, applied at the simulator's own step). Used by the
// simulated canal (sim_hal, 0.1 s) and by the controller's internal model (sensor rate).
//
// Semantics of one step k -> k+1: the inputs u(k) (gate openings, offtakes) are applied on
// [t_k, t_k + h). level(p) is y_p(t_k), which depends only on inputs before t_k: an element with no
// dead time and a feed-through (b0 != 0) is refused at configure time.
// configure() may fail and sizes the input history once (what the longest dead time needs, at most
// kMaxHistoryFine steps); step() and level() are RT-safe and allocate nothing.
#include <array>
#include <string>
#include <vector>

#include "acequia/control/capacity.hpp"
#include "acequia/control/discretize.hpp"
#include "acequia/control/model.hpp"

namespace acequia::control {

class ChainSim {
 public:
  // Returns false and sets *err when the model does not fit the fixed capacity.
  bool configure(const PlantModel& m, double step_s, std::string* err);
  void reset() noexcept;  // zero state and input history (deviation variables)
  // RT-safe. Zero element states, gate input history filled with u (held since ever), no offtake.
  void reset_at_rest(const double* u) noexcept;

  // RT-safe. u: n_gates openings, q: n_pools offtakes (may be nullptr for none).
  void step(const double* u, const double* q) noexcept;
  // RT-safe. y_p(t_k) for pool p.
  [[nodiscard]] double level(int p) const noexcept;
  [[nodiscard]] int n_elements() const noexcept { return n_el_; }
  [[nodiscard]] double element_state(int e) const noexcept { return x_[static_cast<std::size_t>(e)]; }
  [[nodiscard]] double step_s() const noexcept { return h_; }
  [[nodiscard]] long steps() const noexcept { return k_; }
  // Input applied `lag` steps ago (lag = 1 is the last step's input) on channel ch.
  [[nodiscard]] double past_input(int ch, int lag) const noexcept;

 private:
  static constexpr int kChannels = kMaxGates + kMaxPools;  // gates, then one offtake per pool
  struct El {
    ZohElement z;
    int pool = 0;
    int channel = 0;
  };
  std::array<El, kMaxElements + kMaxPools> el_{};
  std::array<double, kMaxElements + kMaxPools> x_{};
  int n_el_ = 0;  // gate elements first (controller state order), then offtake elements
  int n_gate_el_ = 0;
  int n_pools_ = 0;
  int n_gates_ = 0;
  double h_ = 0.0;
  long k_ = 0;
  // Ring buffer of past inputs, len_ per channel (channel-major); head_ is where the next input goes.
  std::vector<double> hist_;
  int len_ = 2;
  int head_ = 0;
};

}  // namespace acequia::control
