// The rig's Modbus transports: one TCP endpoint for every unit (the shared server core,
// hal/modbus_server) and one RTU line (framed here: libmodbus 3.1.6's modbus_receive() drops
// requests whose unit id is not the context's slave, so one context cannot serve several units on
// one line; libmodbus only opens and configures the serial port).
#include "rig_transports.hpp"

#include <errno.h>
#include <fmt/format.h>
#include <poll.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <array>

#include "acequia/formats/strict_number.hpp"
#include "acequia/hal/modbus_server.hpp"

namespace acequia::rig {

bool TcpSide::open(Rig& r, const std::string& hostport, std::string* err) {
  const auto colon = hostport.rfind(':');
  if (colon == std::string::npos) {
    *err = "--modbus-tcp: expected HOST:PORT, got '" + hostport + "'";
    return false;
  }
  std::string host = hostport.substr(0, colon);
  long port = 0;
  if (!formats::parse_int(hostport.substr(colon + 1), 1, 65535, &port)) {
    *err = "--modbus-tcp: bad port '" + hostport.substr(colon + 1) + "'";
    return false;
  }
  if (host.empty() || host == "*") host = "0.0.0.0";
  hal::mb::TcpServerConfig c;
  c.bind = host;
  c.port = static_cast<int>(port);
  c.max_clients = 16;  // a bench: the firmware's links, mbpoll, pymodbus, test scripts
  c.max_clients_per_peer = 16;
  c.idle_timeout_s = 3600.0;
  auto handler = [&r](std::uint8_t unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                      const std::string&) { return r.handle_modbus_pdu(unit, pdu, n, out, false); };
  auto log = [&r](int, const std::string& line) { r.log("{}", line); };
  return srv.listen(c, handler, log, err);
}

void tcp_thread(Rig& r, TcpSide& t) {
  while (!r.stop.load()) t.srv.serve(100);
  t.srv.close_all();
}

void rtu_thread(Rig& r, RtuServer& srv) {
  std::vector<std::uint8_t> buf;
  std::int64_t last_byte_ns = 0;
  std::uint8_t tmp[512];
  auto dispatch = [&](std::size_t n) {
    {
      std::lock_guard<std::mutex> lk(r.mu);
      ++r.c.rtu_frames;
    }
    // ADU: unit, PDU, CRC (checked by the caller); the answer goes back the same way.
    std::array<std::uint8_t, 3 + hal::mb::kMaxPdu> reply{};
    const std::size_t len =
        n >= 4 ? r.handle_modbus_pdu(buf[0], buf.data() + 1, n - 3, reply.data() + 1, true) : 0;
    if (len > 0) {
      reply[0] = buf[0];
      const std::uint16_t crc = crc16(reply.data(), len + 1);
      reply[len + 1] = static_cast<std::uint8_t>(crc & 0xFF);  // low byte first on the wire
      reply[len + 2] = static_cast<std::uint8_t>(crc >> 8);
      const std::size_t total = len + 3;
      for (std::size_t sent = 0; sent < total;) {
        const ssize_t w = ::write(srv.fd, reply.data() + sent, total - sent);
        if (w < 0 && errno == EINTR) continue;
        if (w <= 0) break;
        sent += static_cast<std::size_t>(w);
      }
    }
    buf.erase(buf.begin(), buf.begin() + static_cast<std::ptrdiff_t>(n));
  };
  while (!r.stop.load()) {
    pollfd p{srv.fd, POLLIN, 0};
    const int n = ::poll(&p, 1, buf.empty() ? 100 : 1);
    if (n > 0 && (p.revents & POLLIN)) {
      const ssize_t k = ::read(srv.fd, tmp, sizeof tmp);
      if (k > 0) {
        buf.insert(buf.end(), tmp, tmp + k);
        last_byte_ns = mono_ns();
      }
    } else if (n > 0 && (p.revents & (POLLHUP | POLLERR))) {
      timespec ts{0, 50'000'000};  // the other end of a pty went away: wait for it
      nanosleep(&ts, nullptr);
    }
    // complete frames by length
    while (!buf.empty()) {
      const int len = rtu_request_length(buf.data(), buf.size());
      if (len <= 0 || buf.size() < static_cast<std::size_t>(len)) break;
      if (rtu_crc_ok(buf.data(), static_cast<std::size_t>(len))) {
        dispatch(static_cast<std::size_t>(len));
      } else {
        std::lock_guard<std::mutex> lk(r.mu);
        ++r.c.rtu_crc_errors;
        buf.clear();  // resynchronise at the next silence
      }
    }
    // silence ends whatever is left: a frame of unknown length if its CRC holds, else garbage
    if (!buf.empty() && sec(mono_ns() - last_byte_ns) >= srv.t35_s) {
      if (rtu_request_length(buf.data(), buf.size()) < 0 && rtu_crc_ok(buf.data(), buf.size())) {
        dispatch(buf.size());
      } else {
        std::lock_guard<std::mutex> lk(r.mu);
        ++r.c.rtu_crc_errors;
        buf.clear();
      }
    }
  }
}

}  // namespace acequia::rig
