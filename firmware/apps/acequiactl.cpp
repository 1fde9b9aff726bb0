// acequiactl: the operator's command line for a running acequia (over its local control socket).
// It never waits forever: connecting, sending and reading the answer share one deadline
// (--timeout), and anything but a whole answer (ending in a newline) is a failure.
#include <fcntl.h>
#include <fmt/format.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>
#include <CLI/CLI.hpp>
#include "acequia/guarded_main.hpp"

#include <cerrno>
#include <csignal>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

namespace {
std::int64_t mono_ms() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1000 + ts.tv_nsec / 1'000'000;
}
// Waits for `events` on fd until the deadline; false on timeout.
bool wait_for(int fd, short events, std::int64_t deadline_ms) {
  for (;;) {
    const std::int64_t left = deadline_ms - mono_ms();
    if (left <= 0) return false;
    pollfd p{fd, events, 0};
    const int rc = ::poll(&p, 1, static_cast<int>(left));
    if (rc > 0) return true;
    if (rc < 0 && errno != EINTR) return true;  // let the next call report the error
  }
}
}  // namespace

static int app_main(int argc, char** argv) {
  CLI::App app{
      "acequiactl: talk to a running acequia.\n\n"
      "  acequiactl status\n"
      "  acequiactl setpoint POOL LEVEL_M [RAMP_M_S]   e.g. setpoint 1 0.85 0.001\n"
      "  acequiactl mode GATE|all auto|pi|manual|hold\n"
      "  acequiactl manual GATE OPENING_M\n"
      "  acequiactl ack                                acknowledge alarms\n"
      "  acequiactl rearm                              clear latched faults whose cause is gone\n\n"
      "Exit status: 0 accepted, 1 refused (the reason is printed), 2 no controller answering, no whole\n"
      "answer within --timeout, or an error."};
  app.set_version_flag("--version", std::string("acequiactl ") + ACEQUIA_VERSION_STRING);
  std::string socket_path = "/run/acequia/acequia.sock";
  double timeout_s = 15.0;
  std::vector<std::string> words;
  app.add_option("--socket", socket_path, "control socket of the controller")->capture_default_str();
  app.add_option("--timeout", timeout_s, "give up after this many seconds without a whole answer")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 3600.0));
  app.add_option("command", words, "command and its arguments")->required();
  CLI11_PARSE(app, argc, argv);
  std::signal(SIGPIPE, SIG_IGN);  // a controller that closes early is an error, not a crash
  const std::int64_t deadline = mono_ms() + static_cast<std::int64_t>(timeout_s * 1000.0);
  std::string line;
  for (const auto& w : words) line += (line.empty() ? "" : " ") + w;
  if (line.find('\n') != std::string::npos) {
    fmt::print(stderr, "acequiactl: a command is one line\n");
    return 2;
  }
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (socket_path.size() >= sizeof(addr.sun_path)) {
    fmt::print(stderr, "acequiactl: socket path too long ({} characters, at most {})\n", socket_path.size(),
               sizeof(addr.sun_path) - 1);
    return 2;
  }
  std::memcpy(addr.sun_path, socket_path.c_str(), socket_path.size() + 1);
  // A Unix-socket connect waits (up to the send timeout) while the listener's backlog is full.
  const timeval tv{
      static_cast<time_t>(timeout_s),
      static_cast<suseconds_t>((timeout_s - static_cast<double>(static_cast<time_t>(timeout_s))) * 1e6)};
  if (fd >= 0) ::setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
  if (fd < 0 || ::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    fmt::print(stderr, "acequiactl: {}: {} (is acequia running?)\n", socket_path, std::strerror(errno));
    return 2;
  }
  ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) | O_NONBLOCK);
  line += "\n";
  for (std::size_t sent = 0; sent < line.size();) {
    if (!wait_for(fd, POLLOUT, deadline)) {
      fmt::print(stderr, "acequiactl: {}: the controller did not take the command within {} s\n", socket_path,
                 timeout_s);
      return 2;
    }
    const ssize_t n = ::send(fd, line.data() + sent, line.size() - sent, MSG_NOSIGNAL);
    if (n < 0 && (errno == EAGAIN || errno == EINTR)) continue;
    if (n < 0) {
      fmt::print(stderr, "acequiactl: send: {}\n", std::strerror(errno));
      return 2;
    }
    sent += static_cast<std::size_t>(n);
  }
  std::string reply;
  char buf[4096];
  for (;;) {
    if (!wait_for(fd, POLLIN, deadline)) {
      fmt::print(stderr, "acequiactl: {}: no whole answer within {} s{}\n", socket_path, timeout_s,
                 reply.empty() ? "" : fmt::format(" (got {} bytes)", reply.size()));
      return 2;
    }
    const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
    if (n < 0 && (errno == EAGAIN || errno == EINTR)) continue;
    if (n < 0) {
      fmt::print(stderr, "acequiactl: read: {}\n", std::strerror(errno));
      return 2;
    }
    if (n == 0) break;
    reply.append(buf, static_cast<std::size_t>(n));
  }
  ::close(fd);
  if (reply.empty() || reply.back() != '\n') {
    fmt::print(stderr, "acequiactl: {}: the controller closed without a whole answer{}\n", socket_path,
               reply.empty() ? "" : fmt::format(" (got '{}')", reply));
    return 2;
  }
  fmt::print("{}", reply);
  if (reply.rfind("refused", 0) == 0) return 1;
  if (reply.rfind("error", 0) == 0) return 2;
  return 0;
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequiactl", [&] { return app_main(argc, argv); });
}
