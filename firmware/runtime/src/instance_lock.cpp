#include "acequia/runtime/instance_lock.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <sys/file.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

namespace acequia::runtime {

InstanceLock::~InstanceLock() {
  if (fd_ >= 0) ::close(fd_);  // the kernel drops the flock with the last descriptor
}

bool InstanceLock::acquire(const std::string& state_dir, std::string* err) {
  return acquire_file((std::filesystem::path(state_dir) / "acequia.lock").string(),
                      "the state directory " + state_dir, err);
}

bool InstanceLock::acquire_file(const std::string& lock_path, const std::string& what, std::string* err) {
  std::error_code ec;
  const auto parent = std::filesystem::path(lock_path).parent_path();
  if (!parent.empty()) std::filesystem::create_directories(parent, ec);
  path_ = lock_path;
  fd_ = ::open(path_.c_str(), O_RDWR | O_CREAT | O_CLOEXEC | O_NOFOLLOW, 0640);
  if (fd_ < 0) {
    *err = fmt::format("cannot open the lock {} (for {}): {}", path_, what, std::strerror(errno));
    return false;
  }
  if (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
    const int e = errno;
    char buf[32] = {};
    const ssize_t n = ::pread(fd_, buf, sizeof buf - 1, 0);
    std::string pid = n > 0 ? std::string(buf, static_cast<std::size_t>(n)) : "?";
    while (!pid.empty() && (pid.back() == '\n' || pid.back() == ' ')) pid.pop_back();
    *err =
        e == EWOULDBLOCK
            ? fmt::format("another acequia (pid {}) is already running with {} ({} is locked); stop it first",
                          pid, what, path_)
            : fmt::format("cannot lock {}: {}", path_, std::strerror(e));
    ::close(fd_);
    fd_ = -1;
    return false;
  }
  const std::string me = std::to_string(::getpid()) + "\n";
  if (::ftruncate(fd_, 0) != 0 || ::pwrite(fd_, me.data(), me.size(), 0) != static_cast<ssize_t>(me.size())) {
    // The lock itself holds; only the pid shown to a second instance is missing.
  }
  return true;
}

}  // namespace acequia::runtime
