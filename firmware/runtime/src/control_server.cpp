#include "acequia/runtime/control_server.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <poll.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <thread>

#include "acequia/runtime/operator_command.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/status_text.hpp"

namespace acequia::runtime {
namespace {
constexpr std::int64_t kAnswerTimeoutNs = 10'000'000'000;  // the loop must have applied a command by then
constexpr std::int64_t kWriteTimeoutNs = 5'000'000'000;    // a client must take its answer within this
constexpr std::int64_t kRefusalLogWindowNs = 1'000'000'000;
constexpr int kRefusalsLoggedPerWindow = 20;
}  // namespace

struct ControlServer::Client {
  int fd = -1;
  enum class State : std::uint8_t { kReading, kWaiting, kWriting } state = State::kReading;
  std::int64_t accepted_ns = 0, last_ns = 0, deadline_ns = 0;
  std::string in, out, line;
  std::size_t sent = 0;
  std::uint32_t id = 0;
};

ControlServer::ControlServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                             std::shared_ptr<spdlog::logger> log)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)) {}

ControlServer::~ControlServer() {
  stop();
}

bool ControlServer::start(std::string* err) {
  const std::string& path = box_.cfg.socket_path;
  std::error_code ec;
  const auto parent = std::filesystem::path(path).parent_path();
  std::filesystem::create_directories(parent.empty() ? std::filesystem::path(".") : parent, ec);
  sockaddr_un addr{};
  if (path.size() >= sizeof(addr.sun_path)) {  // load_box refuses these already
    *err = fmt::format("control.socket path too long: {}", path);
    return false;
  }
  // The instance lock (state directory) is held by now: no other controller owns this socket.
  ::unlink(path.c_str());
  fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  const mode_t old = ::umask(0077);
  const int b = fd_ < 0 ? -1 : ::bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr));
  ::umask(old);
  if (fd_ < 0 || b != 0 || ::listen(fd_, 64) != 0) {
    *err = fmt::format("control socket {}: {}", path, std::strerror(errno));
    return false;
  }
  ::chmod(path.c_str(), static_cast<mode_t>(box_.cfg.socket_mode));
  return th_.start(
      "acq-control", hal::kServiceStackBytes, [this] { run(); }, err);
}

void ControlServer::stop() {
  if (!th_.joinable()) {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
    return;
  }
  stop_ = true;
  th_.join();
  ::close(fd_);
  fd_ = -1;
  ::unlink(box_.cfg.socket_path.c_str());
}

void ControlServer::on_line(Client& c, std::int64_t now) {
  c.line = c.in.substr(0, c.in.find('\n'));
  const OperatorRequest r = parse_operator_line(c.line, box_.site, box_.cfg.loop);
  c.state = Client::State::kWriting;
  c.deadline_ns = now + kWriteTimeoutNs;
  if (r.kind == OperatorRequest::Kind::kStatus) {
    loop::Snapshot s;
    if (!bus_.read(&s)) {
      c.out = "error: no snapshot yet\n";
      return;
    }
    c.out = format_status(s, box_.site);
    if (extra_)
      for (const auto& l : extra_()) c.out += "field: " + l + "\n";
    return;
  }
  if (r.kind == OperatorRequest::Kind::kRefused) {
    c.out = r.reply + "\n";
    return;
  }
  loop::Command cmd = r.command;
  cmd.id = next_id_++;
  if (next_id_ >= 0x80000000U) next_id_ = 1;  // SCADA's ids have the top bit set
  if (!lp_.submit(cmd)) {
    c.out = "refused: command queue full\n";
    return;
  }
  c.id = cmd.id;
  c.state = Client::State::kWaiting;
  c.deadline_ns = now + kAnswerTimeoutNs;
}

void ControlServer::run() {
  std::vector<Client> clients;
  std::vector<pollfd> pfd;
  std::int64_t refusal_window_ns = 0;
  int refusals_logged = 0;
  std::uint64_t refusals_suppressed = 0;
  const auto timeout_ns = static_cast<std::int64_t>(box_.cfg.control_client_timeout_s * 1e9);
  const auto max_clients = static_cast<std::size_t>(box_.cfg.control_max_clients);
  auto log_refusal = [&](const Client& c, const std::string& why) {
    const std::int64_t t = mono_ns();
    if (t - refusal_window_ns > kRefusalLogWindowNs) {
      refusal_window_ns = t;
      refusals_logged = 0;
    }
    if (refusals_logged < kRefusalsLoggedPerWindow) {
      ++refusals_logged;
      log_->warn(
          "operator command refused: {}: {}{}", c.line, why,
          refusals_suppressed > 0 ? fmt::format(" ({} more refusals not logged)", refusals_suppressed) : "");
      refusals_suppressed = 0;
    } else {
      ++refusals_suppressed;
    }
  };
  loop::Snapshot snap;
  while (!stop_) {
    bool waiting = false;
    pfd.clear();
    pfd.push_back(pollfd{fd_, POLLIN, 0});
    for (const auto& c : clients) {
      const short ev = c.state == Client::State::kReading   ? POLLIN
                       : c.state == Client::State::kWriting ? POLLOUT
                                                            : 0;
      waiting = waiting || c.state == Client::State::kWaiting;
      pfd.push_back(pollfd{c.fd, ev, 0});
    }
    const int rc = ::poll(pfd.data(), pfd.size(), waiting ? 5 : 100);
    if (rc < 0 && errno != EINTR) {
      log_->error("operator socket: poll: {}", std::strerror(errno));
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
      continue;
    }
    const std::int64_t now = mono_ns();
    const bool have_snap = waiting && bus_.read(&snap);
    std::vector<std::size_t> gone;
    for (std::size_t k = 0; k < clients.size(); ++k) {
      Client& c = clients[k];
      const short rev = pfd[k + 1].revents;
      if (c.state == Client::State::kReading) {
        if ((rev & (POLLIN | POLLHUP | POLLERR)) != 0) {
          char buf[256];
          const ssize_t n = ::recv(c.fd, buf, sizeof buf, MSG_DONTWAIT);
          if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)) {
            gone.push_back(k);  // closed before a whole line: nothing to answer
            continue;
          }
          if (n > 0) {
            c.in.append(buf, static_cast<std::size_t>(n));
            c.last_ns = now;
          }
        }
        if (c.in.find('\n') != std::string::npos) {
          on_line(c, now);
        } else if (c.in.size() > kMaxOperatorLine + 1) {
          c.line = c.in.substr(0, 40) + "...";
          c.out = fmt::format("refused: line longer than {} bytes\n", kMaxOperatorLine);
          c.state = Client::State::kWriting;
          c.deadline_ns = now + kWriteTimeoutNs;
        } else if (now - c.accepted_ns > timeout_ns) {
          ++timed_out_;
          log_->warn(
              "operator socket: a client sent no whole command line within {} s ({} bytes); disconnected",
              box_.cfg.control_client_timeout_s, c.in.size());
          c.out =
              fmt::format("error: no whole command line within {} s\n", box_.cfg.control_client_timeout_s);
          c.state = Client::State::kWriting;
          c.deadline_ns = now + kWriteTimeoutNs;
        }
        if (c.state == Client::State::kWriting && c.out.rfind("refused", 0) == 0)
          log_refusal(c, c.out.substr(9, c.out.size() - 10));
      }
      if (c.state == Client::State::kWaiting) {
        loop::CommandResult res;
        if (have_snap && loop::find_command_result(snap, c.id, &res)) {
          if (res.error == loop::CommandError::kOk) {
            log_->info("operator command accepted: {}", c.line);
            c.out = "ok\n";
          } else {
            c.out = fmt::format(
                "refused: {}{}\n", loop::command_error_name(res.error),
                res.error == loop::CommandError::kStillLatched
                    ? " (" + loop::describe_still_latched(res.detail, snap.n_pools, snap.n_gates) + ")"
                    : std::string());
            log_refusal(c, loop::command_error_name(res.error));
          }
          c.state = Client::State::kWriting;
          c.deadline_ns = now + kWriteTimeoutNs;
        } else if (now > c.deadline_ns) {
          log_->warn("operator command not answered by the loop within {} s: {}",
                     1e-9 * static_cast<double>(kAnswerTimeoutNs), c.line);
          c.out = "error: the loop did not answer (is it running?)\n";
          c.state = Client::State::kWriting;
          c.deadline_ns = now + kWriteTimeoutNs;
        }
      }
      if (c.state == Client::State::kWriting) {
        // Never SIGPIPE: a client that is gone only costs its connection.
        const ssize_t n =
            ::send(c.fd, c.out.data() + c.sent, c.out.size() - c.sent, MSG_NOSIGNAL | MSG_DONTWAIT);
        if (n > 0) c.sent += static_cast<std::size_t>(n);
        const bool fatal = n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR;
        if (c.sent == c.out.size() || fatal) {
          gone.push_back(k);
        } else if (now > c.deadline_ns) {
          ++timed_out_;
          log_->warn("operator socket: a client did not take its answer within {} s; disconnected",
                     1e-9 * static_cast<double>(kWriteTimeoutNs));
          gone.push_back(k);
        }
      }
    }
    std::sort(gone.begin(), gone.end());
    gone.erase(std::unique(gone.begin(), gone.end()), gone.end());
    for (auto it = gone.rbegin(); it != gone.rend(); ++it) {
      ::close(clients[*it].fd);
      clients.erase(clients.begin() + static_cast<std::ptrdiff_t>(*it));
    }
    if ((pfd[0].revents & POLLIN) != 0) {
      for (;;) {
        const int c = ::accept4(fd_, nullptr, nullptr, SOCK_CLOEXEC | SOCK_NONBLOCK);
        if (c < 0) break;
        if (clients.size() >= max_clients) {
          // Make room: drop the client idle longest among those still sending their line (one that
          // waits for the loop or takes its answer is served to the end).
          auto victim = clients.end();
          for (auto it = clients.begin(); it != clients.end(); ++it)
            if (it->state == Client::State::kReading &&
                (victim == clients.end() || it->last_ns < victim->last_ns))
              victim = it;
          if (victim == clients.end()) {
            const char busy[] = "error: too many operator clients at once; try again\n";
            (void)::send(c, busy, sizeof busy - 1, MSG_NOSIGNAL | MSG_DONTWAIT);
            ::close(c);
            ++evicted_;
            continue;
          }
          const char bye[] = "error: disconnected to make room for another operator client\n";
          (void)::send(victim->fd, bye, sizeof bye - 1, MSG_NOSIGNAL | MSG_DONTWAIT);
          ::close(victim->fd);
          clients.erase(victim);
          ++evicted_;
          log_->warn(
              "operator socket: {} clients at once (control.max_clients); the longest idle was dropped",
              max_clients);
        }
        Client nc;
        nc.fd = c;
        nc.accepted_ns = nc.last_ns = now;
        clients.push_back(std::move(nc));
      }
    }
  }
  for (auto& c : clients) ::close(c.fd);
}

}  // namespace acequia::runtime
