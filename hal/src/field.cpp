#include "acequia/hal/field.hpp"

namespace acequia::hal {

Status FieldHal::read_inputs(InputFrame& in) noexcept {
  const std::int64_t now = clock_();
  in.stamp_ns = to_loop(now);
  int bad = 0;
  for (int p = 0; p < n_pools_; ++p) {
    in.levels[static_cast<std::size_t>(p)] = levels_.level(p, now);
    in.levels[static_cast<std::size_t>(p)].stamp_ns =
        to_loop(in.levels[static_cast<std::size_t>(p)].stamp_ns);
    if (in.levels[static_cast<std::size_t>(p)].quality == Quality::kBad) ++bad;
  }
  for (int g = 0; g < n_gates_; ++g) {
    in.gates[static_cast<std::size_t>(g)] = gates_.gate(g, now);
    in.gates[static_cast<std::size_t>(g)].stamp_ns = to_loop(in.gates[static_cast<std::size_t>(g)].stamp_ns);
    if (in.gates[static_cast<std::size_t>(g)].quality == Quality::kBad) ++bad;
  }
  ++health_.reads;
  if (bad == n_pools_ + n_gates_) {
    ++health_.read_errors;
    return Status::kError;  // nothing at all from the field: the loop counts it, the supervisor acts
  }
  return bad > 0 ? Status::kDegraded : Status::kOk;
}

Status FieldHal::write_outputs(const OutputFrame& out) noexcept {
  bool ok = true;
  gates_.loop_alive(clock_());
  for (int g = 0; g < n_gates_; ++g) ok = gates_.command(g, out.gates[static_cast<std::size_t>(g)]) && ok;
  ++health_.writes;
  if (!ok) ++health_.write_errors;
  return ok ? Status::kOk : Status::kDegraded;
}

}  // namespace acequia::hal
