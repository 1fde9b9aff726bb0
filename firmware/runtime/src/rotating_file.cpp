#include "acequia/runtime/rotating_file.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

namespace acequia::runtime {

RotatingFile::RotatingFile(std::string path, long max_bytes, int files, std::string header)
    : path_(std::move(path)),
      header_(std::move(header)),
      max_bytes_(max_bytes),
      files_(files < 1 ? 1 : files) {}

RotatingFile::~RotatingFile() {
  close();
}

bool RotatingFile::write_all(const char* p, std::size_t n, int* err) {
  std::size_t off = 0;
  while (off < n) {
    const ssize_t w = ::write(fd_, p + off, n - off);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) {
      *err = w < 0 ? errno : EIO;
      return false;
    }
    off += static_cast<std::size_t>(w);
  }
  return true;
}

bool RotatingFile::open(std::string* err) {
  if (fd_ >= 0) return true;
  fd_ = ::open(path_.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0640);
  if (fd_ < 0) {
    last_error_ = std::strerror(errno);
    if (err != nullptr) *err = last_error_;
    return false;
  }
  struct stat st {};
  bytes_ = ::fstat(fd_, &st) == 0 && S_ISREG(st.st_mode) ? static_cast<long>(st.st_size) : 0;
  if (bytes_ == 0 && !header_.empty()) {
    int e = 0;
    if (!write_all(header_.data(), header_.size(), &e)) {
      last_error_ = std::strerror(e);
      if (err != nullptr) *err = last_error_;
      if (::ftruncate(fd_, 0) != 0) {
        // nothing more can be done: the next open writes the header again
      }
      close();
      return false;
    }
    bytes_ = static_cast<long>(header_.size());
  }
  return true;
}

void RotatingFile::rotate() {
  close();
  std::error_code ec;
  if (files_ == 1) {
    std::filesystem::remove(path_, ec);
  } else {
    for (int i = files_ - 1; i >= 1; --i) {
      const std::string from = i == 1 ? path_ : path_ + "." + std::to_string(i - 1);
      std::filesystem::rename(from, path_ + "." + std::to_string(i), ec);
    }
  }
  ++rotations_;
}

void RotatingFile::append(std::string_view record) {
  const long queued = static_cast<long>(pending_.size());
  if (fd_ >= 0 && bytes_ + queued > 0 && bytes_ + queued + static_cast<long>(record.size()) > max_bytes_) {
    flush();
    if (bytes_ > 0) rotate();
  }
  pending_.append(record);
  ++pending_records_;
}

bool RotatingFile::flush() {
  if (pending_.empty()) return true;
  int e = 0;
  bool ok = fd_ >= 0 || open(nullptr);
  if (ok) {
    ok = write_all(pending_.data(), pending_.size(), &e);
    if (ok) {
      bytes_ += static_cast<long>(pending_.size());
      written_records_ += pending_records_;
    } else {
      last_error_ = std::strerror(e);
      // No torn record: cut the file back to where this write began (O_APPEND: the end).
      if (::ftruncate(fd_, bytes_) != 0) {
        // the next successful write starts after whatever part of a record is left
      }
    }
  }
  if (!ok) {
    ++failed_writes_;
    lost_records_ += pending_records_;
  }
  pending_.clear();
  pending_records_ = 0;
  return ok;
}

void RotatingFile::close() {
  flush();
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

}  // namespace acequia::runtime
