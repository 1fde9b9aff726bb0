// Field-bus timing: one full HAL cycle over Modbus TCP (read 3 level sensors, read 3 gate
// actuators, write 3 gate commands) against a peer (acequia-rig), and the CAN command -> status
// echo round trip (inside the vcan VM). Prints p50/p99/max; the baseline in the same process is
// one single-register read on the same connection, so the ratio says what the full cycle costs
// in requests. Run by bench/hal_cycle.sh, which starts the rig.
#include <fmt/format.h>
#include <modbus/modbus.h>
#include <time.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/clock.hpp"
#include "acequia/hal/codec.hpp"

using namespace acequia;

namespace {
using hal::mono_ns;
struct Stats {
  double p50, p99, max;
};
Stats stats(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  auto at = [&](double q) {
    return v[std::min(v.size() - 1, static_cast<std::size_t>(q * static_cast<double>(v.size())))];
  };
  return Stats{at(0.5), at(0.99), v.back()};
}
void print(const char* what, const Stats& s, std::size_t n) {
  fmt::print("{:<44} n={:<6} p50 {:8.1f} us   p99 {:8.1f} us   max {:8.1f} us\n", what, n, s.p50, s.p99,
             s.max);
}

int modbus_bench(const std::string& host, int port, int cycles) {
  modbus_t* ctx = modbus_new_tcp(host.c_str(), port);
  if (ctx == nullptr || modbus_connect(ctx) != 0) {
    fmt::print(stderr, "bench_hal: connect {}:{}: {}\n", host, port, modbus_strerror(errno));
    return 1;
  }
  modbus_set_response_timeout(ctx, 1, 0);
  std::vector<double> base, full;
  std::uint16_t r[4];
  int errors = 0;
  for (int i = 0; i < cycles; ++i) {
    std::int64_t t0 = mono_ns();
    modbus_set_slave(ctx, 11);
    if (modbus_read_input_registers(ctx, 0, 1, r) != 1) ++errors;
    base.push_back(1e-3 * static_cast<double>(mono_ns() - t0));
    t0 = mono_ns();
    for (int s = 0; s < 3; ++s) {
      modbus_set_slave(ctx, 11 + s);
      if (modbus_read_input_registers(ctx, 0, 4, r) != 4) ++errors;
    }
    std::uint16_t gr[3][4];
    for (int g = 0; g < 3; ++g) {
      modbus_set_slave(ctx, 21 + g);
      if (modbus_read_input_registers(ctx, 0, 4, gr[g]) != 4) ++errors;
    }
    for (int g = 0; g < 3; ++g) {
      // Halt where it stands (the position just read): the benchmark must not drive the canal.
      const std::uint16_t w[3] = {gr[g][0], gr[g][1], hal::codec::kCtlHalt};
      modbus_set_slave(ctx, 21 + g);
      if (modbus_write_registers(ctx, 0, 3, w) != 3) ++errors;
    }
    full.push_back(1e-3 * static_cast<double>(mono_ns() - t0));
  }
  modbus_close(ctx);
  modbus_free(ctx);
  const Stats b = stats(base), f = stats(full);
  fmt::print("Modbus TCP {}:{}, {} cycles, {} errors\n", host, port, cycles, errors);
  print("baseline: one register read (FC 4)", b, base.size());
  print("HAL cycle: 3 sensors + 3 gates read, 3 written", f, full.size());
  fmt::print("ratio full cycle / baseline (p50): {:.1f}  (9 requests per cycle)\n", f.p50 / b.p50);
  return errors == 0 ? 0 : 1;
}

int can_bench(const std::string& ifname, int node, int count) {
  hal::CanBus bus;
  std::string err;
  if (!bus.open(ifname, {hal::codec::kCobStatus + static_cast<std::uint32_t>(node)}, &err)) {
    fmt::print(stderr, "bench_hal: {}\n", err);
    return 1;
  }
  // Start the node and keep the controller heartbeat going, as the firmware would.
  bus.send(hal::codec::encode_nmt_start(node));
  std::vector<double> rt;
  hal::codec::Frame f, st;
  hal::codec::BusErrors be;
  double pos = -1.0;
  std::int64_t hb = 0;
  int lost = 0;
  for (int i = 0; i < count + 20; ++i) {
    if (mono_ns() - hb > 100'000'000) {
      bus.send(hal::codec::encode_heartbeat(100, hal::codec::kNmtOperational));
      hb = mono_ns();
    }
    // Wait for a status to know the position (commands hold it: the canal is not driven).
    const std::int64_t w0 = mono_ns();
    while (pos < 0.0 && mono_ns() - w0 < 1'000'000'000) {
      if (bus.receive(&st, &be) == 1) {
        hal::codec::GateStatus gs;
        if (hal::codec::decode_status(node, st, &gs) == hal::codec::DecodeError::kOk) pos = gs.opening_m;
      }
    }
    if (pos < 0.0) {
      fmt::print(stderr, "bench_hal: no status from node {}\n", node);
      return 1;
    }
    const auto seq = static_cast<std::uint8_t>(i + 1);
    hal::codec::encode_command(node, pos, hal::codec::kCtlHalt, seq, 0.0, 10.0, &f);
    const std::int64_t t0 = mono_ns();
    bus.send(f);
    bool got = false;
    while (mono_ns() - t0 < 500'000'000) {
      if (bus.receive(&st, &be) != 1) continue;
      hal::codec::GateStatus gs;
      if (hal::codec::decode_status(node, st, &gs) == hal::codec::DecodeError::kOk && gs.echo_seq == seq) {
        got = true;
        break;
      }
    }
    if (!got) {
      ++lost;
      continue;
    }
    if (i >= 20) rt.push_back(1e-3 * static_cast<double>(mono_ns() - t0));  // after a warm-up
  }
  if (rt.empty()) {
    fmt::print(stderr, "bench_hal: no echo at all\n");
    return 1;
  }
  fmt::print("CAN {} node {}: {} round trips, {} without echo in 500 ms\n", ifname, node, rt.size(), lost);
  print("command -> status with its echo", stats(rt), rt.size());
  return 0;
}
}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"acequia-bench-hal: field-bus timing against acequia-rig (see bench/hal_cycle.sh)"};
  app.require_subcommand(1);
  std::string host = "127.0.0.1", ifname = "vcan0";
  int port = 15150, cycles = 2000, node = 1, count = 500;
  auto* mb =
      app.add_subcommand("modbus", "full HAL cycle over Modbus TCP (sensor units 11-13, gate units 21-23)");
  mb->add_option("--host", host);
  mb->add_option("--port", port);
  mb->add_option("--cycles", cycles);
  auto* can = app.add_subcommand("can", "CAN command -> status echo round trip");
  can->add_option("--if", ifname);
  can->add_option("--node", node);
  can->add_option("--count", count);
  CLI11_PARSE(app, argc, argv);
  if (mb->parsed()) return modbus_bench(host, port, cycles);
  return can_bench(ifname, node, count);
}
