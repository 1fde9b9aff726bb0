#pragma once
// One controller per state directory: `acequia run` takes an exclusive lock on
// <state>/acequia.lock (flock, released by the kernel when the process ends, however it ends) and
// refuses to start when another process holds it -- two controllers would fight over the same
// gates, state file and operator socket.
#include <string>

namespace acequia::runtime {

class InstanceLock {
 public:
  InstanceLock() = default;
  ~InstanceLock();
  InstanceLock(const InstanceLock&) = delete;
  InstanceLock& operator=(const InstanceLock&) = delete;
  // False with *err naming the holder's pid when another process has the lock.
  bool acquire(const std::string& state_dir, std::string* err);
  [[nodiscard]] const std::string& path() const { return path_; }

 private:
  int fd_ = -1;
  std::string path_;
};

}  // namespace acequia::runtime
