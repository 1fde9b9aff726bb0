# Runtime maths (what the loop executes from the gains, and the layout the gains loader checks).
add_library(acequia_control
  src/discretize.cpp
  src/chain_sim.cpp
  src/state_layout.cpp
  src/closed_loop.cpp
  src/controller.cpp
  src/metrics.cpp)
target_include_directories(acequia_control PUBLIC include)
target_link_libraries(acequia_control PUBLIC Eigen3::Eigen fmt::fmt PRIVATE acequia_warnings)
# Gains holds fixed-maximum-size matrices (no heap in the loop); they are members of a heap object,
# never stack variables, so Eigen's guard against big stack objects is raised accordingly.
target_compile_definitions(acequia_control PUBLIC EIGEN_STACK_ALLOCATION_LIMIT=2097152)

# Offline design: allocates, uses dynamic Eigen and NLopt. Never linked into the deployed firmware
# (tests/link_boundary.py checks the acequia binary for it).
add_library(acequia_design src/design.cpp)
target_include_directories(acequia_design PUBLIC include)
target_link_libraries(acequia_design PUBLIC acequia_control Eigen3::Eigen PRIVATE NLopt::nlopt acequia_warnings)

# Offline identification from step tests (acequia-identify): allocates, dynamic Eigen, its own small
# searches (no NLopt); never linked into the firmware.
add_library(acequia_identify src/identify.cpp)
target_include_directories(acequia_identify PUBLIC include)
target_link_libraries(acequia_identify PUBLIC acequia_control Eigen3::Eigen PRIVATE fmt::fmt acequia_warnings)

# The online constrained QP of the GPC problem: the offline baseline the constraint-aware law is
# measured against (acequia-sim --limits qp, tests, bench). Allocates; never linked into the firmware.
add_library(acequia_qp src/qp_baseline.cpp)
target_include_directories(acequia_qp PUBLIC include)
target_link_libraries(acequia_qp PUBLIC acequia_design acequia_control Eigen3::Eigen PRIVATE fmt::fmt acequia_warnings)
