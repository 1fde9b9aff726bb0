#include "acequia/hal/modbus_io.hpp"

#include <modbus/modbus.h>
#include <poll.h>
#include <sys/socket.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cmath>
#include <cstring>

#include "acequia/hal/clock.hpp"
#include "acequia/hal/modbus_reply.hpp"

namespace acequia::hal {

const char* mb_error_name(MbError e) noexcept {
  switch (e) {
    case MbError::kOk:
      return "ok";
    case MbError::kTimeout:
      return "timeout";
    case MbError::kException:
      return "exception";
    case MbError::kBadReply:
      return "bad reply";
    case MbError::kLinkLost:
      return "link lost";
    case MbError::kOther:
      return "error";
  }
  return "?";
}

MbError classify_modbus_errno(int e) noexcept {
  if (e == ETIMEDOUT) return MbError::kTimeout;
  if (e > MODBUS_ENOBASE && e <= EMBXGTAR) return MbError::kException;
  if (e == EMBBADCRC || e == EMBBADDATA || e == EMBBADEXC || e == EMBUNKEXC || e == EMBMDATA ||
      e == EMBBADSLAVE)
    return MbError::kBadReply;
  if (e == ECONNRESET || e == EPIPE || e == EBADF || e == ECONNREFUSED || e == ENOTCONN || e == EIO ||
      e == ECONNABORTED || e == ENXIO)
    return MbError::kLinkLost;
  return MbError::kOther;
}

namespace {
void split(double s, std::uint32_t* sec, std::uint32_t* usec) {
  *sec = static_cast<std::uint32_t>(s);
  *usec = static_cast<std::uint32_t>(std::lround((s - std::floor(s)) * 1e6));
  if (*usec >= 1000000U) {
    *sec += 1;
    *usec -= 1000000U;
  }
}

class LibmodbusIo final : public ModbusIo {
 public:
  explicit LibmodbusIo(const ModbusEndpoint& ep) : ep_(ep) {}
  ~LibmodbusIo() override { close(); }
  bool connect(std::string* err) override {
    close();
    ctx_ = ep_.transport == Transport::kTcp
               ? modbus_new_tcp(ep_.host.c_str(), ep_.port)
               : modbus_new_rtu(ep_.device.c_str(), ep_.baud, ep_.parity, ep_.data_bits, ep_.stop_bits);
    if (ctx_ == nullptr) {
      *err = std::string("modbus context: ") + std::strerror(errno);
      return false;
    }
    std::uint32_t s = 0, us = 0;
    split(ep_.response_timeout_s, &s, &us);
    modbus_set_response_timeout(ctx_, s, us);
    split(ep_.byte_timeout_s, &s, &us);
    modbus_set_byte_timeout(ctx_, s, us);
    if (modbus_connect(ctx_) != 0) {
      *err = ep_.key() + ": " + modbus_strerror(errno);
      modbus_free(ctx_);
      ctx_ = nullptr;
      return false;
    }
    if (ep_.transport == Transport::kRtu && ep_.rs485 &&
        modbus_rtu_set_serial_mode(ctx_, MODBUS_RTU_RS485) != 0) {
      *err = ep_.key() + ": RS-485 mode: " + modbus_strerror(errno);
      close();
      return false;
    }
    return true;
  }
  void close() override {
    if (ctx_ != nullptr) {
      modbus_close(ctx_);
      modbus_free(ctx_);
      ctx_ = nullptr;
    }
  }
  MbError read_input_registers(int unit, int addr, int n, std::uint16_t* out, int* exception) override {
    return transact(kFcReadInputRegisters, unit, addr, n, nullptr, out, exception);
  }
  MbError read_holding_registers(int unit, int addr, int n, std::uint16_t* out, int* exception) override {
    return transact(kFcReadHoldingRegisters, unit, addr, n, nullptr, out, exception);
  }
  MbError write_registers(int unit, int addr, int n, const std::uint16_t* v, int* exception) override {
    return transact(kFcWriteMultipleRegisters, unit, addr, n, v, nullptr, exception);
  }
  void flush() override {
    if (ctx_ != nullptr) modbus_flush(ctx_);
  }
  [[nodiscard]] ReplyCheck last_refusal() const noexcept override { return refusal_; }

 private:
  // One transaction: the request built here (on TCP with this link's own transaction id, which
  // libmodbus's modbus_send_raw_request would leave at 0), the reply framed and timed by libmodbus
  // (modbus_receive_confirmation: function code, byte count, response and byte timeouts; on RTU
  // also the CRC), then judged whole by check_reply before a register is decoded.
  MbError transact(std::uint8_t fc, int unit, int addr, int n, const std::uint16_t* values,
                   std::uint16_t* out, int* exception) {
    if (ctx_ == nullptr) return MbError::kLinkLost;
    if (unit < 0 || unit > 255 || addr < 0 || addr > 0xFFFF || n < 1 || n > 0xFFFF) return MbError::kOther;
    ModbusRequest rq;
    rq.framing = ep_.transport == Transport::kTcp ? Framing::kTcp : Framing::kRtu;
    rq.transaction = ++transaction_;
    rq.unit = static_cast<std::uint8_t>(unit);
    rq.function = fc;
    rq.address = static_cast<std::uint16_t>(addr);
    rq.quantity = static_cast<std::uint16_t>(n);
    std::array<std::uint8_t, kMaxReplyAdu> req{};
    const std::size_t len = build_request(rq, values, req.data());
    if (len == 0) return MbError::kOther;  // not a request this client sends
    modbus_set_slave(ctx_, unit);          // RTU: libmodbus's framing drops a frame of another slave
    if (rq.framing == Framing::kTcp) {
      const MbError e = send_all(req.data(), len);
      if (e != MbError::kOk) return e;
    } else if (modbus_send_raw_request(ctx_, req.data(), static_cast<int>(len)) < 0) {
      const MbError e = classify_modbus_errno(errno);
      return e == MbError::kException ? MbError::kOther : e;
    }
    std::array<std::uint8_t, kMaxReplyAdu> rsp{};
    static_assert(kMaxReplyAdu >= MODBUS_MAX_ADU_LENGTH);
    const int rc = modbus_receive_confirmation(ctx_, rsp.data());
    if (rc < 0) {
      const int e = errno;
      // While framing, libmodbus refuses a CRC (RTU) and a byte count the ADU cannot hold.
      refusal_ = e == EMBBADCRC    ? ReplyCheck::kCrc
                 : e == EMBBADDATA ? ReplyCheck::kByteCount
                                   : ReplyCheck::kOther;
      const MbError m = classify_modbus_errno(e);
      return m == MbError::kException ? MbError::kBadReply : m;
    }
    if (rc == 0) {  // RTU: libmodbus dropped a frame from another slave (check_integrity returns 0)
      refusal_ = ReplyCheck::kUnitId;
      return MbError::kBadReply;
    }
    const ReplyVerdict v = check_reply(rq, rsp.data(), static_cast<std::size_t>(rc), out);
    switch (v.check) {
      case ReplyCheck::kOk:
        return MbError::kOk;
      case ReplyCheck::kException:
        *exception = v.exception;
        return MbError::kException;
      default:
        refusal_ = v.check;
        return MbError::kBadReply;
    }
  }
  // TCP: the whole request on libmodbus's socket (non-blocking: wait for room up to the response
  // timeout), never raising SIGPIPE.
  MbError send_all(const std::uint8_t* p, std::size_t n) {
    const int fd = modbus_get_socket(ctx_);
    if (fd < 0) return MbError::kLinkLost;
    const std::int64_t end = mono_ns() + static_cast<std::int64_t>(ep_.response_timeout_s * 1e9);
    std::size_t sent = 0;
    while (sent < n) {
      const ssize_t s = ::send(fd, p + sent, n - sent, MSG_NOSIGNAL);
      if (s > 0) {
        sent += static_cast<std::size_t>(s);
        continue;
      }
      if (s < 0 && errno == EINTR) continue;
      if (s < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
        const std::int64_t left_ms = (end - mono_ns()) / 1'000'000;
        // Half a request on the wire leaves the stream out of step: reconnect.
        if (left_ms <= 0) return sent > 0 ? MbError::kLinkLost : MbError::kTimeout;
        pollfd pf{fd, POLLOUT, 0};
        (void)::poll(&pf, 1, static_cast<int>(std::min<std::int64_t>(left_ms, 1000)));
        continue;
      }
      const MbError e = classify_modbus_errno(s < 0 ? errno : EPIPE);
      return e == MbError::kOther || e == MbError::kException ? MbError::kLinkLost : e;
    }
    return MbError::kOk;
  }
  ModbusEndpoint ep_;
  modbus_t* ctx_ = nullptr;
  std::uint16_t transaction_ = 0;  // kept across reconnects: a late reply is never for a new request
  ReplyCheck refusal_ = ReplyCheck::kOther;
};
}  // namespace

std::unique_ptr<ModbusIo> make_libmodbus_io(const ModbusEndpoint& ep) {
  return std::make_unique<LibmodbusIo>(ep);
}

}  // namespace acequia::hal
