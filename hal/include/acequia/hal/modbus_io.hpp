#pragma once
// The seam between the Modbus poller and the wire: one request at a time on one link (a TCP
// connection or an RS-485 line). `LibmodbusIo` is the real one (libmodbus, TCP or RTU); tests use
// fakes that answer with values, exceptions, timeouts and garbage, so the poller's handling of each
// is tested without a bus.
#include <cstdint>
#include <memory>
#include <string>

#include "acequia/hal/modbus_reply.hpp"

namespace acequia::hal {

// What a failed request means to the poller.
enum class MbError : std::uint8_t {
  kOk = 0,
  kTimeout,    // no (complete) reply in time: flush before the next request
  kException,  // the device answered with a Modbus exception (illegal address, busy, ...)
  kBadReply,   // a reply that is not the answer (hal/modbus_reply.hpp: unit id, function, transaction
               // id, protocol id, MBAP length, byte count, FC 16 echo, CRC): never decoded
  kLinkLost,   // the connection or the port is gone: reconnect
  kOther,
};
const char* mb_error_name(MbError e) noexcept;
// libmodbus reports through errno; this is the mapping (unit-tested).
MbError classify_modbus_errno(int e) noexcept;

enum class Transport : std::uint8_t { kTcp, kRtu };

struct ModbusEndpoint {
  Transport transport = Transport::kTcp;
  std::string host = "127.0.0.1";  // tcp
  int port = 502;
  std::string device;  // rtu: /dev/ttyS1, /dev/ttyUSB0, a pty
  int baud = 19200;
  char parity = 'N';  // N, E, O
  int data_bits = 8, stop_bits = 1;
  bool rs485 = false;  // set the port to RS-485 mode (TIOCSRS485) when the driver needs it
  double response_timeout_s = 0.2;
  double byte_timeout_s = 0.05;
  // One physical link: sensors and gates on the same endpoint share one poller.
  [[nodiscard]] std::string key() const {
    return transport == Transport::kTcp ? "tcp:" + host + ":" + std::to_string(port) : "rtu:" + device;
  }
};

class ModbusIo {
 public:
  virtual ~ModbusIo() = default;
  virtual bool connect(std::string* err) = 0;
  virtual void close() = 0;
  // Reads `n` input registers (FC 4) of unit `unit` from `addr`.
  virtual MbError read_input_registers(int unit, int addr, int n, std::uint16_t* out, int* exception) = 0;
  // Reads `n` holding registers (FC 3) of unit `unit` from `addr` (profiles that keep readings there).
  virtual MbError read_holding_registers(int unit, int addr, int n, std::uint16_t* out, int* exception) {
    (void)unit;
    (void)addr;
    (void)n;
    (void)out;
    (void)exception;
    return MbError::kOther;
  }
  // Writes `n` holding registers (FC 16).
  virtual MbError write_registers(int unit, int addr, int n, const std::uint16_t* v, int* exception) = 0;
  // Drops whatever is still arriving (a late reply must not be taken for the next request's).
  virtual void flush() = 0;
  // After a kBadReply: which check refused the reply (hal/modbus_reply.hpp). The poller counts
  // the refusals per kind; fakes that do not say report kOther.
  [[nodiscard]] virtual ReplyCheck last_refusal() const noexcept { return ReplyCheck::kOther; }
};

std::unique_ptr<ModbusIo> make_libmodbus_io(const ModbusEndpoint& ep);

}  // namespace acequia::hal
