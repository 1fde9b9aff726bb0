// acequiactl: the operator's command line for a running acequia (over its local control socket).
#include <fmt/format.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>
#include <CLI/CLI.hpp>

#include <cerrno>
#include <cstring>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  CLI::App app{
      "acequiactl: talk to a running acequia.\n\n"
      "  acequiactl status\n"
      "  acequiactl setpoint POOL LEVEL_M [RAMP_M_S]   e.g. setpoint 1 0.85 0.001\n"
      "  acequiactl mode GATE|all auto|pi|manual|hold\n"
      "  acequiactl manual GATE OPENING_M\n"
      "  acequiactl ack                                acknowledge alarms\n"
      "  acequiactl rearm                              clear latched faults whose cause is gone\n\n"
      "Exit status: 0 accepted, 1 refused (the reason is printed), 2 no controller answering."};
  std::string socket_path = "/run/acequia/acequia.sock";
  std::vector<std::string> words;
  app.add_option("--socket", socket_path, "control socket of the controller")->capture_default_str();
  app.add_option("command", words, "command and its arguments")->required();
  CLI11_PARSE(app, argc, argv);
  std::string line;
  for (const auto& w : words) line += (line.empty() ? "" : " ") + w;
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (socket_path.size() >= sizeof(addr.sun_path)) {
    fmt::print(stderr, "acequiactl: socket path too long\n");
    return 2;
  }
  std::memcpy(addr.sun_path, socket_path.c_str(), socket_path.size() + 1);
  if (fd < 0 || ::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    fmt::print(stderr, "acequiactl: {}: {} (is acequia running?)\n", socket_path, std::strerror(errno));
    return 2;
  }
  line += "\n";
  if (::write(fd, line.data(), line.size()) != static_cast<ssize_t>(line.size())) {
    fmt::print(stderr, "acequiactl: write: {}\n", std::strerror(errno));
    return 2;
  }
  std::string reply;
  char buf[4096];
  for (ssize_t n; (n = ::read(fd, buf, sizeof(buf))) > 0;) reply.append(buf, static_cast<std::size_t>(n));
  ::close(fd);
  fmt::print("{}", reply);
  if (reply.rfind("refused", 0) == 0) return 1;
  if (reply.rfind("error", 0) == 0) return 2;
  return 0;
}
