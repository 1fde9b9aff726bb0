#pragma once
// Strict number parsing for text that comes from outside (the operator socket, schedules, the rig's
// control socket): the whole token must be the number, nothing before or after it; integers must
// be whole ("1.9", "10abc", "0x10" are refused) and in range (2^40 + 1 is refused, never
// truncated); reals must be finite. Pure functions, no allocation, no locale.
#include <charconv>
#include <cmath>
#include <string_view>
#include <system_error>

namespace acequia::formats {

// An integer in [lo, hi]: decimal digits with an optional leading '-'.
inline bool parse_int(std::string_view s, long lo, long hi, long* out) noexcept {
  if (s.empty() || s.front() == '+') return false;
  long v = 0;
  const auto r = std::from_chars(s.data(), s.data() + s.size(), v, 10);
  if (r.ec != std::errc() || r.ptr != s.data() + s.size() || v < lo || v > hi) return false;
  *out = v;
  return true;
}

// A finite real number (decimal or exponent notation; no "nan", "inf" or hexadecimal).
inline bool parse_real(std::string_view s, double* out) noexcept {
  if (s.empty() || s.front() == '+') return false;
  double v = 0.0;
  const auto r = std::from_chars(s.data(), s.data() + s.size(), v, std::chars_format::general);
  if (r.ec != std::errc() || r.ptr != s.data() + s.size() || !std::isfinite(v)) return false;
  *out = v;
  return true;
}

}  // namespace acequia::formats
