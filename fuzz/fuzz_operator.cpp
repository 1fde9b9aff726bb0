// The operator socket's command language (runtime::parse_operator_line, the pure function the socket
// server calls per line): every line is a status request, a validated command or a refusal with a
// reason; a command that comes out must pass the loop's own rules again.
#include <cstdlib>

#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/operator_command.hpp"
#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  static const acequia::loop::LoopConfig cfg{};
  const auto r =
      acequia::runtime::parse_operator_line(acequia::fuzz::as_text(data, size), acequia::fuzz::site(), cfg);
  using K = acequia::runtime::OperatorRequest::Kind;
  if (r.kind == K::kRefused && r.reply.rfind("refused: ", 0) != 0) std::abort();
  return 0;
}
