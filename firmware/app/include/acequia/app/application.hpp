#pragma once
// The firmware as one object: the HAL through its lifecycle (hal::Lifecycle: state guard and error
// transition), the control loop, the state keeper, the services (logger, operator socket, SCADA,
// systemd notifier, schedule), the real-time loop or the one virtual-time loop
// (loop::run_virtual_time), and the shutdown in its order (motors stopped, links stopped, services
// stopped, state saved, what was saved said). `acequia run`, `acequia safe-stop` and the virtual
// run all go through it; main() only parses the command line (app/cli.hpp).
#include <cstdint>
#include <memory>
#include <string>

#include "acequia/hal/lifecycle.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/hal_factory.hpp"
#include "acequia/runtime/instance_lock.hpp"
#include "acequia/runtime/loop_clock.hpp"
#include "acequia/runtime/state_keeper.hpp"
#include "acequia/runtime/telemetry.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {
class ScadaServer;
class Logger;
class ControlServer;
class Notifier;
class ScheduleRunner;
}  // namespace acequia::runtime

namespace acequia::app {

struct RunOptions {
  bool virtual_time = false;  // the simulated canal, as fast as possible
  bool no_rt = false;         // no mlockall, no SCHED_FIFO (development)
  double duration_s = 0.0;    // plant time; 0: until SIGTERM/SIGINT
};

// Exit statuses (also `acequia --help`).
inline constexpr int kExitOk = 0, kExitError = 1, kExitConfig = 2, kExitStartup = 3;

class Application {
 public:
  // box: loaded and prepared for its backend (runtime::prepare_backend); kept by reference.
  Application(runtime::Loaded& box, runtime::HalBackends backends);
  ~Application();
  Application(const Application&) = delete;
  Application& operator=(const Application&) = delete;

  // `acequia run`: the whole run, from the locks to the last log line; the exit status.
  int run(const RunOptions& o);
  // `acequia safe-stop`: every gate halted from outside a dead controller; the exit status.
  int safe_stop();

 private:
  bool acquire_locks();
  bool open_hal(const RunOptions& o);
  bool start_loop();
  bool start_services();
  const char* run_real_time(long max_ticks);
  const char* run_virtual(long max_ticks);
  void publish();
  int shut_down(const char* fatal);
  void log_timing();

  runtime::Loaded& box_;
  runtime::HalBackends backends_;
  RunOptions opt_{};
  std::shared_ptr<spdlog::logger> log_;
  runtime::InstanceLock instance_lock_, socket_lock_;
  runtime::HalHandle hal_handle_;
  std::unique_ptr<hal::Lifecycle> hal_;
  std::unique_ptr<runtime::ScaledLoopClock> clock_;
  std::unique_ptr<loop::ControlLoop> loop_;
  std::unique_ptr<runtime::SnapshotBus> bus_;
  std::unique_ptr<runtime::StateKeeper> keeper_;
  std::unique_ptr<runtime::ScadaServer> scada_;
  std::unique_ptr<runtime::TelemetryRing> telemetry_;
  std::unique_ptr<runtime::Logger> logger_;
  std::unique_ptr<runtime::ControlServer> server_;
  std::unique_ptr<runtime::Notifier> notifier_;
  std::unique_ptr<runtime::ScheduleRunner> schedule_;
  std::uint64_t loaded_seq_ = 0;
};

// `acequia check`: the summary of a valid configuration (what runs, on what, with which gains).
void print_summary(const runtime::Loaded& box, runtime::HalBackends backends);
// The persisted state restored into a started loop (before its first snapshot is published);
// returns the loaded save's number (0: none).
std::uint64_t restore_state(const runtime::Loaded& box, loop::ControlLoop& lp, spdlog::logger& log);
// A directory the controller must write (logs, state) cannot take a new file: why (empty: fine).
std::string unwritable_dir(const std::string& dir);

}  // namespace acequia::app
