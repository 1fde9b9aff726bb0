// Modbus replies are checked before any value is used (docs/SAFETY.md, "Field buses"): the real
// client (LibmodbusIo over libmodbus, TCP) against an in-process hostile Modbus TCP peer on
// loopback that answers with the wrong unit id, MBAP lengths that lie (0xFFFF, 0, one short, one
// long), another protocol id, another function code, a wrong byte count, another transaction id,
// a truncated reply, a malformed exception and, for writes (FC 16), a wrong echo of the address or
// the quantity. Each must be refused and counted and never decoded; the same connection then reads
// the truth. The peer's lies carry a value (0.33 m) that no good reply has (0.80 m), so a decoded
// lie would be seen.
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include "acequia/hal/clock.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/field.hpp"
#include "acequia/hal/modbus_io.hpp"
#include "acequia/hal/modbus_link.hpp"

using namespace acequia;
using hal::MbError;

namespace {

enum class Lie : std::uint8_t {
  kNone,
  kUnitId,         // the reply names another unit
  kMbapFFFF,       // MBAP length 0xFFFF
  kMbapZero,       // MBAP length 0
  kMbapShort,      // MBAP length one less than the bytes that follow
  kMbapLong,       // MBAP length one more than the bytes that follow
  kProtocol0001,   // protocol id 1 (libmodbus 3.1.6 only refuses ids whose two bytes are both non-zero)
  kProtocolFF00,   // protocol id 0xFF00
  kFunction,       // FC 3 answered to FC 4
  kByteCountLess,  // byte count and data one register short (the MBAP length agrees)
  kByteCountMore,  // byte count and data one register long (the MBAP length agrees)
  kTransaction,    // another transaction id
  kTruncated,      // half a reply, then nothing
  kExceptionLong,  // an exception reply with a byte too many
  kExceptionZero,  // an exception reply with code 0
  kEchoAddress,    // FC 16 echo of another start address
  kEchoQuantity,   // FC 16 echo of another quantity
};

const char* lie_name(Lie l) {
  switch (l) {
    case Lie::kNone:
      return "none";
    case Lie::kUnitId:
      return "unit id";
    case Lie::kMbapFFFF:
      return "MBAP length 0xFFFF";
    case Lie::kMbapZero:
      return "MBAP length 0";
    case Lie::kMbapShort:
      return "MBAP length short";
    case Lie::kMbapLong:
      return "MBAP length long";
    case Lie::kProtocol0001:
      return "protocol id 0x0001";
    case Lie::kProtocolFF00:
      return "protocol id 0xFF00";
    case Lie::kFunction:
      return "function code";
    case Lie::kByteCountLess:
      return "byte count less";
    case Lie::kByteCountMore:
      return "byte count more";
    case Lie::kTransaction:
      return "transaction id";
    case Lie::kTruncated:
      return "truncated";
    case Lie::kExceptionLong:
      return "exception too long";
    case Lie::kExceptionZero:
      return "exception code 0";
    case Lie::kEchoAddress:
      return "FC16 echo address";
    case Lie::kEchoQuantity:
      return "FC16 echo quantity";
  }
  return "?";
}

unsigned be16(const std::uint8_t* p) {
  return (static_cast<unsigned>(p[0]) << 8) | p[1];
}

void put16(std::vector<std::uint8_t>& v, unsigned x) {
  v.push_back(static_cast<std::uint8_t>(x >> 8));
  v.push_back(static_cast<std::uint8_t>(x & 0xFF));
}

// A Modbus TCP server that tells the truth (0.80 m, status 0, counter 7 in input registers 0..3 of
// every unit) until told to lie, and then lies with 0.33 m.
class HostilePeer {
 public:
  HostilePeer() {
    fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = 0;
    const int one = 1;
    ::setsockopt(fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(fd_, 4) != 0) return;
    socklen_t l = sizeof a;
    ::getsockname(fd_, reinterpret_cast<sockaddr*>(&a), &l);
    port_ = ntohs(a.sin_port);
    th_ = std::thread([this] { serve(); });
  }
  ~HostilePeer() {
    stop_ = true;
    if (th_.joinable()) th_.join();
    ::close(fd_);
  }
  HostilePeer(const HostilePeer&) = delete;
  HostilePeer& operator=(const HostilePeer&) = delete;
  [[nodiscard]] int port() const { return port_; }
  void lie(Lie l) { lie_ = l; }
  [[nodiscard]] int requests() const { return requests_.load(); }

 private:
  static std::array<std::uint16_t, 4> regs(float level) {
    std::array<std::uint16_t, 4> r{};
    hal::codec::put_f32(level, hal::codec::WordOrder::kHighFirst, r.data());
    r[2] = 0;
    r[3] = 7;
    return r;
  }
  bool read_all(int c, std::uint8_t* p, std::size_t n) {
    std::size_t have = 0;
    while (have < n && !stop_) {
      pollfd pf{c, POLLIN, 0};
      if (::poll(&pf, 1, 50) <= 0) continue;
      const ssize_t r = ::recv(c, p + have, n - have, 0);
      if (r <= 0) return false;
      have += static_cast<std::size_t>(r);
    }
    return have == n;
  }
  void serve() {
    while (!stop_) {
      pollfd pf{fd_, POLLIN, 0};
      if (::poll(&pf, 1, 50) <= 0) continue;
      const int c = ::accept4(fd_, nullptr, nullptr, SOCK_CLOEXEC);
      if (c < 0) continue;
      const int one = 1;
      ::setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
      for (;;) {
        std::array<std::uint8_t, 260> req{};
        if (!read_all(c, req.data(), 7)) break;
        const unsigned len = be16(req.data() + 4);
        if (len < 2 || len > 253 || !read_all(c, req.data() + 7, len - 1)) break;
        ++requests_;
        const std::vector<std::uint8_t> rsp = answer(req.data(), 6 + len);
        if (!rsp.empty()) (void)::send(c, rsp.data(), rsp.size(), MSG_NOSIGNAL);
      }
      ::close(c);
    }
  }
  std::vector<std::uint8_t> answer(const std::uint8_t* q, std::size_t n) {
    (void)n;
    const Lie l = lie_.load();
    const unsigned tid = be16(q);
    const std::uint8_t unit = q[6], fc = q[7];
    const unsigned addr = be16(q + 8), qty = be16(q + 10);
    std::vector<std::uint8_t> pdu;
    const auto r = regs(l == Lie::kNone ? 0.80F : 0.33F);
    if (l == Lie::kExceptionLong || l == Lie::kExceptionZero) {
      pdu = {static_cast<std::uint8_t>(fc | 0x80),
             static_cast<std::uint8_t>(l == Lie::kExceptionZero ? 0 : 2)};
      if (l == Lie::kExceptionLong) pdu.push_back(0);
    } else if (fc == 0x03 || fc == 0x04) {
      unsigned k = qty;
      if (l == Lie::kByteCountLess) k = qty - 1;
      if (l == Lie::kByteCountMore) k = qty + 1;
      pdu.push_back(l == Lie::kFunction ? static_cast<std::uint8_t>(fc == 0x04 ? 0x03 : 0x04) : fc);
      pdu.push_back(static_cast<std::uint8_t>(2 * k));
      for (unsigned i = 0; i < k; ++i) put16(pdu, r[(addr + i) % 4]);
    } else if (fc == 0x10) {
      pdu.push_back(l == Lie::kFunction ? static_cast<std::uint8_t>(0x06) : fc);
      put16(pdu, l == Lie::kEchoAddress ? addr + 1 : addr);
      put16(pdu, l == Lie::kEchoQuantity ? qty - 1 : qty);
    } else {
      pdu = {static_cast<std::uint8_t>(fc | 0x80), 0x01};
    }
    unsigned mbap = static_cast<unsigned>(pdu.size()) + 1;
    if (l == Lie::kMbapFFFF) mbap = 0xFFFF;
    if (l == Lie::kMbapZero) mbap = 0;
    if (l == Lie::kMbapShort) mbap -= 1;
    if (l == Lie::kMbapLong) mbap += 1;
    std::vector<std::uint8_t> out;
    put16(out, l == Lie::kTransaction ? tid + 1 : tid);
    put16(out, l == Lie::kProtocol0001 ? 0x0001 : l == Lie::kProtocolFF00 ? 0xFF00 : 0);
    put16(out, mbap);
    out.push_back(l == Lie::kUnitId ? static_cast<std::uint8_t>(unit + 1) : unit);
    out.insert(out.end(), pdu.begin(), pdu.end());
    if (l == Lie::kTruncated) out.resize(out.size() / 2);
    return out;
  }
  int fd_ = -1, port_ = 0;
  std::atomic<bool> stop_{false};
  std::atomic<Lie> lie_{Lie::kNone};
  std::atomic<int> requests_{0};
  std::thread th_;
};

constexpr std::array kReadLies{Lie::kUnitId,        Lie::kMbapFFFF,      Lie::kMbapZero,     Lie::kMbapShort,
                               Lie::kMbapLong,      Lie::kProtocol0001,  Lie::kProtocolFF00, Lie::kFunction,
                               Lie::kByteCountLess, Lie::kByteCountMore, Lie::kTransaction,  Lie::kTruncated,
                               Lie::kExceptionLong, Lie::kExceptionZero};
constexpr std::array kWriteLies{Lie::kUnitId,    Lie::kMbapFFFF,     Lie::kMbapShort,   Lie::kProtocol0001,
                                Lie::kFunction,  Lie::kTransaction,  Lie::kEchoAddress, Lie::kEchoQuantity,
                                Lie::kTruncated, Lie::kExceptionLong};

// The check that refuses each lie (kOk: a timeout, not a refusal).
hal::ReplyCheck refused_by(Lie l) {
  switch (l) {
    case Lie::kUnitId:
      return hal::ReplyCheck::kUnitId;
    case Lie::kMbapFFFF:
    case Lie::kMbapZero:
    case Lie::kMbapShort:
    case Lie::kMbapLong:
    case Lie::kExceptionLong:  // the MBAP length counts the byte after the code; libmodbus frames 2 bytes
      return hal::ReplyCheck::kLength;
    case Lie::kProtocol0001:
    case Lie::kProtocolFF00:
      return hal::ReplyCheck::kProtocolId;
    case Lie::kFunction:
      return hal::ReplyCheck::kFunction;
    case Lie::kByteCountLess:
    case Lie::kByteCountMore:
      return hal::ReplyCheck::kByteCount;
    case Lie::kTransaction:
      return hal::ReplyCheck::kTransactionId;
    case Lie::kExceptionZero:
      return hal::ReplyCheck::kBadException;
    case Lie::kEchoAddress:
    case Lie::kEchoQuantity:
      return hal::ReplyCheck::kEcho;
    case Lie::kTruncated:
    case Lie::kNone:
      break;
  }
  return hal::ReplyCheck::kOk;
}

hal::ModbusEndpoint endpoint(int port) {
  hal::ModbusEndpoint ep;
  ep.host = "127.0.0.1";
  ep.port = port;
  ep.response_timeout_s = 0.3;
  ep.byte_timeout_s = 0.1;
  return ep;
}

float level_of(const std::uint16_t* r) {
  return hal::codec::get_f32(r, hal::codec::WordOrder::kHighFirst);
}

}  // namespace

// The client itself: no lie is returned as kOk, no register of the caller's buffer is written, and
// the connection reads the truth right after (after the flush the poller does).
TEST(ModbusReplyChecks, EveryLieInAReadIsRefusedAndNeverDecoded) {
  HostilePeer peer;
  ASSERT_GT(peer.port(), 0);
  auto io = hal::make_libmodbus_io(endpoint(peer.port()));
  std::string err;
  ASSERT_TRUE(io->connect(&err)) << err;
  std::array<std::uint16_t, 4> r{};
  int exc = 0;
  ASSERT_EQ(io->read_input_registers(11, 0, 4, r.data(), &exc), MbError::kOk) << "the truth is read";
  EXPECT_FLOAT_EQ(level_of(r.data()), 0.80F);
  for (const Lie l : kReadLies) {
    SCOPED_TRACE(lie_name(l));
    peer.lie(l);
    r.fill(0xDEAD);
    exc = 0;
    const MbError e = io->read_input_registers(11, 0, 4, r.data(), &exc);
    EXPECT_NE(e, MbError::kOk) << "a lie was taken for an answer";
    EXPECT_NE(e, MbError::kException) << "a malformed exception was taken for the device's answer";
    if (l == Lie::kTruncated) {
      EXPECT_EQ(e, MbError::kTimeout) << "half a reply: the rest never comes";
    } else {
      EXPECT_EQ(e, MbError::kBadReply);
      EXPECT_EQ(io->last_refusal(), refused_by(l)) << hal::reply_check_name(io->last_refusal());
    }
    for (const std::uint16_t v : r) EXPECT_EQ(v, 0xDEAD) << "a lie was decoded into the caller's registers";
    io->flush();
    peer.lie(Lie::kNone);
    r.fill(0);
    // Whatever the lie left on the wire, the next request is answered by the truth (a late part of
    // the lie is never taken for it).
    MbError next = io->read_input_registers(11, 0, 4, r.data(), &exc);
    if (next != MbError::kOk) {
      io->flush();
      next = io->read_input_registers(11, 0, 4, r.data(), &exc);
    }
    EXPECT_EQ(next, MbError::kOk);
    if (next == MbError::kOk) {
      EXPECT_FLOAT_EQ(level_of(r.data()), 0.80F);
    }
  }
}

TEST(ModbusReplyChecks, EveryLieInAWriteEchoIsRefused) {
  HostilePeer peer;
  ASSERT_GT(peer.port(), 0);
  auto io = hal::make_libmodbus_io(endpoint(peer.port()));
  std::string err;
  ASSERT_TRUE(io->connect(&err)) << err;
  const std::array<std::uint16_t, 3> w{0x3E80, 0x0000, hal::codec::kCtlHalt};
  int exc = 0;
  ASSERT_EQ(io->write_registers(21, 0, 3, w.data(), &exc), MbError::kOk) << "a true echo is taken";
  for (const Lie l : kWriteLies) {
    SCOPED_TRACE(lie_name(l));
    peer.lie(l);
    const MbError e = io->write_registers(21, 0, 3, w.data(), &exc);
    EXPECT_NE(e, MbError::kOk) << "a write was taken as acknowledged by a reply that does not echo it";
    EXPECT_NE(e, MbError::kException);
    if (l != Lie::kTruncated) {
      EXPECT_EQ(e, MbError::kBadReply);
      EXPECT_EQ(io->last_refusal(), refused_by(l)) << hal::reply_check_name(io->last_refusal());
    }
    io->flush();
    peer.lie(Lie::kNone);
    MbError next = io->write_registers(21, 0, 3, w.data(), &exc);
    if (next != MbError::kOk) {
      io->flush();
      next = io->write_registers(21, 0, 3, w.data(), &exc);
    }
    EXPECT_EQ(next, MbError::kOk);
  }
}

// Through the poller: a sensor whose every reply lies never gets a sample (it stays bad, with no
// value), each refusal is counted, and the same link reads the truth once the peer stops lying.
TEST(ModbusReplyChecks, APollerNeverPublishesALieAndCountsEachRefusal) {
  HostilePeer peer;
  ASSERT_GT(peer.port(), 0);
  for (const Lie l : kReadLies) {
    SCOPED_TRACE(lie_name(l));
    hal::ModbusLinkConfig c;
    c.endpoint = endpoint(peer.port());
    c.n_sensors = 1;
    c.sensor_unit[0] = 11;
    c.sensor_min_m[0] = 0.0;
    c.sensor_max_m[0] = 2.0;
    c.retries = 1;
    c.dead_cycles_reconnect = 0;
    hal::ModbusLink link(c, hal::make_libmodbus_io(c.endpoint));
    peer.lie(l);
    for (int k = 0; k < 2; ++k) link.poll_once(hal::mono_ns());
    const hal::LevelSample s = link.level(0, hal::mono_ns());
    EXPECT_EQ(s.quality, hal::Quality::kBad);
    EXPECT_FALSE(std::isfinite(s.level_m) && std::abs(s.level_m - 0.33) < 1e-6) << "the lie was published";
    const hal::DeviceHealth h = link.sensor_health(0);
    EXPECT_EQ(h.ok, 0U);
    EXPECT_EQ(h.exceptions, 0U) << "a malformed exception is not the device's answer";
    EXPECT_GE(h.bad_replies + h.timeouts, 4U) << "every attempt of both cycles refused and counted";
    if (l != Lie::kTruncated) {
      EXPECT_GE(h.bad_replies, 4U) << "refused as a bad reply, not a timeout";
      const auto per_kind = link.reply_refusals();
      EXPECT_EQ(per_kind[static_cast<std::size_t>(refused_by(l))], h.bad_replies)
          << "every refusal counted under its check";
    }
    peer.lie(Lie::kNone);
    for (int k = 0; k < 2; ++k) link.poll_once(hal::mono_ns());
    const hal::LevelSample t = link.level(0, hal::mono_ns());
    EXPECT_EQ(t.quality, hal::Quality::kGood);
    EXPECT_NEAR(t.level_m, 0.80, 1e-6);
    link.stop();
  }
}

// What the operator sees: the link's `field:` line (acequiactl status, the shutdown log) counts
// the refusals per check.
TEST(ModbusReplyChecks, TheLinksDiagnosticsCountRefusalsPerCheck) {
  HostilePeer peer;
  ASSERT_GT(peer.port(), 0);
  hal::FieldHalConfig c;
  c.n_pools = 1;
  c.n_gates = 1;
  c.sensors.endpoint = endpoint(peer.port());
  c.sensors.n_sensors = 1;
  c.sensors.sensor_unit[0] = 11;
  c.sensors.sensor_max_m[0] = 2.0;
  c.sensors.poll_period_s = 0.02;
  c.gates_on_modbus = true;
  c.gates_share_sensor_link = true;
  c.gates_modbus = c.sensors;
  c.gates_modbus.n_sensors = 0;
  c.gates_modbus.n_gates = 1;
  c.gates_modbus.gate_unit[0] = 21;
  c.gates_modbus.gate_max_m[0] = 1.0;
  peer.lie(Lie::kUnitId);
  hal::FieldHal fh(c);
  std::string err;
  ASSERT_TRUE(fh.on_configure(&err)) << err;
  auto link_line = [&] {
    for (const auto& d : fh.diagnostics())
      if (d.device.rfind("link ", 0) == 0) return d.detail;
    return std::string();
  };
  std::string line;
  for (int k = 0; k < 200 && line.find("unit id") == std::string::npos; ++k) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
    line = link_line();
  }
  EXPECT_NE(line.find("replies refused"), std::string::npos) << line;
  EXPECT_NE(line.find("(unit id "), std::string::npos) << line;
  peer.lie(Lie::kNone);
  std::string missing;
  EXPECT_TRUE(fh.wait_for_gates(5.0, &missing)) << "the truth is read again: " << missing;
  fh.on_shutdown();
}

// ---------------- the validator alone (pure) ----------------
namespace {
std::vector<std::uint8_t> tcp_reply(unsigned tid, std::uint8_t unit, const std::vector<std::uint8_t>& pdu) {
  std::vector<std::uint8_t> v;
  put16(v, tid);
  put16(v, 0);
  put16(v, static_cast<unsigned>(pdu.size() + 1));
  v.push_back(unit);
  v.insert(v.end(), pdu.begin(), pdu.end());
  return v;
}
std::vector<std::uint8_t> rtu_reply(std::uint8_t unit, const std::vector<std::uint8_t>& pdu) {
  std::vector<std::uint8_t> v{unit};
  v.insert(v.end(), pdu.begin(), pdu.end());
  const std::uint16_t crc = hal::modbus_crc16(v.data(), v.size());
  v.push_back(static_cast<std::uint8_t>(crc & 0xFF));
  v.push_back(static_cast<std::uint8_t>(crc >> 8));
  return v;
}
hal::ReplyCheck judge(const hal::ModbusRequest& r, const std::vector<std::uint8_t>& a,
                      std::array<std::uint16_t, 4>* regs) {
  regs->fill(0xBEEF);
  return hal::check_reply(r, a.data(), a.size(), regs->data()).check;
}
}  // namespace

TEST(ModbusReply, RequestsAreBuiltWithOurTransactionIdAndOnlyWhenValid) {
  hal::ModbusRequest r;
  r.transaction = 0x1234;
  r.unit = 21;
  r.function = hal::kFcWriteMultipleRegisters;
  r.address = 2;
  r.quantity = 1;
  std::array<std::uint8_t, hal::kMaxReplyAdu> out{};
  const std::uint16_t v = 0x0102;
  ASSERT_EQ(hal::build_request(r, &v, out.data()), 15U);
  const std::vector<std::uint8_t> want{0x12, 0x34, 0, 0, 0, 9, 21, 0x10, 0, 2, 0, 1, 2, 0x01, 0x02};
  EXPECT_EQ(std::vector<std::uint8_t>(out.begin(), out.begin() + 15), want);
  r.framing = hal::Framing::kRtu;
  r.function = hal::kFcReadInputRegisters;
  r.quantity = 4;
  ASSERT_EQ(hal::build_request(r, nullptr, out.data()), 6U) << "unit + PDU; libmodbus appends the CRC";
  EXPECT_EQ(out[0], 21);
  EXPECT_EQ(out[1], 0x04);
  r.quantity = 126;
  EXPECT_EQ(hal::build_request(r, nullptr, out.data()), 0U) << "more than 125 registers";
  r.quantity = 2;
  r.address = 0xFFFF;
  EXPECT_EQ(hal::build_request(r, nullptr, out.data()), 0U) << "past the last register";
  r.address = 0;
  r.function = 0x06;
  EXPECT_EQ(hal::build_request(r, nullptr, out.data()), 0U) << "not a function this client sends";
  EXPECT_EQ(hal::modbus_crc16(reinterpret_cast<const std::uint8_t*>("123456789"), 9), 0x4B37)
      << "the CRC-16/MODBUS check value";
}

TEST(ModbusReply, ATcpReplyIsTheAnswerOnlyIfEveryFieldAgrees) {
  hal::ModbusRequest r;
  r.transaction = 7;
  r.unit = 11;
  r.function = hal::kFcReadInputRegisters;
  r.address = 0;
  r.quantity = 2;
  std::array<std::uint16_t, 4> regs{};
  const std::vector<std::uint8_t> pdu{0x04, 4, 0x3F, 0x4C, 0xCC, 0xCD};
  const auto good = tcp_reply(7, 11, pdu);
  ASSERT_EQ(judge(r, good, &regs), hal::ReplyCheck::kOk);
  EXPECT_EQ(regs[0], 0x3F4C);
  EXPECT_EQ(regs[1], 0xCCCD);
  EXPECT_EQ(regs[2], 0xBEEF) << "only the registers asked are written";
  struct Case {
    const char* what;
    std::vector<std::uint8_t> adu;
    hal::ReplyCheck want;
  };
  auto with = [&](std::size_t at, std::uint8_t v) {
    auto a = good;
    a[at] = v;
    return a;
  };
  auto cut = [&](std::size_t n) {
    return std::vector<std::uint8_t>(good.begin(), good.begin() + static_cast<long>(n));
  };
  auto longer = good;
  longer.push_back(0);
  longer[5] = static_cast<std::uint8_t>(longer[5] + 1);  // the MBAP length agrees, the PDU is too long
  const std::vector<Case> cases{
      {"transaction id", with(1, 8), hal::ReplyCheck::kTransactionId},
      {"protocol id 0x0001", with(3, 1), hal::ReplyCheck::kProtocolId},
      {"protocol id 0x0100", with(2, 1), hal::ReplyCheck::kProtocolId},
      {"MBAP length 0xFFFF",
       [&] {
         auto a = with(4, 0xFF);
         a[5] = 0xFF;
         return a;
       }(),
       hal::ReplyCheck::kLength},
      {"MBAP length 0", with(5, 0), hal::ReplyCheck::kLength},
      {"MBAP length one short", with(5, 6), hal::ReplyCheck::kLength},
      {"unit id", with(6, 12), hal::ReplyCheck::kUnitId},
      {"unit id 0", with(6, 0), hal::ReplyCheck::kUnitId},
      {"function code", with(7, 0x03), hal::ReplyCheck::kFunction},
      {"byte count",
       [&] {
         auto a = with(8, 2);
         a.resize(a.size() - 2);
         a[5] = 5;
         return a;
       }(),
       hal::ReplyCheck::kByteCount},
      {"data after the registers", longer, hal::ReplyCheck::kLength},
      {"header only",
       [&] {
         auto a = cut(7);
         return a;
       }(),
       hal::ReplyCheck::kTruncated},
      {"nothing", {}, hal::ReplyCheck::kTruncated},
      {"registers cut (MBAP agrees)",
       [&] {
         auto a = cut(11);
         a[5] = 5;
         return a;
       }(),
       hal::ReplyCheck::kTruncated},
      {"exception with a byte after the code", tcp_reply(7, 11, {0x84, 0x02, 0x00}),
       hal::ReplyCheck::kBadException},
      {"exception code 0", tcp_reply(7, 11, {0x84, 0x00}), hal::ReplyCheck::kBadException},
      {"exception code 0x0C", tcp_reply(7, 11, {0x84, 0x0C}), hal::ReplyCheck::kBadException},
      {"exception of another function", tcp_reply(7, 11, {0x83, 0x02}), hal::ReplyCheck::kFunction},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.what);
    EXPECT_EQ(judge(r, c.adu, &regs), c.want) << hal::reply_check_name(judge(r, c.adu, &regs));
    for (const std::uint16_t v : regs) EXPECT_EQ(v, 0xBEEF) << "a refused reply was decoded";
  }
  const auto ex = tcp_reply(7, 11, {0x84, 0x0B});
  const hal::ReplyVerdict v = hal::check_reply(r, ex.data(), ex.size(), regs.data());
  EXPECT_EQ(v.check, hal::ReplyCheck::kException);
  EXPECT_EQ(v.exception, 0x0B);
}

TEST(ModbusReply, AWriteIsAcknowledgedOnlyByItsOwnEcho) {
  hal::ModbusRequest r;
  r.transaction = 9;
  r.unit = 21;
  r.function = hal::kFcWriteMultipleRegisters;
  r.address = 0;
  r.quantity = 3;
  std::array<std::uint16_t, 4> regs{};
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x10, 0, 0, 0, 3}), &regs), hal::ReplyCheck::kOk);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x10, 0, 1, 0, 3}), &regs), hal::ReplyCheck::kEcho);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x10, 0, 0, 0, 2}), &regs), hal::ReplyCheck::kEcho);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x10, 0, 0, 0}), &regs), hal::ReplyCheck::kTruncated);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x10, 0, 0, 0, 3, 0}), &regs), hal::ReplyCheck::kLength);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x06, 0, 0, 0, 3}), &regs), hal::ReplyCheck::kFunction);
  EXPECT_EQ(judge(r, tcp_reply(9, 21, {0x90, 0x04}), &regs), hal::ReplyCheck::kException);
}

TEST(ModbusReply, AnRtuReplyNeedsItsCrcAndItsUnit) {
  hal::ModbusRequest r;
  r.framing = hal::Framing::kRtu;
  r.unit = 12;
  r.function = hal::kFcReadHoldingRegisters;
  r.quantity = 1;
  std::array<std::uint16_t, 4> regs{};
  const auto good = rtu_reply(12, {0x03, 2, 0x12, 0x34});
  ASSERT_EQ(judge(r, good, &regs), hal::ReplyCheck::kOk);
  EXPECT_EQ(regs[0], 0x1234);
  auto bad_crc = good;
  bad_crc.back() ^= 1;
  EXPECT_EQ(judge(r, bad_crc, &regs), hal::ReplyCheck::kCrc);
  EXPECT_EQ(judge(r, rtu_reply(13, {0x03, 2, 0x12, 0x34}), &regs), hal::ReplyCheck::kUnitId);
  EXPECT_EQ(judge(r, rtu_reply(12, {0x03, 4, 0x12, 0x34, 0, 0}), &regs), hal::ReplyCheck::kByteCount);
  EXPECT_EQ(judge(r, rtu_reply(12, {0x83, 0x02}), &regs), hal::ReplyCheck::kException);
  EXPECT_EQ(judge(r, {12, 0x03}, &regs), hal::ReplyCheck::kTruncated);
  for (const std::uint16_t v : regs) EXPECT_EQ(v, 0xBEEF);
}
