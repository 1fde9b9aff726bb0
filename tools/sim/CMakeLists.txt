# The scenario runner: the firmware's control loop against the simulated canal in virtual time, with
# the metrics (acequia_simrun: acequia-sim, the tests, the bench).
add_library(acequia_simrun src/runner.cpp)
target_include_directories(acequia_simrun PUBLIC include)
target_link_libraries(acequia_simrun PUBLIC acequia_sim_files acequia_loop PRIVATE acequia_qp fmt::fmt acequia_warnings)

add_executable(acequia-sim acequia_sim.cpp)
target_link_libraries(acequia-sim PRIVATE acequia_app acequia_simrun acequia_sim_files CLI11::CLI11 fmt::fmt acequia_warnings)
install(TARGETS acequia-sim RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
