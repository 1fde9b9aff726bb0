#pragma once
// For a test program that replaces operator new(size_t) and operator delete(void*) to count
// allocations (malloc/free underneath): every other non-aligned form, paired with those, so that
// nothing allocated by one allocator is freed by another (ASan: alloc-dealloc-mismatch). Include it
// once, in the one file of the program that defines the counting pair.
#include <cstdlib>
#include <new>

// Every form that pairs with the ones above (nothrow: std::stable_sort's temporary buffer; arrays), so
// that nothing allocated here is freed by another allocator's delete (ASan: alloc-dealloc-mismatch).
// The aligned forms are not replaced: they stay the library's, new and delete alike.
void* operator new(std::size_t n, const std::nothrow_t&) noexcept {
  try {
    return ::operator new(n);
  } catch (const std::bad_alloc&) {
    return nullptr;
  }
}
void* operator new[](std::size_t n) {
  return ::operator new(n);
}
void* operator new[](std::size_t n, const std::nothrow_t& t) noexcept {
  return ::operator new(n, t);
}
void operator delete(void* p, const std::nothrow_t&) noexcept {
  std::free(p);
}
void operator delete[](void* p) noexcept {
  std::free(p);
}
void operator delete[](void* p, std::size_t) noexcept {
  std::free(p);
}
void operator delete[](void* p, const std::nothrow_t&) noexcept {
  std::free(p);
}
