# Sanitizer and fuzzing builds (clang only): the presets asan, tsan and fuzz set ACEQUIA_SANITIZE.
#   address   ASan + UBSan, every report fatal (-fno-sanitize-recover=all)
#   thread    ThreadSanitizer
#   fuzzer    ASan + UBSan with libFuzzer coverage instrumentation on all code; only the harnesses
#             under fuzz/ link the libFuzzer driver (-fsanitize=fuzzer), everything else links as in
#             the address build.
# The flags apply to every target of the project (libraries, tests, tools), so a test links only
# instrumented project code; the system libraries (libstdc++, spdlog, libmodbus, toml++ is
# header-only) are not instrumented.
set(ACEQUIA_SANITIZE "" CACHE STRING "Sanitizer build: '' (none), address, thread or fuzzer (clang)")
set_property(CACHE ACEQUIA_SANITIZE PROPERTY STRINGS "" address thread fuzzer)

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
elseif(ACEQUIA_SANITIZE STREQUAL "thread")
  set(_acequia_san -fsanitize=thread)
  add_compile_options(${_acequia_common} ${_acequia_san})
  add_link_options(${_acequia_san})
elseif(ACEQUIA_SANITIZE STREQUAL "fuzzer")
  set(_acequia_san -fsanitize=address,undefined -fno-sanitize-recover=all)
  add_compile_options(${_acequia_common} ${_acequia_san} -fsanitize=fuzzer-no-link)
  add_link_options(${_acequia_san})
  # fuzz/CMakeLists.txt adds -fsanitize=fuzzer to the harnesses' link.
else()
  message(FATAL_ERROR "ACEQUIA_SANITIZE: '${ACEQUIA_SANITIZE}' is not one of address, thread, fuzzer")
endif()
message(STATUS "acequia: sanitizer build '${ACEQUIA_SANITIZE}'")
