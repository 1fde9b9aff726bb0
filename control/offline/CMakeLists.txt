# The offline designer, identifier and QP baseline: allocate, dynamic Eigen, NLopt (the designer).
# Used by the tools (tools/), the tests and the bench; never by the firmware.

# Design: the GPC problem, observer discretisation, PI tuning by ITSE (NLopt).
add_library(acequia_design src/design.cpp)
target_include_directories(acequia_design PUBLIC include)
target_link_libraries(acequia_design PUBLIC acequia_control Eigen3::Eigen PRIVATE NLopt::nlopt acequia_warnings)

# Identification of Eq. 10 models from step tests (acequia-identify): its own small searches.
add_library(acequia_identify src/identify.cpp src/identify_fit.cpp src/identify_pool.cpp src/identify_report.cpp
  src/identify_io.cpp)
target_include_directories(acequia_identify PUBLIC include)
target_link_libraries(acequia_identify PUBLIC acequia_control Eigen3::Eigen PRIVATE fmt::fmt acequia_warnings)

# The online constrained QP of the GPC problem: the baseline the constraint-aware law is measured
# against (acequia-sim --limits qp, tests, bench).
add_library(acequia_qp src/qp_baseline.cpp)
target_include_directories(acequia_qp PUBLIC include)
target_link_libraries(acequia_qp PUBLIC acequia_design acequia_control Eigen3::Eigen PRIVATE fmt::fmt acequia_warnings)
