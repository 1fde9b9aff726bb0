// The Modbus level-sensor backend (libmodbus, I/O thread) reading sensors emulated by
// python3-pymodbus, a Modbus implementation nobody here wrote; then the peer is killed and the
// backend counts the failures and keeps the last sample (stale by its counter) without blocking.
#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <thread>

#include <time.h>

#include "acequia/hal/clock.hpp"
#include "acequia/hal/modbus_link.hpp"

extern char** environ;
static std::int64_t now() {
  return acequia::hal::mono_ns();
}
using namespace acequia;

namespace {
struct Peer {
  pid_t pid = -1;
  int port = 0;
  Peer() {
    int fds[2];
    if (pipe(fds) != 0) return;
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_adddup2(&fa, fds[1], 1);
    posix_spawn_file_actions_addclose(&fa, fds[0]);
    const std::string script = std::string(ACEQUIA_SOURCE_DIR) + "/tests/pymodbus_sensors.py";
    char* argv[] = {const_cast<char*>("/usr/bin/python3"), const_cast<char*>(script.c_str()), nullptr};
    if (posix_spawn(&pid, "/usr/bin/python3", &fa, nullptr, argv, environ) != 0) pid = -1;
    posix_spawn_file_actions_destroy(&fa);
    close(fds[1]);
    FILE* f = fdopen(fds[0], "r");
    char line[32] = {};
    if (f == nullptr || std::fgets(line, sizeof line, f) == nullptr) port = 0;
    else {
      char* end = nullptr;
      const long v = std::strtol(line, &end, 10);
      port = (end != line && v > 0 && v < 65536) ? static_cast<int>(v) : 0;
    }
    if (f != nullptr) std::fclose(f);
    std::this_thread::sleep_for(std::chrono::milliseconds(700));  // let the server bind
  }
  void kill_now() {
    if (pid > 0) {
      ::kill(pid, SIGKILL);
      waitpid(pid, nullptr, 0);
      pid = -1;
    }
  }
  ~Peer() { kill_now(); }
};
}  // namespace

TEST(ModbusPeer, ReadsPymodbusSensorsAndSurvivesTheirLoss) {
  Peer peer;
  ASSERT_GT(peer.pid, 0);
  ASSERT_GT(peer.port, 0) << "pymodbus sensor emulator did not start";
  hal::ModbusLinkConfig cfg;
  cfg.endpoint.port = peer.port;
  cfg.n_sensors = 3;
  cfg.sensor_unit = {11, 12, 13};
  cfg.poll_period_s = 0.05;
  hal::ModbusLink ml(cfg, hal::make_libmodbus_io(cfg.endpoint));
  ml.start();
  hal::LevelSample s0;
  for (int i = 0; i < 100 && s0.quality != hal::Quality::kGood; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    s0 = ml.level(0, now());
  }
  ASSERT_EQ(s0.quality, hal::Quality::kGood) << "no good sample from unit 11";
  EXPECT_NEAR(s0.level_m, 0.80, 0.0051);  // float32 high word first, as the device map says
  EXPECT_NEAR(ml.level(1, now()).level_m, 0.75, 0.0051);
  EXPECT_EQ(ml.level(2, now()).quality, hal::Quality::kBad) << "status bit 0 (sensor fault) must mark it bad";
  const auto c1 = ml.level(0, now()).counter;
  std::this_thread::sleep_for(std::chrono::milliseconds(400));
  EXPECT_GT(ml.level(0, now()).counter, c1) << "the measurement counter advances";
  EXPECT_GT(ml.sensor_health(0).ok, 3u);
  peer.kill_now();
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  const auto h = ml.sensor_health(0);
  EXPECT_GT(h.link_errors + h.timeouts + ml.reconnects(), 0u) << "the lost peer is counted";
  EXPECT_FALSE(ml.connected());
  std::this_thread::sleep_for(std::chrono::milliseconds(2000));
  EXPECT_EQ(ml.level(0, now()).quality, hal::Quality::kBad) << "3 s without a good reading: bad";
  const auto c2 = ml.level(0, now()).counter;
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  EXPECT_EQ(ml.level(0, now()).counter, c2) << "no new measurement: the supervisor will see it stale";
  EXPECT_NEAR(ml.level(0, now()).level_m, 0.80, 0.0051)
      << "the last sample is kept, with its old counter and stamp";
  ml.stop();
}
