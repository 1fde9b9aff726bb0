#pragma once
// A SocketCAN CAN_RAW socket on a named interface: kernel filters for the ids in use, error frames
// enabled, non-blocking send and receive (RT-safe after open()). Byte layouts are in codec.hpp.
#include <cstdint>
#include <string>
#include <vector>

#include "acequia/hal/codec.hpp"

namespace acequia::hal {

struct CanCounters {
  std::uint64_t rx = 0, tx = 0, tx_rejected = 0, rx_errors = 0, error_frames = 0, bus_off = 0;
};

// What the gate backend needs of a bus (CanBus on SocketCAN; fakes in the unit tests).
class CanPort {
 public:
  virtual ~CanPort() = default;
  // RT-safe, non-blocking. False when the frame could not be queued (counted).
  virtual bool send(const codec::Frame& f) noexcept = 0;
  // RT-safe, non-blocking. 1: a data frame in *f; 2: an error frame (classified in *e); 0: none.
  virtual int receive(codec::Frame* f, codec::BusErrors* e) noexcept = 0;
  // A descriptor to poll() on for input (-1: none; the caller then polls on a timer).
  [[nodiscard]] virtual int fd() const noexcept { return -1; }
  // False once the interface has gone (unplugged adapter: ENODEV) or is down (ENETDOWN); true again
  // after a successful send or receive.
  [[nodiscard]] virtual bool link_ok() const noexcept { return true; }
  // Non-RT (the I/O thread, at most once a second): close and open the socket again.
  virtual bool reopen(std::string* err) {
    (void)err;
    return false;
  }
};

class CanBus final : public CanPort {
 public:
  ~CanBus() override;
  // Start-up: opens and binds; `ids` are accepted (kernel filters), error frames always.
  bool open(const std::string& ifname, const std::vector<std::uint32_t>& ids, std::string* err);
  // RT-safe, non-blocking. False when the kernel queue is full (counted).
  bool send(const codec::Frame& f) noexcept override;
  // RT-safe, non-blocking. 1: a data frame in *f; 2: an error frame (classified in *e); 0: none.
  int receive(codec::Frame* f, codec::BusErrors* e) noexcept override;
  [[nodiscard]] int fd() const noexcept override { return fd_; }
  [[nodiscard]] bool link_ok() const noexcept override { return link_ok_; }
  bool reopen(std::string* err) override;
  [[nodiscard]] const CanCounters& counters() const noexcept { return c_; }

 private:
  void note_errno(int e) noexcept;
  int fd_ = -1;
  bool link_ok_ = true;
  std::string ifname_;
  std::vector<std::uint32_t> ids_;
  CanCounters c_{};
};

}  // namespace acequia::hal
