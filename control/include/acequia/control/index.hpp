#pragma once
// A non-negative int index (pool, gate, element, node) as a container subscript. Indices are ints
// because Eigen and the site description count in int; std::array and std::vector subscript in
// std::size_t, and -Wsign-conversion (on for the project) wants that conversion spelled out. This is
// the one place it is spelled.
#include <cstddef>

namespace acequia {
constexpr std::size_t us(int i) noexcept {
  return static_cast<std::size_t>(i);
}
constexpr std::size_t us(long i) noexcept {  // Eigen::Index
  return static_cast<std::size_t>(i);
}
}  // namespace acequia
