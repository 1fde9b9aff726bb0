#include "acequia/control/state_layout.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>

namespace acequia::control {
namespace {
using acequia::us;
}  // namespace

bool state_layout(const PlantModel& m, double ts_s, StateLayout* out, std::string* err) {
  StateLayout L;
  if (!check_period(m, ts_s, kMaxHistoryTs, "Ts", err)) {
    *out = L;
    return false;
  }
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pool = m.pools[us(p)];
    for (int i = 0; i < pool.n_elements; ++i) {
      const Element& e = pool.elements[us(i)];
      if (L.n_elements >= kMaxElements) {
        *err = fmt::format("more than {} elements", kMaxElements);
        return false;
      }
      int gi = -1;
      for (int k = 0; k < L.n_groups; ++k)
        if (L.group_pool[us(k)] == p && L.group_pole[us(k)] == e.a) gi = k;
      if (gi < 0) {
        gi = L.n_groups++;
        L.group_pool[us(gi)] = p;
        L.group_pole[us(gi)] = e.a;
      }
      const std::size_t k = us(L.n_elements++);
      L.zoh[k] = discretize(e, ts_s);
      L.element_pool[k] = p;
      L.element_gate[k] = e.gate;
      L.element_group[k] = gi;
      L.element_coef[k] = L.zoh[k].c;
    }
  }
  for (int g = 0; g < m.n_gates; ++g) L.hist_len[us(g)] = 1;
  for (int k = 0; k < L.n_elements; ++k) {
    int& h = L.hist_len[us(L.element_gate[us(k)])];
    h = std::max(h, L.zoh[us(k)].max_lag());
  }
  int n = L.n_groups;
  for (int g = 0; g < m.n_gates; ++g) {
    L.offset[us(g)] = n;
    n += L.hist_len[us(g)];
  }
  L.n_states = n;
  *out = L;  // also when it does not fit: the offline designer reports its own limits
  for (int g = 0; g < m.n_gates; ++g)
    if (L.hist_len[us(g)] > kMaxHistoryTs) {
      *err = fmt::format("gate {} needs {} samples of input history at Ts = {} s, this build keeps {}", g + 1,
                         L.hist_len[us(g)], ts_s, kMaxHistoryTs);
      return false;
    }
  if (n > kMaxStates) {
    *err = fmt::format("the controller state needs {} entries, this build keeps {}", n, kMaxStates);
    return false;
  }
  return true;
}

}  // namespace acequia::control
