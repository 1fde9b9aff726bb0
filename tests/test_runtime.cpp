// The firmware runtime's pure parts: the operator command language (strict numbers), the rotating
// file, the journal sink's priorities and structured fields, strict number parsing.
#include <gtest/gtest.h>
#include <spdlog/spdlog.h>

#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "acequia/config/site.hpp"
#include "acequia/config/strict_number.hpp"
#include "acequia/runtime/log.hpp"
#include "acequia/runtime/operator_command.hpp"
#include "acequia/runtime/rotating_file.hpp"

using namespace acequia;

namespace {
const control::PlantModel& site() {
  static const control::PlantModel m = config::load_site(std::string(ACEQUIA_SITE_DIR) + "/site.toml");
  return m;
}
runtime::OperatorRequest parse(const std::string& line) {
  return runtime::parse_operator_line(line, site(), loop::LoopConfig{});
}
}  // namespace

TEST(StrictNumber, WholeTokensInRangeOnly) {
  long v = 0;
  EXPECT_TRUE(config::parse_int("3", 1, 3, &v));
  EXPECT_EQ(v, 3);
  for (const char* bad : {"", "4", "0", "1.9", "10abc", " 1", "1 ", "+1", "0x1", "1099511627777", "65537",
                          "-2147483648", "9223372036854775808"})
    EXPECT_FALSE(config::parse_int(bad, 1, 3, &v)) << bad;
  double d = 0;
  EXPECT_TRUE(config::parse_real("0.85", &d));
  EXPECT_DOUBLE_EQ(d, 0.85);
  EXPECT_TRUE(config::parse_real("-1e-3", &d));
  for (const char* bad : {"", "nan", "inf", "-inf", "0.8x", "1e999", "+1", " 1", "0x1p-1", "1,5"})
    EXPECT_FALSE(config::parse_real(bad, &d)) << bad;
}

TEST(OperatorCommand, ValidCommands) {
  auto r = parse("setpoint 2 0.85 0.001");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.kind, loop::CommandKind::kSetpoint);
  EXPECT_EQ(r.command.index, 1);
  EXPECT_DOUBLE_EQ(r.command.value, 0.85);
  EXPECT_DOUBLE_EQ(r.command.ramp_m_s, 0.001);
  r = parse("mode all hold\r");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.kind, loop::CommandKind::kBoxMode);
  r = parse("  manual\t3   0.3 ");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.index, 2);
  EXPECT_EQ(parse("status").kind, runtime::OperatorRequest::Kind::kStatus);
  EXPECT_EQ(parse("rearm").command.kind, loop::CommandKind::kRearm);
}

TEST(OperatorCommand, IndicesAreNeverTruncated) {
  // 65537 and friends used to act on index 1 (int16 truncation); -2^31 was undefined behaviour.
  for (const char* line : {"setpoint 65537 0.8",
                           "mode 65538 hold",
                           "manual 65539 0.3",
                           "setpoint -2147483648 0.8",
                           "setpoint 10abc 0.8",
                           "setpoint 1.9 0.8",
                           "setpoint 1099511627777 0.8",
                           "setpoint 0 0.8",
                           "setpoint 4 0.8",
                           "manual 1 0.3 extra",
                           "setpoint 1 0.8 0.001 0",
                           "setpoint 1 nan",
                           "setpoint 1 1e999",
                           "mode 1 turbo",
                           "status now",
                           "",
                           "   ",
                           "frobnicate",
                           "setpoint 1 0.8\x01",
                           "setpoint 1 9.0",
                           "manual 1 5.0",
                           "setpoint 1 0.8 0.5"}) {
    const auto r = parse(line);
    EXPECT_EQ(r.kind, runtime::OperatorRequest::Kind::kRefused) << "'" << line << "'";
    EXPECT_EQ(r.reply.rfind("refused: ", 0), 0U) << r.reply;
  }
  EXPECT_NE(parse("setpoint 65537 0.8").reply.find("POOL must be a whole number 1..3, got '65537'"),
            std::string::npos);
  EXPECT_EQ(parse(std::string(600, 'x')).kind, runtime::OperatorRequest::Kind::kRefused);
}

TEST(RotatingFile, RotatesBySizeAndKeepsTheNewestFiles) {
  const auto dir = std::filesystem::temp_directory_path() / "acequia_rot_test";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string p = (dir / "actions.log").string();
  runtime::RotatingFile f(p, 100, 3, "h\n");
  std::string err;
  ASSERT_TRUE(f.open(&err)) << err;
  for (int i = 0; i < 50; ++i) ASSERT_TRUE(f.write(std::string(19, 'a' + static_cast<char>(i % 26)) + "\n"));
  f.close();
  EXPECT_TRUE(std::filesystem::exists(p));
  EXPECT_TRUE(std::filesystem::exists(p + ".1"));
  EXPECT_TRUE(std::filesystem::exists(p + ".2"));
  EXPECT_FALSE(std::filesystem::exists(p + ".3"));
  for (const auto& q : {p, p + ".1", p + ".2"}) {
    EXPECT_LE(std::filesystem::file_size(q), 100U) << q;
    std::ifstream in(q);
    std::string first;
    std::getline(in, first);
    EXPECT_EQ(first, "h") << q;  // every file starts with the header
  }
  EXPECT_GE(f.rotations(), 10);
  std::filesystem::remove_all(dir);
}

namespace {
std::vector<std::vector<std::string>> g_sent;
int fake_send(const struct iovec* iov, int n) {
  std::vector<std::string> m;
  for (int i = 0; i < n; ++i) m.emplace_back(static_cast<const char*>(iov[i].iov_base), iov[i].iov_len);
  g_sent.push_back(m);
  return 0;
}
bool has(const std::vector<std::string>& m, const std::string& f) {
  for (const auto& s : m)
    if (s == f) return true;
  return false;
}
}  // namespace

TEST(JournalSink, RealPrioritiesAndStructuredFields) {
  runtime::set_journal_send_for_tests(&fake_send);
  auto log = runtime::make_logger("debug", true);
  log->error("an error");
  log->warn("a warning");
  log->info("news");
  {
    runtime::LogFields f{{"ACEQUIA_POOL", "2"}, {"ACEQUIA_FAULT", "stuck"}};
    log->warn("pool 2: level fault latched: stuck");
    {
      runtime::LogFields g{{"ACEQUIA_POOL", "3"}};
      log->warn("inner");
    }
  }
  log->info("after");
  runtime::set_journal_send_for_tests(nullptr);
  ASSERT_EQ(g_sent.size(), 6U);
  EXPECT_TRUE(has(g_sent[0], "PRIORITY=3"));
  EXPECT_TRUE(has(g_sent[0], "MESSAGE=an error"));
  EXPECT_TRUE(has(g_sent[0], "SYSLOG_IDENTIFIER=acequia"));
  EXPECT_TRUE(has(g_sent[1], "PRIORITY=4"));
  EXPECT_TRUE(has(g_sent[2], "PRIORITY=6"));
  EXPECT_TRUE(has(g_sent[3], "ACEQUIA_POOL=2"));
  EXPECT_TRUE(has(g_sent[3], "ACEQUIA_FAULT=stuck"));
  EXPECT_TRUE(has(g_sent[4], "ACEQUIA_POOL=3"));   // the inner scope wins ...
  EXPECT_FALSE(has(g_sent[4], "ACEQUIA_POOL=2"));  // ... and the outer one is not sent twice
  EXPECT_TRUE(has(g_sent[4], "ACEQUIA_FAULT=stuck"));
  EXPECT_FALSE(has(g_sent[5], "ACEQUIA_POOL=2"));  // fields end with their scope
}
