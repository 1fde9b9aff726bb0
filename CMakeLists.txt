cmake_minimum_required(VERSION 3.25)
project(acequia VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

option(ACEQUIA_WERROR "Treat warnings as errors" ON)
option(ACEQUIA_BUILD_TESTS "Build the tests" ON)
option(ACEQUIA_BUILD_BENCH "Build the benchmarks" ON)

# Strict warnings for the project's own code; never -ffast-math (it deletes isnan checks).
add_library(acequia_warnings INTERFACE)
target_compile_options(acequia_warnings INTERFACE
  -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wsign-conversion -Wold-style-cast
  -Wnon-virtual-dtor -Woverloaded-virtual -Wdouble-promotion
  -fno-fast-math
  $<$<BOOL:${ACEQUIA_WERROR}>:-Werror>)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(spdlog REQUIRED)
find_package(fmt REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(TOMLPP REQUIRED IMPORTED_TARGET tomlplusplus)
find_package(CLI11 CONFIG REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(NLopt REQUIRED)

add_compile_definitions(ACEQUIA_VERSION_STRING="${PROJECT_VERSION}")

add_subdirectory(control)
add_subdirectory(hal)
add_subdirectory(sim_hal)
add_subdirectory(firmware)

if(ACEQUIA_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(ACEQUIA_BUILD_BENCH)
  add_subdirectory(bench)
endif()
