#include "acequia/hal/modbus_io.hpp"

#include <modbus/modbus.h>

#include <cerrno>
#include <cmath>
#include <cstring>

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
    if (ctx_ == nullptr) return MbError::kLinkLost;
    modbus_set_slave(ctx_, unit);
    const int rc = modbus_read_input_registers(ctx_, addr, n, out);
    return result(rc, n, exception);
  }
  MbError read_holding_registers(int unit, int addr, int n, std::uint16_t* out, int* exception) override {
    if (ctx_ == nullptr) return MbError::kLinkLost;
    modbus_set_slave(ctx_, unit);
    const int rc = modbus_read_registers(ctx_, addr, n, out);
    return result(rc, n, exception);
  }
  MbError write_registers(int unit, int addr, int n, const std::uint16_t* v, int* exception) override {
    if (ctx_ == nullptr) return MbError::kLinkLost;
    modbus_set_slave(ctx_, unit);
    const int rc = modbus_write_registers(ctx_, addr, n, v);
    return result(rc, n, exception);
  }
  void flush() override {
    if (ctx_ != nullptr) modbus_flush(ctx_);
  }

 private:
  static MbError result(int rc, int n, int* exception) {
    if (rc == n) return MbError::kOk;
    if (rc >= 0) return MbError::kBadReply;
    const int e = errno;
    const MbError m = classify_modbus_errno(e);
    if (m == MbError::kException) *exception = e - MODBUS_ENOBASE;
    return m;
  }
  ModbusEndpoint ep_;
  modbus_t* ctx_ = nullptr;
};
}  // namespace

std::unique_ptr<ModbusIo> make_libmodbus_io(const ModbusEndpoint& ep) {
  return std::make_unique<LibmodbusIo>(ep);
}

}  // namespace acequia::hal
