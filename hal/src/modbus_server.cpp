#include "acequia/hal/modbus_server.hpp"

#include <arpa/inet.h>
#include <fcntl.h>
#include <fmt/format.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>

#include "acequia/hal/command_box.hpp"  // mono_ns

namespace acequia::hal::mb {
namespace {
constexpr int kRequestsPerWake = 16;  // one client sending many requests cannot starve the others
constexpr int kLogsPerSecond = 20;
std::uint16_t be16(const std::uint8_t* p) {
  return static_cast<std::uint16_t>((p[0] << 8) | p[1]);
}
void put16(std::uint8_t* p, unsigned v) {
  p[0] = static_cast<std::uint8_t>(v >> 8);
  p[1] = static_cast<std::uint8_t>(v & 0xFF);
}
}  // namespace

std::size_t exception_pdu(std::uint8_t fc, std::uint8_t code, std::uint8_t* out) noexcept {
  out[0] = static_cast<std::uint8_t>(fc | 0x80U);
  out[1] = code;
  return 2;
}

std::size_t respond(const RegisterTable& t, const std::uint8_t* req, std::size_t n, std::uint8_t* out,
                    const WriteCheck& check) {
  if (n < 1) return exception_pdu(0, kExIllegalFunction, out);
  const std::uint8_t fc = req[0];
  auto ex = [&](std::uint8_t code) { return exception_pdu(fc, code, out); };
  switch (fc) {
    case kFcReadHolding:
    case kFcReadInput: {
      if (n != 5) return ex(kExIllegalValue);  // function, address, quantity: nothing more, nothing less
      const int addr = be16(req + 1), qty = be16(req + 3);
      if (qty < 1 || qty > kMaxReadRegisters) return ex(kExIllegalValue);
      const std::uint16_t* tab = fc == kFcReadHolding ? t.holding : t.input;
      const int size = fc == kFcReadHolding ? t.n_holding : t.n_input;
      if (tab == nullptr || addr + qty > size) return ex(kExIllegalAddress);
      out[0] = fc;
      out[1] = static_cast<std::uint8_t>(2 * qty);
      for (int i = 0; i < qty; ++i) put16(out + 2 + 2 * i, tab[addr + i]);
      return 2 + 2 * static_cast<std::size_t>(qty);
    }
    case kFcWriteSingle: {
      if (n != 5) return ex(kExIllegalValue);
      const int addr = be16(req + 1);
      const std::uint16_t v = be16(req + 3);
      if (t.holding == nullptr || addr >= t.n_holding) return ex(kExIllegalAddress);
      if (check)
        if (const std::uint8_t e = check(addr, &v, 1); e != 0) return ex(e);
      t.holding[addr] = v;
      std::memcpy(out, req, 5);  // the echo
      return 5;
    }
    case kFcWriteMultiple: {
      if (n < 6) return ex(kExIllegalValue);
      const int addr = be16(req + 1), qty = be16(req + 3), bytes = req[5];
      if (qty < 1 || qty > kMaxWriteRegisters || bytes != 2 * qty || n != 6 + static_cast<std::size_t>(bytes))
        return ex(kExIllegalValue);
      if (t.holding == nullptr || addr + qty > t.n_holding) return ex(kExIllegalAddress);
      std::array<std::uint16_t, kMaxWriteRegisters> v{};
      for (int i = 0; i < qty; ++i) v[static_cast<std::size_t>(i)] = be16(req + 6 + 2 * i);
      if (check)
        if (const std::uint8_t e = check(addr, v.data(), qty); e != 0) return ex(e);
      for (int i = 0; i < qty; ++i) t.holding[addr + i] = v[static_cast<std::size_t>(i)];
      out[0] = fc;
      put16(out + 1, static_cast<unsigned>(addr));
      put16(out + 3, static_cast<unsigned>(qty));
      return 5;
    }
    default:
      // Including 0x80..0xFF: those are exception codes, not requests; never echo them as if served.
      return ex(kExIllegalFunction);
  }
}

// ---------------------------------------------------------------------------------------------

Admission admit_connection(std::span<const ConnectionView> clients, std::uint32_t addr, std::int64_t now_ns,
                           int max_clients, int max_per_peer, double evict_idle_after_s) noexcept {
  const auto idle_ns = static_cast<std::int64_t>(evict_idle_after_s * 1e9);
  long from_peer = 0;
  for (const ConnectionView& c : clients) from_peer += c.addr == addr ? 1 : 0;
  const bool peer_full = from_peer >= max_per_peer;
  const bool server_full = static_cast<long>(clients.size()) >= max_clients;
  if (!peer_full && !server_full) return Admission{true, -1};
  // Never used before used, then the one idle since the longest.
  auto idler = [](const ConnectionView& a, const ConnectionView& b) {
    return a.used != b.used ? !a.used : a.idle_since_ns < b.idle_since_ns;
  };
  std::ptrdiff_t v = -1;
  for (std::size_t i = 0; i < clients.size(); ++i) {
    const ConnectionView& c = clients[i];
    const bool own = c.addr == addr;
    const bool may = peer_full ? own : own || now_ns - c.idle_since_ns > idle_ns;
    if (may && (v < 0 || idler(c, clients[static_cast<std::size_t>(v)]))) v = static_cast<std::ptrdiff_t>(i);
  }
  return v < 0 ? Admission{false, -1} : Admission{true, v};
}

ModbusTcpServer::~ModbusTcpServer() {
  close_all();
}

void ModbusTcpServer::log(int level, const std::string& line) {
  if (!log_) return;
  const std::int64_t t = mono_ns();
  if (t - log_window_ns_ > 1'000'000'000LL) {
    log_window_ns_ = t;
    logged_in_window_ = 0;
  }
  if (logged_in_window_ >= kLogsPerSecond) {
    ++suppressed_;
    return;
  }
  ++logged_in_window_;
  log_(level, suppressed_ > 0 ? fmt::format("{} ({} more lines not logged)", line, suppressed_) : line);
  suppressed_ = 0;
}

bool ModbusTcpServer::listen(const TcpServerConfig& c, Handler h, Log log, std::string* err) {
  cfg_ = c;
  handler_ = std::move(h);
  log_ = std::move(log);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(static_cast<std::uint16_t>(c.port));
  if (::inet_pton(AF_INET, c.bind.c_str(), &a.sin_addr) != 1) {
    *err = fmt::format("'{}' is not an IPv4 address", c.bind);
    return false;
  }
  listen_fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
  const int one = 1;
  if (listen_fd_ >= 0) ::setsockopt(listen_fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
  if (listen_fd_ < 0 || ::bind(listen_fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 ||
      ::listen(listen_fd_, 16) != 0) {
    const int e = errno;
    *err = fmt::format("cannot listen on {}:{} (Modbus TCP): {}{}", c.bind, c.port, std::strerror(e),
                       e == EACCES && c.port < 1024 ? " (ports below 1024 need CAP_NET_BIND_SERVICE)" : "");
    if (listen_fd_ >= 0) ::close(listen_fd_);
    listen_fd_ = -1;
    return false;
  }
  return true;
}

void ModbusTcpServer::close_all() {
  for (auto& c : clients_) ::close(c.fd);
  clients_.clear();
  if (listen_fd_ >= 0) ::close(listen_fd_);
  listen_fd_ = -1;
}

// Reads what the client has sent (never waiting), frames requests by their MBAP header and serves
// each complete one. False: drop the client.
bool ModbusTcpServer::send_reply(Client& c, const std::uint8_t* hdr, std::uint8_t* reply, std::size_t pdu_len) {
  std::memcpy(reply, hdr, 4);  // transaction and protocol ids
  put16(reply + 4, static_cast<unsigned>(pdu_len + 1));
  reply[6] = hdr[6];
  const std::size_t total = kMbapBytes + pdu_len;
  const ssize_t s = ::send(c.fd, reply, total, MSG_NOSIGNAL);
  if (s != static_cast<ssize_t>(total)) {
    // The client does not read its replies (the send timed out) or is gone: drop it, so it can
    // neither stall this thread nor hold a client slot.
    ++n_.not_reading;
    log(3, fmt::format("Modbus TCP: {} not reading its replies, disconnected", c.peer));
    return false;
  }
  return true;
}

// A deferred answer, if it is ready: sent, and the client is read again. False: drop the client.
bool ModbusTcpServer::resume(Client& c) {
  std::array<std::uint8_t, kMaxTcpAdu> reply{};
  const std::size_t rl = resume_ ? resume_(c.ticket, reply.data() + kMbapBytes) : 0;
  if (rl == kDeferReply) return true;
  c.deferred = false;
  return rl == 0 || send_reply(c, c.deferred_hdr.data(), reply.data(), rl);
}

bool ModbusTcpServer::receive(Client& c, std::int64_t now) {
  for (int served = 0; served < kRequestsPerWake && !c.deferred; ++served) {
    const std::size_t frame = kMbapBytes - 1 + (c.have >= 6 ? be16(c.buf.data() + 4) : 0);
    const std::size_t want = c.have < kMbapBytes ? kMbapBytes - c.have : frame - c.have;
    const ssize_t r = ::recv(c.fd, c.buf.data() + c.have, want, MSG_DONTWAIT);
    if (r == 0) return false;  // closed by the client
    if (r < 0) {
      if (errno == EINTR) continue;
      if (errno != EAGAIN && errno != EWOULDBLOCK) return false;
      break;  // nothing more for now
    }
    if (c.have == 0) c.first_byte_ns = now;
    c.have += static_cast<std::size_t>(r);
    c.last_ns = now;
    if (c.have == kMbapBytes) {
      const unsigned proto = be16(c.buf.data() + 2), length = be16(c.buf.data() + 4);
      if (proto != 0 || length < 2 || length + 6 > c.buf.size()) {
        ++n_.malformed;
        log(3,
            fmt::format(
                "Modbus TCP: {} sent a malformed Modbus TCP header (protocol id {}, length {}), disconnected",
                c.peer, proto, length));
        return false;
      }
    }
    if (c.have < kMbapBytes || c.have < kMbapBytes - 1 + be16(c.buf.data() + 4)) continue;
    // A whole request: MBAP (transaction, protocol, length, unit) + PDU. The client is active.
    c.used = true;
    c.idle_since_ns = now;
    const std::size_t pdu_len = c.have - kMbapBytes;
    std::array<std::uint8_t, kMaxTcpAdu> reply{};
    ++n_.requests;
    ticket_ = ++last_ticket_;
    const std::size_t rl =
        handler_(c.buf[6], c.buf.data() + kMbapBytes, pdu_len, reply.data() + kMbapBytes, c.peer);
    c.have = 0;
    if (rl == kDeferReply) {  // answered later (resume); nothing more is read from it until then
      c.deferred = true;
      c.ticket = ticket_;
      std::memcpy(c.deferred_hdr.data(), c.buf.data(), kMbapBytes);
      return true;
    }
    if (rl == 0) continue;  // the device stays silent
    if (!send_reply(c, c.buf.data(), reply.data(), rl)) return false;
  }
  if (c.have > 0 && static_cast<double>(now - c.first_byte_ns) * 1e-9 > cfg_.request_timeout_s) {
    ++n_.slow_dropped;
    log(3, fmt::format("Modbus TCP: {} sent {} bytes of a request and not the rest within {} s, disconnected",
                       c.peer, c.have, cfg_.request_timeout_s));
    return false;
  }
  return true;
}

void ModbusTcpServer::accept_new(std::int64_t now) {
  for (;;) {
    sockaddr_in sa{};
    socklen_t sl = sizeof(sa);
    const int fd = ::accept4(listen_fd_, reinterpret_cast<sockaddr*>(&sa), &sl, SOCK_CLOEXEC | SOCK_NONBLOCK);
    if (fd < 0) return;
    char ip[INET_ADDRSTRLEN] = "?";
    ::inet_ntop(AF_INET, &sa.sin_addr, ip, sizeof(ip));
    const std::string peer = fmt::format("{}:{}", ip, ntohs(sa.sin_port));
    const std::uint32_t addr = sa.sin_addr.s_addr;
    std::vector<ConnectionView> views;
    views.reserve(clients_.size());
    for (const Client& c : clients_) views.push_back(ConnectionView{c.addr, c.used, c.idle_since_ns});
    const auto from_peer =
        std::count_if(clients_.begin(), clients_.end(), [&](const Client& c) { return c.addr == addr; });
    const bool peer_full = from_peer >= cfg_.max_clients_per_peer;
    const Admission a = admit_connection(views, addr, now, cfg_.max_clients, cfg_.max_clients_per_peer,
                                         cfg_.evict_idle_after_s);
    if (!a.admit) {
      ++n_.refused;
      log(3,
          fmt::format("Modbus TCP: {} clients (the limit), none from {} and none idle for {} s: {} refused",
                      clients_.size(), ip, cfg_.evict_idle_after_s, peer));
      ::close(fd);
      continue;
    }
    if (a.evict >= 0) {
      const auto victim = clients_.begin() + a.evict;
      ++n_.evicted;
      log(3, fmt::format("Modbus TCP: {} clients{} (the limit): {} ({}) disconnected for {}",
                         peer_full ? from_peer : static_cast<long>(clients_.size()),
                         peer_full ? fmt::format(" from {}", ip) : std::string(), victim->peer,
                         victim->used ? fmt::format("idle {:.1f} s",
                                                    1e-9 * static_cast<double>(now - victim->idle_since_ns))
                                      : fmt::format("never used, connected {:.1f} s ago",
                                                    1e-9 * static_cast<double>(now - victim->idle_since_ns)),
                         peer));
      if (victim->deferred && resume_) resume_(victim->ticket, nullptr);
      ::close(victim->fd);
      clients_.erase(victim);
    }
    const timeval tv{
        static_cast<time_t>(cfg_.send_timeout_s),
        static_cast<suseconds_t>(
            1e6 * (cfg_.send_timeout_s - static_cast<double>(static_cast<time_t>(cfg_.send_timeout_s))))};
    ::setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
    ::setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &cfg_.send_buffer_bytes, sizeof cfg_.send_buffer_bytes);
    const int one = 1;
    ::setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    // Replies are sent whole (blocking up to the send timeout); receiving stays non-blocking.
    ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) & ~O_NONBLOCK);
    ++n_.accepted;
    log(2, fmt::format("Modbus TCP: client {} connected ({} connected)", peer, clients_.size() + 1));
    Client c;
    c.fd = fd;
    c.peer = peer;
    c.ip = ip;
    c.addr = addr;
    c.last_ns = now;
    c.idle_since_ns = now;
    clients_.push_back(c);
  }
}

void ModbusTcpServer::serve(int timeout_ms) {
  if (listen_fd_ < 0) return;
  std::vector<pollfd> pfd;
  pfd.reserve(clients_.size() + 1);
  pfd.push_back(pollfd{listen_fd_, POLLIN, 0});
  bool deferred = false;
  for (const auto& c : clients_) {
    // A client waiting for a deferred answer is not read (only its hang-up is seen).
    pfd.push_back(pollfd{c.fd, static_cast<short>(c.deferred ? 0 : POLLIN), 0});
    deferred = deferred || c.deferred;
  }
  const int rc = ::poll(pfd.data(), pfd.size(), deferred ? std::min(timeout_ms, 5) : timeout_ms);
  if (rc < 0 && errno != EINTR) return;
  const std::int64_t now = mono_ns();
  std::vector<std::size_t> gone;
  for (std::size_t k = 0; k < clients_.size(); ++k) {
    Client& c = clients_[k];
    const short ev = pfd[k + 1].revents;
    if (c.deferred) {
      if ((ev & (POLLHUP | POLLERR)) != 0) {
        if (resume_) resume_(c.ticket, nullptr);  // gone before its answer
        gone.push_back(k);
        continue;
      }
      if (!resume(c)) {
        gone.push_back(k);
        continue;
      }
      if (c.deferred) continue;
    }
    if ((ev & (POLLIN | POLLHUP | POLLERR)) != 0 || c.have > 0) {
      if (!receive(c, now)) gone.push_back(k);
    } else if (static_cast<double>(now - c.last_ns) * 1e-9 > cfg_.idle_timeout_s) {
      ++n_.idle_dropped;
      log(2, fmt::format("Modbus TCP: {} idle for {} s, disconnected", c.peer, cfg_.idle_timeout_s));
      gone.push_back(k);
    }
  }
  for (auto it = gone.rbegin(); it != gone.rend(); ++it) {
    ::close(clients_[*it].fd);
    clients_.erase(clients_.begin() + static_cast<std::ptrdiff_t>(*it));
  }
  if ((pfd[0].revents & POLLIN) != 0) accept_new(now);
}

}  // namespace acequia::hal::mb
