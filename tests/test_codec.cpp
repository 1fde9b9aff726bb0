// Byte-level codecs of the field devices, against hand-computed frames and IEEE-754 bit patterns.
#include <gtest/gtest.h>
#include <linux/can.h>
#include <linux/can/error.h>

#include <cmath>
#include <limits>

#include "acequia/hal/codec.hpp"

using namespace acequia::hal::codec;

TEST(Registers, Float32BothWordOrders) {
  std::uint16_t r[2];
  put_f32(1.0F, WordOrder::kHighFirst, r);
  EXPECT_EQ(r[0], 0x3F80);
  EXPECT_EQ(r[1], 0x0000);
  put_f32(1.0F, WordOrder::kLowFirst, r);
  EXPECT_EQ(r[0], 0x0000);
  EXPECT_EQ(r[1], 0x3F80);
  const std::uint16_t level[2] = {0x3F4C, 0xCCCD};  // 0.8f, high word first (the sensors' map)
  EXPECT_EQ(get_f32(level, WordOrder::kHighFirst), 0.8F);
  const std::uint16_t swapped[2] = {0xCCCD, 0x3F4C};
  EXPECT_EQ(get_f32(swapped, WordOrder::kLowFirst), 0.8F);
  EXPECT_NE(get_f32(level, WordOrder::kLowFirst), 0.8F);  // the word-order bug is visible, not hidden
  for (float v : {0.0F, -0.0F, 1e-20F, -123.456F, 3.4e38F})
    for (auto o : {WordOrder::kHighFirst, WordOrder::kLowFirst}) {
      put_f32(v, o, r);
      EXPECT_EQ(get_f32(r, o), v);
    }
  put_f32(std::numeric_limits<float>::quiet_NaN(), WordOrder::kHighFirst, r);
  EXPECT_TRUE(std::isnan(get_f32(r, WordOrder::kHighFirst)));  // passed on as NaN: the supervisor rejects it
}

TEST(Registers, Integers) {
  std::uint16_t r[2];
  put_u32(0xDEADBEEF, WordOrder::kHighFirst, r);
  EXPECT_EQ(r[0], 0xDEAD);
  EXPECT_EQ(r[1], 0xBEEF);
  EXPECT_EQ(get_u32(r, WordOrder::kHighFirst), 0xDEADBEEFU);
  put_u32(static_cast<std::uint32_t>(-5), WordOrder::kLowFirst, r);
  EXPECT_EQ(get_i32(r, WordOrder::kLowFirst), -5);
  EXPECT_EQ(get_i16(0xFFFF), -1);
}

TEST(Can, CommandFrame) {
  Frame f;
  ASSERT_EQ(encode_command(2, 0.3051, kCtlEnable, 7, 0.05, 0.55, &f), DecodeError::kOk);
  EXPECT_EQ(f.id, 0x202U);
  EXPECT_EQ(f.dlc, 8);
  const std::array<std::uint8_t, 8> want = {0xCC, 0xA7, 0x04, 0x00, 0x01, 0x00, 0x07, 0x00};  // 305100 um
  EXPECT_EQ(f.data, want);
  EXPECT_EQ(encode_command(2, std::nan(""), kCtlEnable, 0, 0.05, 0.55, &f), DecodeError::kOutOfRange);
  EXPECT_EQ(encode_command(2, 0.60, kCtlEnable, 0, 0.05, 0.55, &f), DecodeError::kOutOfRange);
  EXPECT_EQ(encode_command(0, 0.30, kCtlEnable, 0, 0.05, 0.55, &f), DecodeError::kWrongId);
  // A halt without a target (the gate's opening is unknown): bit 2, the target field INT32_MIN
  // (outside every travel), whatever target is passed; never together with enable.
  ASSERT_EQ(encode_command(2, std::nan(""), kCtlHalt | kCtlNoTarget, 9, 0.05, 0.55, &f), DecodeError::kOk);
  const std::array<std::uint8_t, 8> void_target = {0x00, 0x00, 0x00, 0x80, 0x06, 0x00, 0x09, 0x00};
  EXPECT_EQ(f.data, void_target);
  ASSERT_EQ(encode_command(2, 0.05, kCtlHalt | kCtlNoTarget, 9, 0.05, 0.55, &f), DecodeError::kOk);
  EXPECT_EQ(f.data, void_target) << "the target is not encoded, not even a valid one";
  EXPECT_EQ(encode_command(2, 0.30, kCtlEnable | kCtlNoTarget, 0, 0.05, 0.55, &f), DecodeError::kOutOfRange);
}

TEST(Can, StatusHeartbeatNmt) {
  Frame f;
  f.id = 0x183;
  f.dlc = 8;
  f.data = {0xE0, 0x93, 0x04, 0x00, kStMoving | kStLocal, 0x00, 0x2A, 0x00};  // 300000 um
  GateStatus s;
  ASSERT_EQ(decode_status(3, f, &s), DecodeError::kOk);
  EXPECT_DOUBLE_EQ(s.opening_m, 0.3);
  EXPECT_EQ(s.status, kStMoving | kStLocal);
  EXPECT_EQ(s.echo_seq, 0x2A);
  EXPECT_EQ(decode_status(2, f, &s), DecodeError::kWrongId);
  f.dlc = 5;
  EXPECT_EQ(decode_status(3, f, &s), DecodeError::kShort);
  Frame hb = encode_heartbeat(3, kNmtOperational);
  EXPECT_EQ(hb.id, 0x703U);
  std::uint8_t nmt = 0;
  EXPECT_EQ(decode_heartbeat(3, hb, &nmt), DecodeError::kOk);
  EXPECT_EQ(nmt, kNmtOperational);
  hb.data[0] = 0x33;
  EXPECT_EQ(decode_heartbeat(3, hb, &nmt), DecodeError::kUnknownNmt);
  hb.dlc = 2;
  EXPECT_EQ(decode_heartbeat(3, hb, &nmt), DecodeError::kLong);
  const Frame start = encode_nmt_start(3);
  EXPECT_EQ(start.id, 0x000U);
  EXPECT_EQ(start.dlc, 2);
  EXPECT_EQ(start.data[0], 0x01);
  EXPECT_EQ(start.data[1], 3);
}

TEST(Can, ErrorFrames) {
  std::array<std::uint8_t, 8> d{};
  d[1] = CAN_ERR_CRTL_TX_WARNING;
  BusErrors e = classify_error_frame(CAN_ERR_CRTL, d);
  EXPECT_TRUE(e.warning);
  EXPECT_FALSE(e.passive || e.bus_off);
  d[1] = CAN_ERR_CRTL_RX_PASSIVE;
  e = classify_error_frame(CAN_ERR_CRTL, d);
  EXPECT_TRUE(e.passive);
  e = classify_error_frame(CAN_ERR_BUSOFF, {});
  EXPECT_TRUE(e.bus_off);
  e = classify_error_frame(CAN_ERR_RESTARTED, {});
  EXPECT_TRUE(e.restarted);
  EXPECT_FALSE(e.bus_off);
  e = classify_error_frame(CAN_ERR_ACK, {});
  EXPECT_TRUE(e.other);
}
