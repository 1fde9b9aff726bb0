#pragma once
// One controller per state directory and per operator socket: `acequia run` takes an exclusive lock
// on <state>/acequia.lock and on <socket>.lock (flock, released by the kernel when the process ends,
// however it ends) and refuses to start when another process holds either -- two controllers would
// fight over the same gates and state file, and a second one on the same socket path would take the
// operator's socket away from the one running the gates (and delete it when it stopped).
#include <string>

namespace acequia::runtime {

class InstanceLock {
 public:
  InstanceLock() = default;
  ~InstanceLock();
  InstanceLock(const InstanceLock&) = delete;
  InstanceLock& operator=(const InstanceLock&) = delete;
  // <state_dir>/acequia.lock. False with *err naming the holder's pid when another process has it.
  bool acquire(const std::string& state_dir, std::string* err);
  // Any lock file (created with its folder if missing); `what` names the resource in the message.
  bool acquire_file(const std::string& lock_path, const std::string& what, std::string* err);
  [[nodiscard]] const std::string& path() const { return path_; }
  [[nodiscard]] bool held() const { return fd_ >= 0; }

 private:
  int fd_ = -1;
  std::string path_;
};

}  // namespace acequia::runtime
