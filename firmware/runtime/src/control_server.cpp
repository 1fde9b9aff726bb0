#include "acequia/runtime/control_server.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <poll.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>
#include <chrono>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <memory>
#include <thread>

#include "acequia/runtime/operator_command.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/status_text.hpp"

namespace acequia::runtime {
namespace {
// A reader waits up to this long for a consistent copy of the loop's snapshot (Seqlock::read_waiting).
constexpr std::chrono::milliseconds kSnapshotWait{100};
}  // namespace
namespace {
constexpr std::int64_t kAnswerTimeoutNs = 10'000'000'000;  // the loop must have applied a command by then
constexpr std::int64_t kWriteTimeoutNs = 5'000'000'000;    // a client must take its answer within this
constexpr std::int64_t kRefusalLogWindowNs = 1'000'000'000;
constexpr int kRefusalsLoggedPerWindow = 20;
// How long an applied command or a status waits for the state keeper before it is answered that
// the change is not (yet) on disk.
constexpr std::int64_t kDurableTimeoutNs = 5'000'000'000;
// A client over the limit: its line is read (for at most this long) before it is told to try again.
constexpr std::int64_t kRefuseReadNs = 1'000'000'000;
// A client still sending its line is dropped for a newcomer only once idle this long.
constexpr std::int64_t kEvictIdleNs = 500'000'000;
// Connections over the limit being read before their refusal (file descriptors are bounded).
constexpr std::size_t kMaxRefusing = 64;
constexpr const char* kBusy = "error: too many operator clients at once; try again\n";
}  // namespace

struct ControlServer::Client {
  int fd = -1;
  // kReading a line -> kWaiting for the loop's verdict -> kDurable until the keeper saved it ->
  // kWriting the answer. kRefusing: over the client limit, its line is read and then refused.
  enum class State : std::uint8_t {
    kReading,
    kWaiting,
    kDurable,
    kWriting,
    kRefusing
  } state = State::kReading;
  std::int64_t accepted_ns = 0, last_ns = 0, deadline_ns = 0;
  std::string in, out, line;
  std::size_t sent = 0;
  std::uint32_t id = 0;
  std::uint64_t need_gen = 0;  // kDurable: the state generation that must be on disk
  bool is_status = false;      // kDurable: a status, formatted from `snap` once durable
  std::unique_ptr<loop::Snapshot> snap;
};

ControlServer::ControlServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                             std::shared_ptr<spdlog::logger> log, StateKeeper* keeper)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)), keeper_(keeper) {}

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
  // The socket's lock (<socket>.lock, taken by the caller) is held by now: no other running
  // controller owns this path, so what is there is a leftover of one that died.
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
  struct stat st {};
  if (::stat(path.c_str(), &st) == 0) {
    bound_dev_ = static_cast<unsigned long>(st.st_dev);
    bound_ino_ = static_cast<unsigned long>(st.st_ino);
  }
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
  // Only the socket this server bound: never one another process put at the same path.
  struct stat st {};
  if (::stat(box_.cfg.socket_path.c_str(), &st) == 0 && static_cast<unsigned long>(st.st_dev) == bound_dev_ &&
      static_cast<unsigned long>(st.st_ino) == bound_ino_)
    ::unlink(box_.cfg.socket_path.c_str());
}

void ControlServer::on_line(Client& c, std::int64_t now) {
  c.line = c.in.substr(0, c.in.find('\n'));
  const OperatorRequest r = parse_operator_line(c.line, box_.site, box_.cfg.loop);
  c.state = Client::State::kWriting;
  c.deadline_ns = now + kWriteTimeoutNs;
  if (r.kind == OperatorRequest::Kind::kStatus) {
    c.snap = std::make_unique<loop::Snapshot>();
    if (!bus_.read_waiting(c.snap.get(), kSnapshotWait)) {
      c.out = bus_.published() ? "error: the loop's state could not be read in time; try again\n"
                               : "error: no snapshot yet\n";
      return;
    }
    // What status shows (latched faults, setpoints) is on disk first.
    c.is_status = true;
    c.need_gen = c.snap->state_gen;
    c.state = Client::State::kDurable;
    c.deadline_ns = now + kDurableTimeoutNs;
    if (keeper_ != nullptr && keeper_->durable_gen() < c.need_gen) keeper_->nudge();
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

// run()'s state: the clients, the poll set, the refusal log's window.
struct ControlServer::Serving {
  std::vector<Client> clients;
  std::vector<pollfd> pfd;
  std::int64_t refusal_window_ns = 0;
  int refusals_logged = 0;
  std::uint64_t refusals_suppressed = 0;
  std::int64_t timeout_ns = 0;
  std::size_t max_clients = 0;
  loop::Snapshot snap;
};

void ControlServer::log_refusal(Serving& s, const Client& c, const std::string& why) {
  const std::int64_t t = mono_ns();
  if (t - s.refusal_window_ns > kRefusalLogWindowNs) {
    s.refusal_window_ns = t;
    s.refusals_logged = 0;
  }
  if (s.refusals_logged < kRefusalsLoggedPerWindow) {
    ++s.refusals_logged;
    log_->warn("operator command refused: {}: {}{}", c.line, why,
               s.refusals_suppressed > 0
                   ? fmt::format(" ({} more refusals not logged)", s.refusals_suppressed)
                   : "");
    s.refusals_suppressed = 0;
  } else {
    ++s.refusals_suppressed;
  }
}

bool ControlServer::poll_set(Serving& s) {
  bool waiting = false;
  s.pfd.clear();
  s.pfd.push_back(pollfd{fd_, POLLIN, 0});
  for (const auto& c : s.clients) {
    const short ev = c.state == Client::State::kReading || c.state == Client::State::kRefusing ? POLLIN
                     : c.state == Client::State::kWriting                                      ? POLLOUT
                                                                                               : 0;
    waiting = waiting || c.state == Client::State::kWaiting || c.state == Client::State::kDurable;
    s.pfd.push_back(pollfd{c.fd, ev, 0});
  }
  return waiting;
}

bool ControlServer::read_refusing(Client& c, short rev, std::int64_t now) {
  // Over the limit: take its line (so closing sends a clean end, not a reset that would lose
  // the answer), then tell it to try again.
  if ((rev & (POLLIN | POLLHUP | POLLERR)) != 0) {
    char buf[256];
    const ssize_t n = ::recv(c.fd, buf, sizeof buf, MSG_DONTWAIT);
    if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)) return false;
    if (n > 0) c.in.append(buf, static_cast<std::size_t>(n));
  }
  if (c.in.find('\n') != std::string::npos || c.in.size() > kMaxOperatorLine + 1 ||
      now - c.accepted_ns > kRefuseReadNs) {
    c.out = kBusy;
    c.state = Client::State::kWriting;
    c.deadline_ns = now + kWriteTimeoutNs;
  }
  return true;
}

bool ControlServer::read_line(Serving& s, Client& c, short rev, std::int64_t now) {
  if ((rev & (POLLIN | POLLHUP | POLLERR)) != 0) {
    char buf[256];
    const ssize_t n = ::recv(c.fd, buf, sizeof buf, MSG_DONTWAIT);
    if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)) {
      return false;  // closed before a whole line: nothing to answer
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
  } else if (now - c.accepted_ns > s.timeout_ns) {
    ++timed_out_;
    log_->warn("operator socket: a client sent no whole command line within {} s ({} bytes); disconnected",
               box_.cfg.control_client_timeout_s, c.in.size());
    c.out = fmt::format("error: no whole command line within {} s\n", box_.cfg.control_client_timeout_s);
    c.state = Client::State::kWriting;
    c.deadline_ns = now + kWriteTimeoutNs;
  }
  if (c.state == Client::State::kWriting && c.out.rfind("refused", 0) == 0)
    log_refusal(s, c, c.out.substr(9, c.out.size() - 10));
  return true;
}

void ControlServer::await_verdict(Serving& s, Client& c, bool have_snap, std::int64_t now) {
  const loop::Snapshot& snap = s.snap;
  loop::CommandResult res;
  if (have_snap && loop::find_command_result(snap, c.id, &res)) {
    if (res.error == loop::CommandError::kOk) {
      // Applied; answered once it is on disk (the snapshot that carries the verdict carries
      // the command's state generation).
      c.need_gen = snap.state_gen;
      c.state = Client::State::kDurable;
      c.deadline_ns = now + kDurableTimeoutNs;
      if (keeper_ != nullptr && keeper_->durable_gen() < c.need_gen) keeper_->nudge();
    } else {
      c.out =
          fmt::format("refused: {}{}\n", loop::command_error_name(res.error),
                      res.error == loop::CommandError::kStillLatched
                          ? " (" + loop::describe_still_latched(res.detail, snap.n_pools, snap.n_gates) + ")"
                          : std::string());
      log_refusal(s, c, loop::command_error_name(res.error));
    }
    if (c.state == Client::State::kWaiting) {
      c.state = Client::State::kWriting;
      c.deadline_ns = now + kWriteTimeoutNs;
    }
  } else if (now > c.deadline_ns) {
    log_->warn("operator command not answered by the loop within {} s: {}",
               1e-9 * static_cast<double>(kAnswerTimeoutNs), c.line);
    c.out = "error: the loop did not answer (is it running?)\n";
    c.state = Client::State::kWriting;
    c.deadline_ns = now + kWriteTimeoutNs;
  }
}

void ControlServer::await_durable(Client& c, std::int64_t now) {
  const bool durable = keeper_ == nullptr || keeper_->durable_gen() >= c.need_gen;
  const bool failed = !durable && keeper_->failed_gen() >= c.need_gen;
  if (durable || failed || now > c.deadline_ns) {
    const StateKeeper::Stats ks = keeper_ != nullptr ? keeper_->stats() : StateKeeper::Stats{};
    const std::string why = failed ? ks.last_error
                                   : fmt::format("the save did not complete within {} s",
                                                 1e-9 * static_cast<double>(kDurableTimeoutNs));
    if (c.is_status) {
      c.out = format_status(*c.snap, box_.site);
      if (keeper_ != nullptr)
        c.out += durable ? fmt::format("state: durable (save #{}; {} saves, {} failed)\n", ks.seq, ks.saves,
                                       ks.failures)
                         : fmt::format(
                               "state: NOT SAVED: what is shown may not survive a restart: {} "
                               "({} saves, {} failed)\n",
                               why, ks.saves, ks.failures);
      if (extra_)
        for (const auto& l : extra_()) c.out += l + "\n";
      c.snap.reset();
    } else if (durable) {
      log_->info("operator command accepted: {}", c.line);
      c.out = "ok\n";
    } else {
      log_->warn("operator command applied but not saved: {}: {}", c.line, why);
      c.out = fmt::format("error: applied, but not saved to {}: {}; it would not survive a restart\n",
                          keeper_->path(), why);
    }
    c.state = Client::State::kWriting;
    c.deadline_ns = now + kWriteTimeoutNs;
  }
}

bool ControlServer::write_answer(Client& c, std::int64_t now) {
  // Never SIGPIPE: a client that is gone only costs its connection.
  const ssize_t n = ::send(c.fd, c.out.data() + c.sent, c.out.size() - c.sent, MSG_NOSIGNAL | MSG_DONTWAIT);
  if (n > 0) c.sent += static_cast<std::size_t>(n);
  const bool fatal = n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR;
  if (c.sent == c.out.size() || fatal) return false;
  if (now > c.deadline_ns) {
    ++timed_out_;
    log_->warn("operator socket: a client did not take its answer within {} s; disconnected",
               1e-9 * static_cast<double>(kWriteTimeoutNs));
    return false;
  }
  return true;
}

bool ControlServer::serve_client(Serving& s, Client& c, short rev, bool have_snap, std::int64_t now) {
  if (c.state == Client::State::kRefusing && !read_refusing(c, rev, now)) return false;
  if (c.state == Client::State::kReading && !read_line(s, c, rev, now)) return false;
  if (c.state == Client::State::kWaiting) await_verdict(s, c, have_snap, now);
  if (c.state == Client::State::kDurable) await_durable(c, now);
  if (c.state == Client::State::kWriting) return write_answer(c, now);
  return true;
}

bool ControlServer::make_room(Serving& s, int fd, std::int64_t now) {
  std::vector<Client>& clients = s.clients;
  // Make room: drop the client idle longest among those still sending their line, if it has
  // been idle for kEvictIdleNs (one that waits for the loop or takes its answer is served to
  // the end, and one that has just connected may be about to send its line).
  auto victim = clients.end();
  for (auto it = clients.begin(); it != clients.end(); ++it)
    if (it->state == Client::State::kReading && now - it->last_ns > kEvictIdleNs &&
        (victim == clients.end() || it->last_ns < victim->last_ns))
      victim = it;
  if (victim == clients.end()) {
    ++evicted_;
    if (clients.size() >= s.max_clients + kMaxRefusing) {  // even the refusals are at their limit
      (void)::send(fd, kBusy, std::strlen(kBusy), MSG_NOSIGNAL | MSG_DONTWAIT);
      ::close(fd);
      return false;
    }
    Client refused;  // read its line, then tell it to try again
    refused.fd = fd;
    refused.accepted_ns = refused.last_ns = now;
    refused.state = Client::State::kRefusing;
    clients.push_back(std::move(refused));
    return false;
  }
  const char bye[] = "error: disconnected to make room for another operator client\n";
  (void)::send(victim->fd, bye, sizeof bye - 1, MSG_NOSIGNAL | MSG_DONTWAIT);
  ::close(victim->fd);
  clients.erase(victim);
  ++evicted_;
  log_->warn("operator socket: {} clients at once (control.max_clients); the longest idle was dropped",
             s.max_clients);
  return true;
}

void ControlServer::accept_clients(Serving& s, std::int64_t now) {
  for (;;) {
    const int c = ::accept4(fd_, nullptr, nullptr, SOCK_CLOEXEC | SOCK_NONBLOCK);
    if (c < 0) break;
    const auto served =
        static_cast<std::size_t>(std::count_if(s.clients.begin(), s.clients.end(), [](const Client& x) {
          return x.state != Client::State::kRefusing;
        }));
    if (served >= s.max_clients && !make_room(s, c, now)) continue;
    Client nc;
    nc.fd = c;
    nc.accepted_ns = nc.last_ns = now;
    s.clients.push_back(std::move(nc));
  }
}

void ControlServer::run() {
  Serving s;
  s.timeout_ns = static_cast<std::int64_t>(box_.cfg.control_client_timeout_s * 1e9);
  s.max_clients = static_cast<std::size_t>(box_.cfg.control_max_clients);
  std::vector<Client>& clients = s.clients;
  while (!stop_) {
    const bool waiting = poll_set(s);
    const int rc = ::poll(s.pfd.data(), s.pfd.size(), waiting ? 5 : 100);
    if (rc < 0 && errno != EINTR) {
      log_->error("operator socket: poll: {}", std::strerror(errno));
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
      continue;
    }
    const std::int64_t now = mono_ns();
    const bool have_snap = waiting && bus_.read_waiting(&s.snap, kSnapshotWait);
    std::vector<std::size_t> gone;
    for (std::size_t k = 0; k < clients.size(); ++k)
      if (!serve_client(s, clients[k], s.pfd[k + 1].revents, have_snap, now)) gone.push_back(k);
    std::sort(gone.begin(), gone.end());
    gone.erase(std::unique(gone.begin(), gone.end()), gone.end());
    for (auto it = gone.rbegin(); it != gone.rend(); ++it) {
      ::close(clients[*it].fd);
      clients.erase(clients.begin() + static_cast<std::ptrdiff_t>(*it));
    }
    if ((s.pfd[0].revents & POLLIN) != 0) accept_clients(s, now);
  }
  for (auto& c : clients) ::close(c.fd);
}

}  // namespace acequia::runtime
