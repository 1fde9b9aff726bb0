#include "acequia/hal/thread.hpp"

#include <unistd.h>

#include <cstring>
#include <stdexcept>

namespace acequia::hal {

Thread::~Thread() {
  join();
}

void* Thread::trampoline(void* self) {
  auto* t = static_cast<Thread*>(self);
  pthread_setname_np(pthread_self(), t->name_.c_str());
  t->fn_();
  return nullptr;
}

bool Thread::start(const char* name, std::size_t stack_bytes, std::function<void()> fn, std::string* err) {
  if (started_) {
    if (err != nullptr) *err = "thread already started";
    return false;
  }
  fn_ = std::move(fn);
  name_ = std::string(name).substr(0, 15);
  const long page = ::sysconf(_SC_PAGESIZE);
  const auto pg = static_cast<std::size_t>(page > 0 ? page : 4096);
  std::size_t stack = (stack_bytes + pg - 1) / pg * pg;
  const auto min_stack = static_cast<std::size_t>(PTHREAD_STACK_MIN);
  if (stack < min_stack) stack = min_stack;
  pthread_attr_t attr;
  pthread_attr_init(&attr);
  pthread_attr_setstacksize(&attr, stack);
  const int rc = pthread_create(&tid_, &attr, &Thread::trampoline, this);
  pthread_attr_destroy(&attr);
  if (rc != 0) {
    if (err != nullptr) *err = std::string("cannot start thread ") + name_ + ": " + std::strerror(rc);
    return false;
  }
  started_ = true;
  return true;
}

void Thread::join() {
  if (!started_) return;
  pthread_join(tid_, nullptr);
  started_ = false;
}

}  // namespace acequia::hal
