#pragma once
// The rig's transports, one file each: Modbus TCP and RTU (rig_modbus.cpp), CAN (rig_can.cpp), the
// fault-injection control socket (rig_control.cpp). Each runs on a thread of its own until r.stop.
#include <errno.h>
#include <fmt/format.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <modbus.h>
#include <net/if.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <string>

#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/modbus_server.hpp"
#include "rig.hpp"

namespace acequia::rig {

struct TcpSide {
  hal::mb::ModbusTcpServer srv;
  bool open(Rig& r, const std::string& hostport, std::string* err);
};
void tcp_thread(Rig& r, TcpSide& t);

struct RtuServer {
  modbus_t* ctx = nullptr;
  int fd = -1;
  double t35_s = 0.002;
  bool open(const std::string& dev, int baud, char parity, std::string* err) {
    ctx = modbus_new_rtu(dev.c_str(), baud, parity, 8, 1);
    if (ctx == nullptr) {
      *err = fmt::format("modbus_new_rtu({}): {}", dev, modbus_strerror(errno));
      return false;
    }
    if (modbus_connect(ctx) != 0) {
      *err = fmt::format("Modbus RTU {}: {}", dev, modbus_strerror(errno));
      return false;
    }
    fd = modbus_get_socket(ctx);
    const double char_s = (parity == 'N' ? 10.0 : 11.0) / baud;
    t35_s = std::max(3.5 * char_s, 0.002);
    return true;
  }
  ~RtuServer() {
    if (ctx != nullptr) {
      modbus_close(ctx);
      modbus_free(ctx);
    }
  }
};
void rtu_thread(Rig& r, RtuServer& srv);

struct CanSide {
  hal::CanBus bus;
  int err_fd = -1;  // a second raw socket: CanBus::send strips CAN_ERR_FLAG, error frames go here
  bool open(const std::string& ifname, const Rig& r, std::string* err) {
    std::vector<std::uint32_t> ids{codec::kCobNmt,
                                   codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node)};
    for (const Gate& g : r.gates) ids.push_back(codec::kCobCommand + static_cast<std::uint32_t>(g.node));
    if (!bus.open(ifname, ids, err)) return false;
    err_fd = ::socket(PF_CAN, SOCK_RAW | SOCK_CLOEXEC, CAN_RAW);
    if (err_fd < 0) {
      *err = std::string("socket(PF_CAN) for error frames: ") + std::strerror(errno);
      return false;
    }
    (void)::setsockopt(err_fd, SOL_CAN_RAW, CAN_RAW_FILTER, nullptr, 0);  // receive nothing
    ifreq ifr{};
    std::memcpy(ifr.ifr_name, ifname.c_str(), std::min(ifname.size() + 1, sizeof ifr.ifr_name - 1));
    if (::ioctl(err_fd, SIOCGIFINDEX, &ifr) != 0) {
      *err = ifname + ": " + std::strerror(errno);
      return false;
    }
    sockaddr_can a{};
    a.can_family = AF_CAN;
    a.can_ifindex = ifr.ifr_ifindex;
    if (::bind(err_fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) {
      *err = ifname + ": bind: " + std::strerror(errno);
      return false;
    }
    return true;
  }
  bool send_error(std::uint32_t err_class) const {
    can_frame cf{};
    cf.can_id = CAN_ERR_FLAG | err_class;
    cf.len = CAN_ERR_DLC;
    return ::write(err_fd, &cf, sizeof cf) == static_cast<ssize_t>(sizeof cf);
  }
  ~CanSide() {
    if (err_fd >= 0) ::close(err_fd);
  }
};
void can_thread(Rig& r, CanSide& can);

struct ControlServer {
  int fd = -1;
  std::string path;
  bool open(const std::string& p, std::string* err) {
    path = p;
    sockaddr_un a{};
    if (p.size() >= sizeof a.sun_path) {
      *err = "--control: path too long: " + p;
      return false;
    }
    fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0) {
      *err = std::string("control socket: ") + std::strerror(errno);
      return false;
    }
    a.sun_family = AF_UNIX;
    std::memcpy(a.sun_path, p.c_str(), p.size() + 1);
    ::unlink(p.c_str());
    if (::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(fd, 8) != 0) {
      *err = fmt::format("control socket {}: {}", p, std::strerror(errno));
      return false;
    }
    return true;
  }
  ~ControlServer() {
    if (fd >= 0) {
      ::close(fd);
      ::unlink(path.c_str());
    }
  }
};
void control_thread(Rig& r, ControlServer& srv);

}  // namespace acequia::rig
