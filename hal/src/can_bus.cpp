#include "acequia/hal/can_bus.hpp"

#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace acequia::hal {

CanBus::~CanBus() {
  if (fd_ >= 0) ::close(fd_);
}

void CanBus::note_errno(int e) noexcept {
  if (e == ENODEV || e == ENXIO || e == ENETDOWN || e == EBADF) link_ok_ = false;
}

bool CanBus::reopen(std::string* err) {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
  const std::vector<std::uint32_t> ids = ids_;
  if (!open(ifname_, ids, err)) return false;
  link_ok_ = true;
  return true;
}

bool CanBus::open(const std::string& ifname, const std::vector<std::uint32_t>& ids, std::string* err) {
  ifname_ = ifname;
  ids_ = ids;
  fd_ = ::socket(PF_CAN, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, CAN_RAW);
  if (fd_ < 0) {
    *err = std::string("socket(PF_CAN): ") + std::strerror(errno);
    return false;
  }
  std::vector<can_filter> flt;
  flt.reserve(ids.size());
  for (std::uint32_t id : ids) flt.push_back(can_filter{id, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG});
  if (::setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_FILTER, flt.data(),
                   static_cast<socklen_t>(flt.size() * sizeof(can_filter))) != 0) {
    *err = std::string("CAN_RAW_FILTER: ") + std::strerror(errno);
    return false;
  }
  can_err_mask_t em = CAN_ERR_CRTL | CAN_ERR_BUSOFF | CAN_ERR_RESTARTED | CAN_ERR_TX_TIMEOUT | CAN_ERR_ACK |
                      CAN_ERR_PROT | CAN_ERR_TRX | CAN_ERR_BUSERROR | CAN_ERR_LOSTARB;
  if (::setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &em, sizeof em) != 0) {
    *err = std::string("CAN_RAW_ERR_FILTER: ") + std::strerror(errno);
    return false;
  }
  ifreq ifr{};
  if (ifname.size() >= sizeof(ifr.ifr_name)) {
    *err = "interface name too long: " + ifname;
    return false;
  }
  std::memcpy(ifr.ifr_name, ifname.c_str(), ifname.size() + 1);
  if (::ioctl(fd_, SIOCGIFINDEX, &ifr) != 0) {
    *err = ifname + ": " + std::strerror(errno);
    return false;
  }
  sockaddr_can addr{};
  addr.can_family = AF_CAN;
  addr.can_ifindex = ifr.ifr_ifindex;
  if (::bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
    *err = ifname + ": bind: " + std::strerror(errno);
    return false;
  }
  return true;
}

bool CanBus::send(const codec::Frame& f) noexcept {
  can_frame cf{};
  cf.can_id = f.id & CAN_SFF_MASK;
  cf.len = f.dlc;
  std::memcpy(cf.data, f.data.data(), 8);
  const ssize_t n = ::write(fd_, &cf, sizeof cf);
  if (n != static_cast<ssize_t>(sizeof cf)) {
    if (n < 0) note_errno(errno);
    ++c_.tx_rejected;
    return false;
  }
  link_ok_ = true;
  ++c_.tx;
  return true;
}

int CanBus::receive(codec::Frame* f, codec::BusErrors* e) noexcept {
  can_frame cf{};
  const ssize_t n = ::read(fd_, &cf, sizeof cf);
  if (n < 0) {  // EAGAIN: nothing waiting; the interface gone or down is noted
    if (errno != EAGAIN && errno != EWOULDBLOCK) note_errno(errno);
    return 0;
  }
  link_ok_ = true;
  if (n != static_cast<ssize_t>(sizeof cf) || cf.len > 8) {
    ++c_.rx_errors;  // short or malformed frame: counted, never decoded
    return 0;
  }
  std::array<std::uint8_t, 8> d{};
  std::memcpy(d.data(), cf.data, 8);
  if (cf.can_id & CAN_ERR_FLAG) {
    ++c_.error_frames;
    *e = codec::classify_error_frame(cf.can_id & CAN_ERR_MASK, d);
    if (e->bus_off) ++c_.bus_off;
    return 2;
  }
  ++c_.rx;
  f->id = cf.can_id & CAN_SFF_MASK;
  f->dlc = cf.len;
  f->data = d;
  return 1;
}

}  // namespace acequia::hal
