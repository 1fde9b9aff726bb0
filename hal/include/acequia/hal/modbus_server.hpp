#pragma once
// The server side of Modbus, shared by the firmware's SCADA server and the simulated rig's devices:
//  - `respond()`: one request PDU in, one response PDU out (FC 3, 4, 6, 16 on a register table; a
//    write is offered to a check first; everything else, including function codes >= 0x80, gets
//    the right exception). Pure, no I/O: unit-testable and fuzzable at thousands of inputs a second.
//  - `ModbusTcpServer`: the TCP side (Modbus Messaging on TCP/IP, MBAP framing). It listens on one
//    IPv4 address, frames requests itself from non-blocking reads (a client that trickles a request
//    holds only its own connection), answers through a handler, bounds clients in all and per peer
//    address (`admit_connection`: a newcomer takes the place only of a connection of its own
//    address or of one idle for evict_idle_after_s, else it is refused, so an active client is
//    never dropped for newcomers), drops idle clients, clients that do not complete a request in
//    time and clients that do not read their replies, and never raises SIGPIPE. Its owner calls
//    serve() from a thread of its own.
#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <span>
#include <string>
#include <vector>

namespace acequia::hal::mb {

inline constexpr std::uint8_t kFcReadHolding = 0x03, kFcReadInput = 0x04, kFcWriteSingle = 0x06,
                              kFcWriteMultiple = 0x10;
inline constexpr std::uint8_t kExIllegalFunction = 0x01, kExIllegalAddress = 0x02, kExIllegalValue = 0x03,
                              kExServerFailure = 0x04, kExBusy = 0x06, kExGatewayTarget = 0x0B;
inline constexpr std::size_t kMaxPdu = 253;     // function code + data
inline constexpr std::size_t kMbapBytes = 7;    // transaction, protocol, length, unit id
inline constexpr std::size_t kMaxTcpAdu = 260;  // MBAP + PDU
inline constexpr int kMaxReadRegisters = 125, kMaxWriteRegisters = 123;

struct RegisterTable {
  const std::uint16_t* input = nullptr;  // FC 4
  int n_input = 0;
  std::uint16_t* holding = nullptr;  // FC 3 (read), FC 6 / 16 (write)
  int n_holding = 0;
};

// A decoded write: FC 6 is one register, FC 16 several. The check returns 0 to accept (the values
// are then stored into the table and the normal echo is sent) or an exception code. nullptr: every
// in-range write is accepted.
using WriteCheck = std::function<std::uint8_t(int addr, const std::uint16_t* values, int n)>;

// An exception response PDU for function `fc`: (fc | 0x80, code). 2 bytes.
std::size_t exception_pdu(std::uint8_t fc, std::uint8_t code, std::uint8_t* out) noexcept;

// The response PDU to request PDU `req` (n bytes, function code first) on `t`; `out` has room for
// kMaxPdu bytes. Returns its length (always >= 2). Malformed requests get ILLEGAL_DATA_VALUE,
// unknown functions (and function codes >= 0x80, which are not requests) ILLEGAL_FUNCTION,
// registers outside the table ILLEGAL_DATA_ADDRESS.
std::size_t respond(const RegisterTable& t, const std::uint8_t* req, std::size_t n, std::uint8_t* out,
                    const WriteCheck& check = nullptr);

// ---- TCP ----
// Who makes room for a new connection (pure; ModbusTcpServer::accept_new follows it). A
// connection is *idle* since its last complete request, or since it connected if it never sent
// one (*never used*).
//  - The newcomer's address holds max_per_peer connections: one of that address's own makes room
//    (never used first, then the longest idle), whatever the others do. An address can only ever
//    push out its own connections.
//  - Otherwise, the server holds max_clients: a connection of the newcomer's own address, or one
//    idle longer than evict_idle_after_s, makes room (never used first, then the longest idle); if
//    there is none, the newcomer is refused. A client that completes a request at least every
//    evict_idle_after_s is therefore never dropped for a newcomer of another address, and per-peer
//    caps cannot be pooled: connections from many addresses make room only among the idle.
//  - Otherwise the newcomer is admitted.
struct ConnectionView {
  std::uint32_t addr = 0;          // the peer's IPv4 address (any fixed byte order)
  bool used = false;               // has completed a request
  std::int64_t idle_since_ns = 0;  // its last complete request, or its connect time if never used
};
struct Admission {
  bool admit = false;
  std::ptrdiff_t evict = -1;  // the index of the connection that makes room; -1: none
};
Admission admit_connection(std::span<const ConnectionView> clients, std::uint32_t addr, std::int64_t now_ns,
                           int max_clients, int max_per_peer, double evict_idle_after_s) noexcept;

struct TcpServerConfig {
  std::string bind = "127.0.0.1";  // IPv4 literal ("0.0.0.0": every interface)
  int port = 502;
  int max_clients = 4;
  int max_clients_per_peer = 2;
  double evict_idle_after_s = 10.0;  // at max_clients, only a connection idle this long makes room
  double idle_timeout_s = 60.0;      // a client silent this long is disconnected
  double request_timeout_s = 0.5;    // a request begun must be complete within this
  int send_buffer_bytes = 16384;     // small: a client that does not read is found quickly
  double send_timeout_s = 0.5;
};

struct TcpServerCounters {
  std::uint64_t accepted = 0, refused = 0, evicted = 0, idle_dropped = 0, slow_dropped = 0, malformed = 0,
                not_reading = 0, requests = 0;
};

class ModbusTcpServer {
 public:
  // Request handler: unit id, request PDU, room for the response PDU (kMaxPdu); returns the
  // response PDU's length, or 0 to send nothing (a device that stays silent).
  using Handler = std::function<std::size_t(std::uint8_t unit, const std::uint8_t* pdu, std::size_t n,
                                            std::uint8_t* out, const std::string& peer)>;
  // Log lines (connects, drops, malformed headers); level as spdlog: 2 info, 3 warn. The server
  // rate-limits them: at most 20 a second, the rest counted into the next line.
  using Log = std::function<void(int level, const std::string& line)>;
  // A handler may answer later (the SCADA server answers a write once the loop has applied it and
  // it is on disk): it returns kDeferReply, and the server keeps the request's header and reads
  // nothing more from that client until the answer is sent (the other clients are served
  // meanwhile). On every serve() the server asks resume(ticket, out) -- ticket: current_ticket()
  // during the handler's call -- which returns kDeferReply while still waiting, else the response
  // PDU's length (0: send nothing). resume(ticket, nullptr): the client is gone, forget it.
  static constexpr std::size_t kDeferReply = static_cast<std::size_t>(-1);
  using Resume = std::function<std::size_t(std::uint64_t ticket, std::uint8_t* out)>;

  ModbusTcpServer() = default;
  ~ModbusTcpServer();
  ModbusTcpServer(const ModbusTcpServer&) = delete;
  ModbusTcpServer& operator=(const ModbusTcpServer&) = delete;

  bool listen(const TcpServerConfig& c, Handler h, Log log, std::string* err);
  void set_resume(Resume r) { resume_ = std::move(r); }
  // The ticket of the request being handled (valid inside the handler).
  [[nodiscard]] std::uint64_t current_ticket() const noexcept { return ticket_; }
  // Waits up to timeout_ms for activity and serves it; call in a loop on the owner's thread.
  void serve(int timeout_ms);
  void close_all();
  [[nodiscard]] std::size_t clients() const noexcept { return clients_.size(); }
  [[nodiscard]] const TcpServerCounters& counters() const noexcept { return n_; }

 private:
  struct Client {
    int fd = -1;
    std::string peer, ip;
    std::uint32_t addr = 0;
    bool used = false;  // has completed a request
    std::int64_t last_ns = 0, first_byte_ns = 0;
    std::int64_t idle_since_ns = 0;  // last complete request (or connect time)
    std::array<std::uint8_t, kMaxTcpAdu> buf{};
    std::size_t have = 0;
    bool deferred = false;  // its request's answer comes later (kDeferReply)
    std::uint64_t ticket = 0;
    std::array<std::uint8_t, kMbapBytes> deferred_hdr{};
  };
  bool receive(Client& c, std::int64_t now);
  bool send_reply(Client& c, const std::uint8_t* hdr, std::uint8_t* reply, std::size_t pdu_len);
  bool resume(Client& c);
  void accept_new(std::int64_t now);
  void log(int level, const std::string& line);
  TcpServerConfig cfg_;
  Handler handler_;
  Resume resume_;
  std::uint64_t ticket_ = 0, last_ticket_ = 0;
  Log log_;
  int listen_fd_ = -1;
  std::vector<Client> clients_;
  TcpServerCounters n_;
  std::int64_t log_window_ns_ = 0;
  int logged_in_window_ = 0;
  std::uint64_t suppressed_ = 0;
};

}  // namespace acequia::hal::mb
