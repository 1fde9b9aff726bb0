// The rig's CAN gate actuators (CANopen-style): NMT, heartbeats, status frames, commands, loss of
// signal, and bus-off injected as error frames (docs/RIG.md).
#include "rig_transports.hpp"

#include <errno.h>
#include <fmt/format.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>

namespace acequia::rig {

void can_handle_frame_locked(Rig& r, const codec::Frame& f, std::int64_t now) {
  const auto ctrl_hb = codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node);
  if (f.id == ctrl_hb) {
    if (f.dlc != 1) {
      ++r.c.can_malformed;
      return;
    }
    for (Gate& g : r.gates) g.ctrl_hb_ns = now;
    return;
  }
  if (f.id == codec::kCobNmt) {
    NmtCommand n;
    if (decode_nmt(f, &n) != codec::DecodeError::kOk) {
      ++r.c.can_malformed;
      return;
    }
    for (int gi = 0; gi < r.n_gates(); ++gi) {
      Gate& g = r.gates[us(gi)];
      if (n.node != 0 && n.node != g.node) continue;
      const std::uint8_t before = g.nmt;
      switch (n.cs) {
        case kNmtStart:
          g.nmt = codec::kNmtOperational;
          if (before != codec::kNmtOperational) g.ctrl_hb_ns = now;  // the LOS timer starts now
          break;
        case kNmtStop:
          g.nmt = kNmtStopped;
          break;
        case kNmtEnterPreOp:
          g.nmt = codec::kNmtPreOperational;
          break;
        default:  // reset node / communication: back to boot-up, command forgotten
          g.nmt = codec::kNmtPreOperational;
          g.enable = g.halt = g.los = g.refused = false;
          g.seq = 0;
          g.boot_pending = true;
          break;
      }
      if (before != g.nmt || n.cs == kNmtResetNode || n.cs == kNmtResetComm)
        r.log("gate {} (node {}): NMT 0x{:02x}: state 0x{:02x} -> 0x{:02x}", gi + 1, g.node, n.cs, before,
              g.nmt);
    }
    r.apply_gates_locked();
    return;
  }
  for (int gi = 0; gi < r.n_gates(); ++gi) {
    Gate& g = r.gates[us(gi)];
    if (f.id != codec::kCobCommand + static_cast<std::uint32_t>(g.node)) continue;
    const control::Gate& d = r.gate_def(gi);
    CanCommand cmd;
    const codec::DecodeError e = decode_command(g.node, f, d.min_opening_m, d.max_opening_m, &cmd);
    if (e != codec::DecodeError::kOk) {
      ++r.c.can_malformed;
      if (e == codec::DecodeError::kOutOfRange) g.refused = true;
      if (r.c.can_malformed <= 20 || r.c.can_malformed % 100 == 0)
        r.log("gate {} (node {}): malformed command ignored (dlc {}, {}; {} so far)", gi + 1, g.node, f.dlc,
              e == codec::DecodeError::kOutOfRange ? "target out of range" : "wrong length",
              r.c.can_malformed);
      return;
    }
    if (g.nmt != codec::kNmtOperational || g.local || g.sim_local) {
      ++r.c.can_ignored;
      return;
    }
    if (g.los) {
      if (sec(now - g.ctrl_hb_ns) > r.o.los_timeout_s) {  // the controller is still silent
        ++r.c.can_ignored;
        return;
      }
      g.los = false;
      r.log("gate {} (node {}): heartbeat back and new command: loss-of-signal stop cleared", gi + 1, g.node);
    }
    ++r.c.can_commands;
    r.take_command_locked(gi, cmd.target_m, cmd.control);
    g.seq = cmd.seq;
    r.apply_gates_locked();
    return;
  }
}

void can_thread(Rig& r, CanSide& can) {
  const std::int64_t status_period = 100'000'000, status_min_gap = 10'000'000, hb_period = 200'000'000;
  std::int64_t bus_off_until = 0;
  bool bus_off = false;
  while (!r.stop.load()) {
    const std::int64_t now = mono_ns();
    codec::Frame f;
    codec::BusErrors be;
    {
      std::lock_guard<std::mutex> lk(r.mu);
      for (int k = 0; k < 256; ++k) {
        const int rc = can.bus.receive(&f, &be);
        if (rc == 0) break;
        if (rc == 2) {
          ++r.c.can_error_frames_rx;
          continue;
        }
        if (!bus_off) can_handle_frame_locked(r, f, now);  // a bus-off node hears nothing either
      }
      if (r.bus_off_request_s >= 0.0) {
        bus_off = true;
        bus_off_until = now + static_cast<std::int64_t>(r.bus_off_request_s * 1e9);
        r.log("CAN: bus-off error frame sent ({}), silent for {:.2f} s",
              can.send_error(CAN_ERR_BUSOFF) ? "ok" : std::strerror(errno), r.bus_off_request_s);
        r.bus_off_request_s = -1.0;
      }
      if (bus_off && now >= bus_off_until) {
        bus_off = false;
        r.log("CAN: bus-off over, restarted error frame sent ({})",
              can.send_error(CAN_ERR_RESTARTED) ? "ok" : std::strerror(errno));
      }
      // loss of signal
      for (int gi = 0; gi < r.n_gates(); ++gi) {
        Gate& g = r.gates[us(gi)];
        if (g.nmt == codec::kNmtOperational && !g.los && sec(now - g.ctrl_hb_ns) > r.o.los_timeout_s) {
          g.los = true;
          ++r.c.los_stops;
          r.apply_gates_locked();
          r.log(
              "gate {} (node {}): no controller heartbeat (0x{:03x}) for {:.2f} s: loss of signal, motor "
              "stopped at {:.4f} m",
              gi + 1, g.node, codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node),
              sec(now - g.ctrl_hb_ns), r.sim->gate_position_m(gi));
        }
      }
      if (!bus_off) {
        for (int gi = 0; gi < r.n_gates(); ++gi) {
          Gate& g = r.gates[us(gi)];
          if (g.boot_pending) {  // CANopen boot-up message
            g.boot_pending = false;
            if (can.bus.send(codec::encode_heartbeat(g.node, 0x00))) ++r.c.can_hb_tx;
            g.last_hb_ns = now;
          }
          const codec::Frame s = encode_status(g.node, r.sim->gate_position_m(gi), r.gate_status_locked(gi),
                                               g.seq, r.gate_error_locked(gi));
          const bool changed = !g.status_sent || s.data != g.last_status.data;
          if ((changed && now - g.last_status_ns >= status_min_gap) ||
              now - g.last_status_ns >= status_period) {
            if (can.bus.send(s)) ++r.c.can_status_tx;
            g.last_status = s;
            g.last_status_ns = now;
            g.status_sent = true;
          }
          if (!g.hb_lost && now - g.last_hb_ns >= hb_period) {
            if (can.bus.send(codec::encode_heartbeat(g.node, g.nmt))) ++r.c.can_hb_tx;
            g.last_hb_ns = now;
          }
        }
      }
    }
    timespec ts{0, 2'000'000};  // CanBus has no fd to poll on: 2 ms ticks
    nanosleep(&ts, nullptr);
  }
}

}  // namespace acequia::rig
