#include "acequia/hal/device_profile.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <limits>
#include <utility>

namespace acequia::hal {
namespace {
codec::WordOrder order_of(const RegField& f, codec::WordOrder link) noexcept {
  switch (f.order) {
    case FieldOrder::kHighFirst:
      return codec::WordOrder::kHighFirst;
    case FieldOrder::kLowFirst:
      return codec::WordOrder::kLowFirst;
    case FieldOrder::kLink:
      break;
  }
  return link;
}
void include(RegSpan* s, const RegField& f) noexcept {
  if (!f.present) return;
  if (s->count == 0) {
    s->first = f.address;
    s->count = f.width();
    return;
  }
  const int lo = std::min(s->first, f.address), hi = std::max(s->first + s->count, f.address + f.width());
  s->first = lo;
  s->count = hi - lo;
}
double raw_of(const RegField& f, const std::uint16_t* p, codec::WordOrder o) noexcept {
  switch (f.type) {
    case RegType::kFloat32:
      return static_cast<double>(codec::get_f32(p, o));
    case RegType::kInt32:
      return static_cast<double>(static_cast<std::int32_t>(codec::get_u32(p, o)));
    case RegType::kUint32:
      return static_cast<double>(codec::get_u32(p, o));
    case RegType::kInt16:
      return static_cast<double>(static_cast<std::int16_t>(p[0]));
    case RegType::kUint16:
      return static_cast<double>(p[0]);
  }
  return std::numeric_limits<double>::quiet_NaN();
}
// Maps between canonical and device bits, one pair per named bit.
template <std::size_t N>
std::uint16_t map_bits(std::uint16_t in, const std::array<std::pair<int, int>, N>& pairs,
                       bool to_device) noexcept {
  std::uint16_t out = 0;
  for (const auto& [canon, dev] : pairs) {
    if (dev < 0) continue;
    const int from = to_device ? canon : dev, to = to_device ? dev : canon;
    if ((in & (1U << from)) != 0) out = static_cast<std::uint16_t>(out | (1U << to));
  }
  return out;
}
int log2_bit(std::uint16_t b) noexcept {
  int i = 0;
  while (b > 1) {
    b = static_cast<std::uint16_t>(b >> 1);
    ++i;
  }
  return i;
}
std::array<std::pair<int, int>, 6> status_pairs(const GateProfile& p) noexcept {
  return {{{log2_bit(codec::kStMoving), p.moving_bit},
           {log2_bit(codec::kStReached), p.reached_bit},
           {log2_bit(codec::kStFault), p.fault_bit},
           {log2_bit(codec::kStLocal), p.local_bit},
           {log2_bit(codec::kStOpenLimit), p.open_limit_bit},
           {log2_bit(codec::kStClosedLimit), p.closed_limit_bit}}};
}
std::array<std::pair<int, int>, 3> control_pairs(const GateProfile& p) noexcept {
  return {{{log2_bit(codec::kCtlEnable), p.enable_bit},
           {log2_bit(codec::kCtlHalt), p.halt_bit},
           {log2_bit(codec::kCtlFaultReset), p.fault_reset_bit}}};
}
std::array<std::pair<int, int>, 2> sensor_pairs(const SensorProfile& p) noexcept {
  return {{{log2_bit(kSensorFault), p.fault_bit}, {log2_bit(kSensorRange), p.out_of_range_bit}}};
}
}  // namespace

RegSpan read_span(const SensorProfile& p, RegTable t) noexcept {
  RegSpan s;
  for (const RegField* f : {&p.level, &p.status, &p.counter})
    if (f->table == t) include(&s, *f);
  return s;
}

RegSpan read_span(const GateProfile& p, RegTable t) noexcept {
  RegSpan s;
  for (const RegField* f : {&p.position, &p.status, &p.echo})
    if (f->table == t) include(&s, *f);
  return s;
}

bool write_spans(const GateProfile& p, RegSpan* first, RegSpan* second) noexcept {
  *first = RegSpan{p.target.address, p.target.width()};
  *second = RegSpan{p.control.address, 1};
  const bool contiguous =
      p.control.address == p.target.address + p.target.width() || p.target.address == p.control.address + 1;
  if (!contiguous) return false;
  first->first = std::min(p.target.address, p.control.address);
  first->count = p.target.width() + 1;
  return true;
}

double decode_field(const RegField& f, const std::uint16_t* regs, const RegSpan& span,
                    codec::WordOrder link_order) noexcept {
  if (!f.present) return std::numeric_limits<double>::quiet_NaN();
  return raw_of(f, regs + (f.address - span.first), order_of(f, link_order)) * f.scale + f.offset;
}

double decode_field_swapped(const RegField& f, const std::uint16_t* regs, const RegSpan& span,
                            codec::WordOrder link_order) noexcept {
  if (!f.present || f.width() == 1) return std::numeric_limits<double>::quiet_NaN();
  const codec::WordOrder o = order_of(f, link_order) == codec::WordOrder::kHighFirst
                                 ? codec::WordOrder::kLowFirst
                                 : codec::WordOrder::kHighFirst;
  return raw_of(f, regs + (f.address - span.first), o) * f.scale + f.offset;
}

bool encode_field(const RegField& f, double value, std::uint16_t* regs, const RegSpan& span,
                  codec::WordOrder link_order) noexcept {
  if (!f.present || !std::isfinite(value) || f.scale == 0.0) return false;
  std::uint16_t* p = regs + (f.address - span.first);
  const double raw = (value - f.offset) / f.scale;
  const codec::WordOrder o = order_of(f, link_order);
  auto in = [&](double lo, double hi) { return raw >= lo && raw <= hi; };
  switch (f.type) {
    case RegType::kFloat32:
      codec::put_f32(static_cast<float>(raw), o, p);
      return true;
    case RegType::kInt32:
      if (!in(-2147483648.0, 2147483647.0)) return false;
      codec::put_u32(static_cast<std::uint32_t>(static_cast<std::int32_t>(std::lround(raw))), o, p);
      return true;
    case RegType::kUint32:
      if (!in(0.0, 4294967295.0)) return false;
      codec::put_u32(static_cast<std::uint32_t>(std::llround(raw)), o, p);
      return true;
    case RegType::kInt16:
      if (!in(-32768.0, 32767.0)) return false;
      p[0] = static_cast<std::uint16_t>(static_cast<std::int16_t>(std::lround(raw)));
      return true;
    case RegType::kUint16:
      if (!in(0.0, 65535.0)) return false;
      p[0] = static_cast<std::uint16_t>(std::lround(raw));
      return true;
  }
  return false;
}

std::uint16_t field_u16(const RegField& f, const std::uint16_t* regs, const RegSpan& span) noexcept {
  return f.present ? regs[f.address - span.first] : std::uint16_t{0};
}

std::uint16_t canonical_gate_status(const GateProfile& p, std::uint16_t s) noexcept {
  return map_bits(s, status_pairs(p), false);
}
std::uint16_t device_gate_status(const GateProfile& p, std::uint16_t s) noexcept {
  return map_bits(s, status_pairs(p), true);
}
std::uint16_t device_control(const GateProfile& p, std::uint16_t c) noexcept {
  return map_bits(c, control_pairs(p), true);
}
std::uint16_t canonical_control(const GateProfile& p, std::uint16_t w) noexcept {
  return map_bits(w, control_pairs(p), false);
}
std::uint16_t canonical_sensor_status(const SensorProfile& p, std::uint16_t s) noexcept {
  return map_bits(s, sensor_pairs(p), false);
}
std::uint16_t device_sensor_status(const SensorProfile& p, std::uint16_t s) noexcept {
  return map_bits(s, sensor_pairs(p), true);
}

namespace {
std::string check_field(const RegField& f, const char* name, bool writable, bool bits16) {
  if (!f.present) return {};
  if (f.address < 0 || f.address + f.width() > 65536)
    return fmt::format("{}.address {} is out of range", name, f.address);
  if (writable && f.table != RegTable::kHolding)
    return fmt::format("{} must be in the holding table (it is written)", name);
  if (bits16 && f.width() != 1) return fmt::format("{} must be a 16-bit register (uint16)", name);
  if (!std::isfinite(f.scale) || f.scale == 0.0 || !std::isfinite(f.offset))
    return fmt::format("{}: scale must be finite and non-zero, offset finite", name);
  return {};
}
std::string check_bits(std::initializer_list<std::pair<const char*, int>> bits) {
  for (const auto& [n, b] : bits)
    if (b < -1 || b > 15) return fmt::format("{} must be -1 (none) or 0..15, got {}", n, b);
  for (auto a = bits.begin(); a != bits.end(); ++a)
    for (auto b = a + 1; b != bits.end(); ++b)
      if (a->second >= 0 && a->second == b->second)
        return fmt::format("{} and {} are the same bit ({})", a->first, b->first, a->second);
  return {};
}
}  // namespace

namespace {
// Two fields of one table that share a register: a value read through one of them is the other's
// bits (a level decoded from its status word and counter), a target write lands in the control word.
// Every present field of a table is checked against every other, written and read ones alike (a read
// field over a written one would read the command back as the measurement). Empty if none overlap.
std::string check_overlaps(std::initializer_list<std::pair<const char*, const RegField*>> fields) {
  auto table_name = [](RegTable t) { return t == RegTable::kHolding ? "holding" : "input"; };
  auto regs = [&](const RegField& f) {
    return f.width() == 1 ? fmt::format("{} register {}", table_name(f.table), f.address)
                          : fmt::format("{} registers {}..{}", table_name(f.table), f.address, f.address + 1);
  };
  for (auto a = fields.begin(); a != fields.end(); ++a)
    for (auto b = a + 1; b != fields.end(); ++b) {
      const RegField& x = *a->second;
      const RegField& y = *b->second;
      if (!x.present || !y.present || x.table != y.table) continue;
      if (x.address < y.address + y.width() && y.address < x.address + x.width())
        return fmt::format(
            "{} and {} overlap: {} takes {}, {} takes {} (every field needs registers of its own)", a->first,
            b->first, a->first, regs(x), b->first, regs(y));
    }
  return {};
}
}  // namespace

std::string check_profile(const SensorProfile& p) {
  for (const auto& e :
       {check_field(p.level, "level", false, false), check_field(p.status, "status", false, true),
        check_field(p.counter, "counter", false, true),
        check_bits({{"status.fault_bit", p.fault_bit}, {"status.out_of_range_bit", p.out_of_range_bit}})})
    if (!e.empty()) return e;
  if (!p.level.present) return "level must be present";
  if (auto e = check_overlaps({{"level", &p.level}, {"status", &p.status}, {"counter", &p.counter}});
      !e.empty())
    return e;
  for (RegTable t : {RegTable::kInput, RegTable::kHolding})
    if (read_span(p, t).count > 125)
      return "the fields of one table must lie within 125 registers (one request)";
  return {};
}

std::string check_profile(const GateProfile& p) {
  for (const auto& e :
       {check_field(p.target, "target", true, false), check_field(p.control, "control", true, true),
        check_field(p.position, "position", false, false), check_field(p.status, "status", false, true),
        check_field(p.echo, "echo", false, true),
        check_bits({{"control.enable_bit", p.enable_bit},
                    {"control.halt_bit", p.halt_bit},
                    {"control.fault_reset_bit", p.fault_reset_bit}}),
        check_bits({{"status.moving_bit", p.moving_bit},
                    {"status.reached_bit", p.reached_bit},
                    {"status.fault_bit", p.fault_bit},
                    {"status.local_bit", p.local_bit},
                    {"status.open_limit_bit", p.open_limit_bit},
                    {"status.closed_limit_bit", p.closed_limit_bit}})})
    if (!e.empty()) return e;
  if (!p.target.present || !p.control.present || !p.position.present || !p.status.present)
    return "target, control, position and status must be present";
  if (auto e = check_overlaps({{"target", &p.target},
                               {"control", &p.control},
                               {"position", &p.position},
                               {"status", &p.status},
                               {"echo", &p.echo}});
      !e.empty())
    return e;
  for (RegTable t : {RegTable::kInput, RegTable::kHolding})
    if (read_span(p, t).count > 125)
      return "the read fields of one table must lie within 125 registers (one request)";
  return {};
}

}  // namespace acequia::hal
