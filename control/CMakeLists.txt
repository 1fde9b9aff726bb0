# control/: the runtime law and its maths (acequia_control): models, exact discretisation, the
# fine-step chain simulator, the state layout of a design, the runtime Controller (GPC, GPC+GPI,
# PI, limits), the closed-loop check of a gains file, metrics. No I/O, no clock, no logging;
# allocation-free and noexcept after init().
add_library(acequia_control
  src/discretize.cpp
  src/chain_sim.cpp
  src/state_layout.cpp
  src/controller.cpp
  src/closed_loop.cpp
  src/metrics.cpp)
target_include_directories(acequia_control PUBLIC include)
target_link_libraries(acequia_control PUBLIC Eigen3::Eigen fmt::fmt PRIVATE acequia_warnings)
# Gains holds fixed-maximum-size matrices (no heap in the loop); they are members of a heap object,
# never stack variables, so Eigen's guard against big stack objects is raised accordingly.
target_compile_definitions(acequia_control PUBLIC EIGEN_STACK_ALLOCATION_LIMIT=2097152)

# control/offline/: the offline maths, apart from the runtime law (never linked into the deployed
# firmware: tests/link_boundary.py checks the acequia binary for it).
add_subdirectory(offline)
