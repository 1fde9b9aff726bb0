#include "acequia/formats/atomic_file.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {

bool write_file_atomic(const std::string& path, std::string_view text, std::string* err, unsigned mode) {
  auto fail = [&](const std::string& what, int e) {
    *err = fmt::format("{}: {}: {}", path, what, std::strerror(e));
    return false;
  };
  struct stat old {};
  if (::stat(path.c_str(), &old) == 0) mode = old.st_mode & 07777;
  const std::string tmp = path + ".tmp";
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC | O_NOFOLLOW, mode);
  if (fd < 0) return fail("cannot create " + tmp, errno);
  std::size_t off = 0;
  while (off < text.size()) {
    const ssize_t n = ::write(fd, text.data() + off, text.size() - off);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      const int e = n < 0 ? errno : EIO;
      ::close(fd);
      ::unlink(tmp.c_str());
      return fail("write", e);
    }
    off += static_cast<std::size_t>(n);
  }
  if (::fsync(fd) != 0) {
    const int e = errno;
    ::close(fd);
    ::unlink(tmp.c_str());
    return fail("fsync", e);
  }
  if (::close(fd) != 0) {
    const int e = errno;
    ::unlink(tmp.c_str());
    return fail("close", e);
  }
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    const int e = errno;
    ::unlink(tmp.c_str());
    return fail("rename from " + tmp, e);
  }
  // The rename is durable only once the directory is.
  const std::string dir = dir_of(path);
  const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd < 0) return fail("open its directory " + dir, errno);
  const int rc = ::fsync(dfd);
  const int e = errno;
  ::close(dfd);
  if (rc != 0) return fail("fsync of its directory " + dir, e);
  return true;
}

void write_file_atomic_or_throw(const std::string& path, std::string_view text, unsigned mode) {
  std::string err;
  if (!write_file_atomic(path, text, &err, mode)) throw ConfigError(err);
}

}  // namespace acequia::formats
