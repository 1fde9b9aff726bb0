# Sanitizer and fuzzing builds (clang only; presets asan, tsan and fuzz; docs/SAFETY.md "Sanitizers and
# fuzzing").
#   ACEQUIA_SANITIZE=address   ASan + UBSan, every report fatal (-fno-sanitize-recover=all)
#   ACEQUIA_SANITIZE=thread    ThreadSanitizer
#   ACEQUIA_BUILD_FUZZERS=ON   (with address) adds libFuzzer's coverage instrumentation to all code and
#                              builds the harnesses of fuzz/, which alone link the libFuzzer driver.
#                              The tests of that tree are the ASan + UBSan tests as well (CI builds one
#                              tree for both: scripts/sanitize.sh).
# The flags apply to every target of the project (libraries, tests, tools), so a test links only
# instrumented project code; the system libraries (libstdc++, spdlog, fmt, libmodbus) are not
# instrumented, toml++ and Eigen are headers and are.
set(ACEQUIA_SANITIZE "" CACHE STRING "Sanitizer build: '' (none), address or thread (clang)")
set_property(CACHE ACEQUIA_SANITIZE PROPERTY STRINGS "" address thread)

if(ACEQUIA_BUILD_FUZZERS AND NOT ACEQUIA_SANITIZE STREQUAL "address")
  message(FATAL_ERROR "ACEQUIA_BUILD_FUZZERS needs ACEQUIA_SANITIZE=address (cmake --preset fuzz)")
endif()
if(ACEQUIA_SANITIZE STREQUAL "")
  return()
endif()
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "ACEQUIA_SANITIZE=${ACEQUIA_SANITIZE} needs clang (use the asan, tsan or fuzz preset)")
endif()

set(_acequia_common -fno-omit-frame-pointer -fno-optimize-sibling-calls)
if(ACEQUIA_SANITIZE STREQUAL "address")
  set(_acequia_san -fsanitize=address,undefined -fno-sanitize-recover=all)
  add_compile_options(${_acequia_common} ${_acequia_san})
  add_link_options(${_acequia_san})
  if(ACEQUIA_BUILD_FUZZERS)
    add_compile_options(-fsanitize=fuzzer-no-link)  # fuzz/CMakeLists.txt links the harnesses with -fsanitize=fuzzer
  endif()
elseif(ACEQUIA_SANITIZE STREQUAL "thread")
  set(_acequia_san -fsanitize=thread)
  add_compile_options(${_acequia_common} ${_acequia_san})
  add_link_options(${_acequia_san})
else()
  message(FATAL_ERROR "ACEQUIA_SANITIZE: '${ACEQUIA_SANITIZE}' is not one of address, thread")
endif()
message(STATUS "acequia: sanitizer build ${ACEQUIA_SANITIZE}, fuzzers ${ACEQUIA_BUILD_FUZZERS}")
