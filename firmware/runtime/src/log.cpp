#include "acequia/runtime/log.hpp"

#include <spdlog/sinks/base_sink.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/spdlog.h>
#include <systemd/sd-journal.h>

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <mutex>
#include <vector>

namespace acequia::runtime {
namespace {

// syslog(3) priorities: 3 err, 4 warning, 5 notice, 6 info, 7 debug.
int syslog_priority(spdlog::level::level_enum l) {
  switch (l) {
    case spdlog::level::critical:
      return 2;
    case spdlog::level::err:
      return 3;
    case spdlog::level::warn:
      return 4;
    case spdlog::level::info:
      return 6;
    default:
      return 7;
  }
}

struct Field {
  const char* name;
  std::string value;
};
thread_local std::vector<Field> t_fields;
thread_local std::vector<std::size_t> t_scopes;  // how many fields each live LogFields added

std::atomic<JournalSendFn> g_send{&sd_journal_sendv};

class JournalSink final : public spdlog::sinks::base_sink<std::mutex> {
 protected:
  void sink_it_(const spdlog::details::log_msg& msg) override {
    const int prio = syslog_priority(msg.level);
    std::vector<std::string> parts;
    parts.reserve(3 + t_fields.size());
    parts.push_back("MESSAGE=" + std::string(msg.payload.data(), msg.payload.size()));
    parts.push_back("PRIORITY=" + std::to_string(prio));
    parts.push_back("SYSLOG_IDENTIFIER=acequia");
    for (auto it = t_fields.rbegin(); it != t_fields.rend(); ++it) {
      bool shadowed = false;  // an inner scope's field of the same name wins
      for (auto jt = t_fields.rbegin(); jt != it; ++jt)
        shadowed = shadowed || std::string(jt->name) == it->name;
      if (!shadowed) parts.push_back(std::string(it->name) + "=" + it->value);
    }
    std::vector<iovec> iov;
    iov.reserve(parts.size());
    for (auto& p : parts) iov.push_back(iovec{p.data(), p.size()});
    if (g_send.load()(iov.data(), static_cast<int>(iov.size())) >= 0) return;
    // No journal to talk to: the stream journald reads understands "<N>" prefixes.
    std::fprintf(stderr, "<%d>%.*s\n", prio, static_cast<int>(msg.payload.size()), msg.payload.data());
    std::fflush(stderr);
  }
  void flush_() override {}
};

}  // namespace

bool running_under_journald() noexcept {
  return std::getenv("JOURNAL_STREAM") != nullptr;
}

std::shared_ptr<spdlog::logger> make_logger(const std::string& level, bool journal) {
  std::shared_ptr<spdlog::sinks::sink> sink;
  if (journal)
    sink = std::make_shared<JournalSink>();
  else
    sink = std::make_shared<spdlog::sinks::stderr_sink_mt>();
  auto log = std::make_shared<spdlog::logger>("acequia", sink);
  if (!journal) log->set_pattern("%Y-%m-%dT%H:%M:%S.%e %-5l %v");
  log->set_level(spdlog::level::from_str(level));
  log->flush_on(spdlog::level::info);
  return log;
}

LogFields::LogFields(std::initializer_list<std::pair<const char*, std::string>> fields) {
  for (const auto& f : fields) t_fields.push_back(Field{f.first, f.second});
  t_scopes.push_back(fields.size());
}

LogFields::~LogFields() {
  t_fields.resize(t_fields.size() - t_scopes.back());
  t_scopes.pop_back();
}

void set_journal_send_for_tests(JournalSendFn f) noexcept {
  g_send.store(f != nullptr ? f : &sd_journal_sendv);
}

}  // namespace acequia::runtime
