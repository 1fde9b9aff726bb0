// acequiactl: the operator's command line for a running acequia (over its local control socket).
// It never waits forever: connecting, sending and reading the answer share one deadline
// (--timeout). A busy controller is asked again with a growing pause until then. It exits 0 only on
// a well-formed "ok" (or status report), 1 on "refused: ...", 2 on anything else, and never prints
// an answer it does not understand.
#include <fcntl.h>
#include <fmt/format.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>
#include <CLI/CLI.hpp>
#include "acequia/hal/guarded_main.hpp"

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <csignal>
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

namespace {
constexpr std::size_t kMaxAnswerBytes = 1U << 20;
constexpr const char* kBusyAnswer = "error: too many operator clients at once; try again\n";
constexpr const char* kEvictedAnswer = "error: disconnected to make room for another operator client\n";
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

enum class Attempt { kAnswer, kRetry, kFail };

// One connection: send the line, read the whole answer. kRetry: the controller was busy (it said
// so, or the connection was reset or its backlog was full) and nothing was applied.
Attempt attempt(const std::string& socket_path, const std::string& line, std::int64_t deadline,
                double timeout_s, std::string* reply, std::string* why) {
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) {
    *why = fmt::format("socket: {}", std::strerror(errno));
    return Attempt::kFail;
  }
  struct Closer {
    int fd;
    ~Closer() { ::close(fd); }
  } closer{fd};
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, socket_path.c_str(), socket_path.size() + 1);
  // A Unix-socket connect waits (up to the send timeout) while the listener's backlog is full.
  const double left_s = std::max(0.001, static_cast<double>(deadline - mono_ms()) * 1e-3);
  const timeval tv{
      static_cast<time_t>(left_s),
      static_cast<suseconds_t>((left_s - static_cast<double>(static_cast<time_t>(left_s))) * 1e6)};
  ::setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    const int e = errno;
    *why = fmt::format("{}: {}", socket_path, std::strerror(e));
    if (e == EAGAIN || e == EINTR) return Attempt::kRetry;  // backlog full: busy
    *why += " (is acequia running?)";
    return Attempt::kFail;
  }
  ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) | O_NONBLOCK);
  for (std::size_t sent = 0; sent < line.size();) {
    if (!wait_for(fd, POLLOUT, deadline)) {
      *why = fmt::format("{}: the controller did not take the command within {} s", socket_path, timeout_s);
      return Attempt::kFail;
    }
    const ssize_t n = ::send(fd, line.data() + sent, line.size() - sent, MSG_NOSIGNAL);
    if (n < 0 && (errno == EAGAIN || errno == EINTR)) continue;
    if (n < 0) {
      const int e = errno;
      *why = fmt::format("send: {}", std::strerror(e));
      // Reset before the line was taken: nothing was applied.
      return e == ECONNRESET || e == EPIPE ? Attempt::kRetry : Attempt::kFail;
    }
    sent += static_cast<std::size_t>(n);
  }
  reply->clear();
  char buf[4096];
  for (;;) {
    if (!wait_for(fd, POLLIN, deadline)) {
      *why = fmt::format("{}: no whole answer within {} s{}", socket_path, timeout_s,
                         reply->empty() ? "" : fmt::format(" (got {} bytes)", reply->size()));
      return Attempt::kFail;
    }
    const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
    if (n < 0 && (errno == EAGAIN || errno == EINTR)) continue;
    if (n < 0) {
      const int e = errno;
      *why = fmt::format("read: {}", std::strerror(e));
      // The server closed with our line unread (an older controller at its client limit): retry.
      const bool untaken = reply->empty() || std::string_view(kBusyAnswer).starts_with(*reply) ||
                           std::string_view(kEvictedAnswer).starts_with(*reply);
      return e == ECONNRESET && untaken ? Attempt::kRetry : Attempt::kFail;
    }
    if (n == 0) break;
    reply->append(buf, static_cast<std::size_t>(n));
    if (reply->size() > kMaxAnswerBytes) {
      *why = fmt::format("{}: an answer longer than {} bytes", socket_path, kMaxAnswerBytes);
      return Attempt::kFail;
    }
  }
  if (*reply == kBusyAnswer || *reply == kEvictedAnswer) return Attempt::kRetry;  // its line was not taken
  return Attempt::kAnswer;
}

// The answers acequia gives: "ok", "refused: ...", "error: ..." (one line each), and for status a
// report whose first line is "tick ..." (after an optional MONITOR ONLY line). Only printable text.
enum class Answer { kOk, kRefused, kError, kStatus, kNotUnderstood };
Answer classify(const std::string& reply, bool status) {
  if (reply.empty() || reply.back() != '\n') return Answer::kNotUnderstood;
  for (const char ch : reply) {
    const auto u = static_cast<unsigned char>(ch);
    if ((u < 0x20 && ch != '\n') || u == 0x7f) return Answer::kNotUnderstood;
  }
  const bool one_line = reply.find('\n') == reply.size() - 1;
  if (one_line && reply == "ok\n") return status ? Answer::kNotUnderstood : Answer::kOk;
  if (one_line && reply.rfind("refused: ", 0) == 0 && reply.size() > 10) return Answer::kRefused;
  if (one_line && reply.rfind("error: ", 0) == 0 && reply.size() > 8) return Answer::kError;
  if (status) {
    std::size_t first = 0;
    if (reply.rfind("MONITOR ONLY", 0) == 0) first = reply.find('\n') + 1;
    if (reply.compare(first, 5, "tick ") == 0) return Answer::kStatus;
  }
  return Answer::kNotUnderstood;
}

// One command, asked until answered: a busy controller (its client limit reached) is asked again,
// with a growing pause, until the deadline: 20 ms, 40 ms, ... at most 1 s between attempts. False
// (with the reason on stderr) when no answer came.
bool ask(const std::string& socket_path, const std::string& line, std::int64_t deadline, double timeout_s,
         std::string* reply) {
  std::string why;
  std::int64_t pause_ms = 20;
  int attempts = 0;
  for (;;) {
    ++attempts;
    const Attempt a = attempt(socket_path, line, deadline, timeout_s, reply, &why);
    if (a == Attempt::kAnswer) return true;
    if (a == Attempt::kFail) {
      fmt::print(stderr, "acequiactl: {}\n", why);
      return false;
    }
    if (mono_ms() + pause_ms >= deadline) {
      fmt::print(stderr, "acequiactl: {}: the controller stayed busy for {} s ({} attempts; last: {})\n",
                 socket_path, timeout_s, attempts, why.empty() ? "too many operator clients" : why);
      return false;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(pause_ms));
    pause_ms = std::min<std::int64_t>(pause_ms * 2, 1000);
    why.clear();
  }
}

int show(const std::string& reply, bool status, const std::string& socket_path);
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
      "A command answered \"ok\" has been applied and saved: it survives a restart of the controller.\n"
      "A controller at its client limit is asked again (with a growing pause) until --timeout.\n\n"
      "Exit status: 0 accepted (\"ok\", or the status report), 1 refused (the reason is printed), 2 no\n"
      "controller answering, busy or no whole answer within --timeout, an error, or an answer that is not\n"
      "acequia's (not shown)."};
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
  if (socket_path.size() >= sizeof(sockaddr_un{}.sun_path)) {
    fmt::print(stderr, "acequiactl: socket path too long ({} characters, at most {})\n", socket_path.size(),
               sizeof(sockaddr_un{}.sun_path) - 1);
    return 2;
  }
  line += "\n";
  std::string reply;
  if (!ask(socket_path, line, deadline, timeout_s, &reply)) return 2;
  if (reply.empty() || reply.back() != '\n') {
    fmt::print(stderr, "acequiactl: {}: the controller closed without a whole answer ({} bytes, not shown)\n",
               socket_path, reply.size());
    return 2;
  }
  return show(reply, words.size() == 1 && words[0] == "status", socket_path);
}

namespace {
// The answer on stdout (accepted, refused) or stderr (the controller's error); anything else is not
// acequia's and is never shown.
int show(const std::string& reply, bool status, const std::string& socket_path) {
  switch (classify(reply, status)) {
    case Answer::kOk:
    case Answer::kStatus:
      fmt::print("{}", reply);
      return 0;
    case Answer::kRefused:
      fmt::print("{}", reply);
      return 1;
    case Answer::kError:
      fmt::print(stderr, "{}", reply);
      return 2;
    case Answer::kNotUnderstood:
      break;
  }
  // Never shown: whatever it is, it is not an answer of acequia's.
  fmt::print(stderr,
             "acequiactl: {}: the answer ({} bytes) is not one acequiactl understands (is this acequia's "
             "socket?); not shown\n",
             socket_path, reply.size());
  return 2;
}
}  // namespace

int main(int argc, char** argv) {
  return acequia::guarded_main("acequiactl", [&] { return app_main(argc, argv); });
}
