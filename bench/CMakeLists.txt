# Test, bench and fuzz programs stay in their own build folder (build/bench/); the product's programs are in build/bin/.
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
find_package(benchmark REQUIRED)
add_executable(acequia-bench bench_control.cpp)
target_link_libraries(acequia-bench PRIVATE acequia_simrun acequia_qp acequia_design_files benchmark::benchmark fmt::fmt)
target_compile_definitions(acequia-bench PRIVATE ACEQUIA_SITE_DIR="${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc")

pkg_check_modules(MODBUS_B REQUIRED IMPORTED_TARGET libmodbus)
add_executable(acequia-bench-hal bench_hal.cpp)
target_link_libraries(acequia-bench-hal PRIVATE acequia_hal CLI11::CLI11 fmt::fmt PkgConfig::MODBUS_B)

# The Saint-Venant plant's speed (multiple of real time, cost per node per step) beside the linear
# Eq. 10 plant; figures in docs/HYDRAULICS.md.
add_executable(acequia-bench-hydraulics bench_hydraulics.cpp)
target_link_libraries(acequia-bench-hydraulics PRIVATE acequia_sim_files benchmark::benchmark
  fmt::fmt acequia_warnings)
target_compile_definitions(acequia-bench-hydraulics PRIVATE ACEQUIA_SITE_DIR="${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc")

# The cost of a durable state save (fsync of file and directory) against an unsynced write, same
# process; figures in docs/BENCHMARKS.md.
add_executable(acequia-bench-state bench_state.cpp)
target_link_libraries(acequia-bench-state PRIVATE acequia_runtime benchmark::benchmark fmt::fmt)
