#pragma once
// The one way acequia replaces a file: write a temporary file beside it, fsync it, rename it over
// the old one, fsync the directory. A crash (or power cut) at any moment leaves either the old file
// or the new one, whole, never a mix and never neither; once this returns true the new content
// survives a power cut. Used by every writer of a file that matters (the persisted state, gains,
// identified models, installed gains).
#include <string>
#include <string_view>

namespace acequia::formats {

// Replaces `path` with `text` (mode for a new file; an existing file's mode is kept). False with
// *err (naming the file and the step that failed) on any error; the old file is then untouched and
// the temporary one removed.
bool write_file_atomic(const std::string& path, std::string_view text, std::string* err,
                       unsigned mode = 0640);
// The same, throwing ConfigError with the message instead.
void write_file_atomic_or_throw(const std::string& path, std::string_view text, unsigned mode = 0640);

}  // namespace acequia::formats
