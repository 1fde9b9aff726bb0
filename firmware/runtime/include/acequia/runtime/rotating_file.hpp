#pragma once
// An append-only text file rotated by size: name -> name.1 -> name.2 ... (the oldest dropped), so a
// controller that runs for years keeps a bounded amount on disk. Used for the action log and the
// telemetry. Non-RT (the logger thread).
//
// Records (a line, or a few) are appended to a buffer and written with write(2) at flush(); a write
// that fails (a full disk: ENOSPC, an I/O error) is never silent: the file is cut back to its last
// whole record (no torn line), the records that did not make it are counted as lost, and the error
// is kept for the caller to report. The next flush tries again (the file is reopened if needed).
#include <cstdint>
#include <string>
#include <string_view>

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
  // Queues one record; rotates first (writing what is queued) when the file would pass max_bytes.
  void append(std::string_view record);
  // Writes what was queued. False when it could not all be written (see above).
  bool flush();
  void close();  // flushes first
  [[nodiscard]] const std::string& path() const { return path_; }
  [[nodiscard]] long rotations() const { return rotations_; }
  [[nodiscard]] std::uint64_t lost_records() const { return lost_records_; }
  [[nodiscard]] std::uint64_t failed_writes() const { return failed_writes_; }
  [[nodiscard]] std::uint64_t written_records() const { return written_records_; }
  [[nodiscard]] const std::string& last_error() const { return last_error_; }

 private:
  void rotate();
  bool write_all(const char* p, std::size_t n, int* err);
  std::string path_, header_;
  long max_bytes_;
  int files_;
  int fd_ = -1;
  long bytes_ = 0, rotations_ = 0;
  std::string pending_;
  std::uint64_t pending_records_ = 0, lost_records_ = 0, failed_writes_ = 0, written_records_ = 0;
  std::string last_error_;
};

}  // namespace acequia::runtime
