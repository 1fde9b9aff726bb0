#pragma once
// The local operator socket (acequiactl): a Unix stream socket, one command line per connection,
// one answer back. Served on a thread of its own, every client at once (poll), each with its own
// deadlines: a client that is silent or trickles bytes holds only its own connection, never the
// server and never the loop; at the client limit the longest-idle client is dropped for the new
// one. Writes never raise SIGPIPE (MSG_NOSIGNAL): a client that closes without reading its answer
// costs nothing. Commands go to the loop through its lock-free command ring; the answer waits for
// the loop's verdict on that very command (the snapshot's recent results), and then for the state
// keeper to have made the change durable (a command answered "ok" survives a crash), without
// blocking the other clients. `status` too waits until what it shows is on disk (latched faults
// included). A client over the limit has its line read before it is told to try again (closing on
// an unread line would reset the connection and lose that answer). The socket's path is locked by
// the caller (runtime::InstanceLock on <socket>.lock); stop() removes only the socket it bound.
#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/snapshot_bus.hpp"
#include "acequia/runtime/state_keeper.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

class ControlServer {
 public:
  // keeper: nullptr answers without waiting for the disk (tests of the socket alone).
  ControlServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                std::shared_ptr<spdlog::logger> log, StateKeeper* keeper = nullptr);
  ~ControlServer();
  bool start(std::string* err);
  void stop();
  // Extra lines for `status` (the HAL's per-device diagnostics); called on the server's thread.
  void set_status_extra(std::function<std::vector<std::string>()> f) { extra_ = std::move(f); }
  // Connections dropped at the client limit, and for missing their deadlines (for tests and status).
  [[nodiscard]] std::uint64_t evicted() const noexcept { return evicted_.load(); }
  [[nodiscard]] std::uint64_t timed_out() const noexcept { return timed_out_.load(); }

 private:
  struct Client;
  struct Serving;  // run()'s state: its clients, poll set and refusal-log window
  void run();
  void on_line(Client& c, std::int64_t now);
  // run()'s parts. The poll set (true if a client waits for the loop or the disk); one client's
  // turn (false: done with, close it), by state; a newcomer at the client limit (false: it was
  // refused or queued for refusal, else room was made); accept every pending connection.
  bool poll_set(Serving& s);
  bool serve_client(Serving& s, Client& c, short rev, bool have_snap, std::int64_t now);
  bool read_refusing(Client& c, short rev, std::int64_t now);
  bool read_line(Serving& s, Client& c, short rev, std::int64_t now);
  void await_verdict(Serving& s, Client& c, bool have_snap, std::int64_t now);
  void await_durable(Client& c, std::int64_t now);
  bool write_answer(Client& c, std::int64_t now);
  bool make_room(Serving& s, int fd, std::int64_t now);
  void accept_clients(Serving& s, std::int64_t now);
  // Logs a refused command, at most kRefusalsLoggedPerWindow per window (the rest are counted).
  void log_refusal(Serving& s, const Client& c, const std::string& why);
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  std::shared_ptr<spdlog::logger> log_;
  std::function<std::vector<std::string>()> extra_;
  StateKeeper* keeper_ = nullptr;
  int fd_ = -1;
  unsigned long bound_dev_ = 0, bound_ino_ = 0;  // the socket file this server created
  std::uint32_t next_id_ = 1;
  std::atomic<std::uint64_t> evicted_{0}, timed_out_{0};
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
