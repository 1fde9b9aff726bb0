#pragma once
// The firmware's log: spdlog with real syslog priorities (journald must see an error as an error).
// Under systemd (JOURNAL_STREAM set) a journal sink sends every line natively with PRIORITY,
// SYSLOG_IDENTIFIER and the structured fields in scope on the logging thread (ACEQUIA_POOL,
// ACEQUIA_GATE, ACEQUIA_FAULT, ...); if the journal cannot be reached, the line goes to stderr with
// a "<N>" priority prefix, which journald also understands. Elsewhere: stderr with a timestamp.
// Non-RT: only the logger and service threads log; the loop hands events over a lock-free ring.
#include <sys/uio.h>

#include <initializer_list>
#include <memory>
#include <string>
#include <utility>

namespace spdlog {
class logger;
}

namespace acequia::runtime {

// `journal`: send to the journal (default: when JOURNAL_STREAM is set).
std::shared_ptr<spdlog::logger> make_logger(const std::string& level, bool journal);
bool running_under_journald() noexcept;

// Structured fields for the lines this thread logs while the object lives (nestable, innermost
// wins). Names are journal field names: upper case, digits and '_'.
class LogFields {
 public:
  LogFields(std::initializer_list<std::pair<const char*, std::string>> fields);
  ~LogFields();
  LogFields(const LogFields&) = delete;
  LogFields& operator=(const LogFields&) = delete;
};

// The journal's send function, replaceable by tests (sd_journal_sendv by default).
using JournalSendFn = int (*)(const struct iovec* iov, int n);
void set_journal_send_for_tests(JournalSendFn f) noexcept;

}  // namespace acequia::runtime
