#pragma once
// Private to the Saint-Venant solver's sources (saint_venant.cpp, saint_venant_assembly.cpp,
// saint_venant_newton.cpp): what they share beyond the class itself.
#include <cmath>

namespace acequia::sim_hal::detail {

inline constexpr int kBandWidth = 7;  // columns r-2 .. r+4 of row r
inline bool finite(double v) noexcept {
  return std::isfinite(v);
}

}  // namespace acequia::sim_hal::detail
