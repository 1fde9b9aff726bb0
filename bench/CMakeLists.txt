find_package(benchmark REQUIRED)
add_executable(acequia-bench bench_control.cpp)
target_link_libraries(acequia-bench PRIVATE acequia_loop acequia_design acequia_config benchmark::benchmark fmt::fmt)
target_compile_definitions(acequia-bench PRIVATE ACEQUIA_SITE_DIR="${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc")
