#pragma once
// An append-only text file rotated by size: name -> name.1 -> name.2 ... (the oldest dropped), so a
// controller that runs for years keeps a bounded amount on disk. Used for the action log and the
// telemetry. Non-RT (the logger thread).
#include <cstdio>
#include <string>

namespace acequia::runtime {

class RotatingFile {
 public:
  // files: how many are kept in all, the live one included (>= 1). header: written at the top of
  // every new file (empty: none).
  RotatingFile(std::string path, long max_bytes, int files, std::string header = {});
  ~RotatingFile();
  RotatingFile(const RotatingFile&) = delete;
  RotatingFile& operator=(const RotatingFile&) = delete;
  // Opens (appending) if needed; false with *err when the file cannot be opened.
  bool open(std::string* err);
  // Appends `text`; rotates first when the file has reached max_bytes. False on a write error.
  bool write(const std::string& text);
  void flush();
  void close();
  [[nodiscard]] const std::string& path() const { return path_; }
  [[nodiscard]] long rotations() const { return rotations_; }

 private:
  void rotate();
  std::string path_, header_;
  long max_bytes_;
  int files_;
  std::FILE* f_ = nullptr;
  long bytes_ = 0, rotations_ = 0;
};

}  // namespace acequia::runtime
