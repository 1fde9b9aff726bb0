// The rig's fault-injection control socket: one line in, one line out (`help` lists the commands).
#include "rig_transports.hpp"

#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <map>
#include <vector>

namespace acequia::rig {

void control_thread(Rig& r, ControlServer& srv) {
  std::map<int, std::string> clients;  // fd -> partial line
  while (!r.stop.load()) {
    std::vector<pollfd> fds{{srv.fd, POLLIN, 0}};
    for (const auto& [fd, b] : clients) fds.push_back({fd, POLLIN, 0});
    if (::poll(fds.data(), fds.size(), 100) <= 0) continue;
    if (fds[0].revents & POLLIN) {
      const int c = ::accept4(srv.fd, nullptr, nullptr, SOCK_CLOEXEC);
      if (c >= 0) clients[c] = "";
    }
    for (std::size_t i = 1; i < fds.size(); ++i) {
      if (fds[i].revents == 0) continue;
      const int fd = fds[i].fd;
      char b[512];
      const ssize_t n = ::read(fd, b, sizeof b);
      if (n <= 0) {
        ::close(fd);
        clients.erase(fd);
        continue;
      }
      std::string& acc = clients[fd];
      acc.append(b, static_cast<std::size_t>(n));
      bool close_it = false;
      for (auto nl = acc.find('\n'); nl != std::string::npos; nl = acc.find('\n')) {
        std::string line = acc.substr(0, nl);
        acc.erase(0, nl + 1);
        if (!line.empty() && line.back() == '\r') line.pop_back();
        const std::string reply = r.control_command(line) + "\n";
        if (::send(fd, reply.data(), reply.size(), MSG_NOSIGNAL) < 0) close_it = true;
      }
      if (acc.size() > 4096) close_it = true;
      if (close_it) {
        ::close(fd);
        clients.erase(fd);
      }
    }
  }
  for (const auto& [fd, b] : clients) ::close(fd);
}

}  // namespace acequia::rig
