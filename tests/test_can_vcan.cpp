// The SocketCAN code on a real vcan interface (run inside tests/vm/vcan-vm: this kernel has no
// AF_CAN). A controller socket and an emulated actuator on vcan0: NMT start, heartbeat, command
// and status with the sequence echo, a short frame, a synthesised bus-off error frame.
#include <gtest/gtest.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <net/if.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstring>
#include <thread>

#include "acequia/hal/can_bus.hpp"

using namespace acequia::hal;
using namespace acequia::hal::codec;

namespace {
bool have_can() {
  const int fd = ::socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (fd >= 0) ::close(fd);
  return fd >= 0;
}
// Waits (bounded) for one frame on `bus`.
int wait_rx(CanBus& bus, Frame* f, BusErrors* e) {
  for (int i = 0; i < 200; ++i) {
    if (const int r = bus.receive(f, e)) return r;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return 0;
}
}  // namespace

TEST(Can, RoundTripOnVcan) {
  if (!have_can()) GTEST_SKIP() << "no AF_CAN in this kernel: run under vcan-vm";
  CanBus ctl, act;
  std::string err;
  ASSERT_TRUE(ctl.open("vcan0", {0x181, 0x701}, &err)) << err;
  ASSERT_TRUE(act.open("vcan0", {0x201, 0x000}, &err)) << err;
  Frame f;
  BusErrors e;
  ASSERT_TRUE(ctl.send(encode_nmt_start(1)));
  ASSERT_EQ(wait_rx(act, &f, &e), 1);
  EXPECT_EQ(f.id, 0x000U);
  EXPECT_EQ(f.data[1], 1);
  ASSERT_TRUE(act.send(encode_heartbeat(1, kNmtOperational)));
  ASSERT_EQ(wait_rx(ctl, &f, &e), 1);
  std::uint8_t nmt = 0;
  EXPECT_EQ(decode_heartbeat(1, f, &nmt), DecodeError::kOk);
  EXPECT_EQ(nmt, kNmtOperational);
  // command -> the actuator echoes the sequence and reports the target as its opening
  Frame cmd;
  ASSERT_EQ(encode_command(1, 0.3051, kCtlEnable, 9, 0.05, 0.55, &cmd), DecodeError::kOk);
  ASSERT_TRUE(ctl.send(cmd));
  ASSERT_EQ(wait_rx(act, &f, &e), 1);
  EXPECT_EQ(f.id, 0x201U);
  Frame st;
  st.id = 0x181;
  st.dlc = 8;
  for (int i = 0; i < 4; ++i) st.data[static_cast<std::size_t>(i)] = f.data[static_cast<std::size_t>(i)];
  st.data[4] = kStReached;
  st.data[6] = f.data[6];
  ASSERT_TRUE(act.send(st));
  ASSERT_EQ(wait_rx(ctl, &f, &e), 1);
  GateStatus gs;
  ASSERT_EQ(decode_status(1, f, &gs), DecodeError::kOk);
  EXPECT_EQ(gs.echo_seq, 9);
  EXPECT_NEAR(gs.opening_m, 0.3051, 1e-9);
  // a short status frame reaches us but is refused by the decoder
  st.dlc = 3;
  ASSERT_TRUE(act.send(st));
  ASSERT_EQ(wait_rx(ctl, &f, &e), 1);
  EXPECT_EQ(decode_status(1, f, &gs), DecodeError::kShort);
  // a frame nobody asked for is filtered out by the kernel
  Frame other = encode_heartbeat(5, kNmtOperational);
  ASSERT_TRUE(act.send(other));
  EXPECT_EQ(wait_rx(ctl, &f, &e), 0);
  EXPECT_EQ(ctl.counters().rx, 3u);
}

TEST(Can, SynthesisedBusOffIsReported) {
  if (!have_can()) GTEST_SKIP() << "no AF_CAN in this kernel: run under vcan-vm";
  CanBus ctl;
  std::string err;
  ASSERT_TRUE(ctl.open("vcan0", {0x181}, &err)) << err;
  // vcan has no controller to go bus-off: write the error frame a driver would deliver, on a
  // socket of our own (CanBus::send only writes 11-bit data frames).
  can_frame cf{};
  cf.can_id = CAN_ERR_FLAG | CAN_ERR_BUSOFF | CAN_ERR_CRTL;
  cf.len = CAN_ERR_DLC;
  cf.data[1] = CAN_ERR_CRTL_TX_PASSIVE;
  const int s = ::socket(PF_CAN, SOCK_RAW, CAN_RAW);
  ASSERT_GE(s, 0);
  ifreq ifr{};
  std::strcpy(ifr.ifr_name, "vcan0");
  ASSERT_EQ(::ioctl(s, SIOCGIFINDEX, &ifr), 0);
  sockaddr_can addr{};
  addr.can_family = AF_CAN;
  addr.can_ifindex = ifr.ifr_ifindex;
  ASSERT_EQ(::bind(s, reinterpret_cast<sockaddr*>(&addr), sizeof addr), 0);
  ASSERT_EQ(::write(s, &cf, sizeof cf), static_cast<ssize_t>(sizeof cf)) << std::strerror(errno);
  ::close(s);
  Frame f;
  BusErrors e;
  ASSERT_EQ(wait_rx(ctl, &f, &e), 2);
  EXPECT_TRUE(e.bus_off);
  EXPECT_TRUE(e.passive);
  EXPECT_EQ(ctl.counters().bus_off, 1u);
}

// For the can-utils check: send one command frame a little after start (candump listens).
TEST(Can, SendOneCommandForCandump) {
  if (!have_can()) GTEST_SKIP() << "no AF_CAN in this kernel: run under vcan-vm";
  CanBus ctl;
  std::string err;
  ASSERT_TRUE(ctl.open("vcan0", {}, &err)) << err;
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  Frame cmd;
  ASSERT_EQ(encode_command(2, 0.3051, kCtlEnable, 7, 0.05, 0.55, &cmd), DecodeError::kOk);
  ASSERT_TRUE(ctl.send(cmd));
}
