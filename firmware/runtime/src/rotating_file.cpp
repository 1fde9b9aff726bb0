#include "acequia/runtime/rotating_file.hpp"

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

bool RotatingFile::open(std::string* err) {
  if (f_ != nullptr) return true;
  f_ = std::fopen(path_.c_str(), "a");
  if (f_ == nullptr) {
    if (err != nullptr) *err = std::strerror(errno);
    return false;
  }
  bytes_ = std::ftell(f_);
  if (bytes_ == 0 && !header_.empty())
    bytes_ += static_cast<long>(std::fwrite(header_.data(), 1, header_.size(), f_));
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

bool RotatingFile::write(const std::string& text) {
  if (f_ != nullptr && bytes_ > 0 && bytes_ + static_cast<long>(text.size()) > max_bytes_) rotate();
  if (f_ == nullptr && !open(nullptr)) return false;
  const std::size_t n = std::fwrite(text.data(), 1, text.size(), f_);
  bytes_ += static_cast<long>(n);
  return n == text.size();
}

void RotatingFile::flush() {
  if (f_ != nullptr) std::fflush(f_);
}

void RotatingFile::close() {
  if (f_ != nullptr) std::fclose(f_);
  f_ = nullptr;
}

}  // namespace acequia::runtime
