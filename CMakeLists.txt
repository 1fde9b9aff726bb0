cmake_minimum_required(VERSION 3.25)
project(acequia VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
# Every program in one folder of the build tree (build/bin), whatever folder its source is in.
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

include(GNUInstallDirs)

option(ACEQUIA_WERROR "Treat warnings as errors" ON)
option(ACEQUIA_BUILD_TESTS "Build the tests" ON)
option(ACEQUIA_BUILD_BENCH "Build the benchmarks" ON)
option(ACEQUIA_BUILD_FUZZERS "Build the libFuzzer harnesses (fuzz/; needs ACEQUIA_SANITIZE=address: the fuzz preset)" OFF)

# ASan+UBSan, TSan and fuzzing builds (presets asan, tsan, fuzz; docs/SAFETY.md "Sanitizers and fuzzing").
include(cmake/Sanitizers.cmake)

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
find_package(NLopt REQUIRED)

add_compile_definitions(ACEQUIA_VERSION_STRING="${PROJECT_VERSION}")

# Every executable's main() goes through acequia::guarded_main (hal/include/acequia/hal/guarded_main.hpp,
# the platform's program entry as ArduPilot's AP_HAL_MAIN is): header-only, so a program that needs
# nothing else of the HAL (acequiactl) links no HAL library for it.
add_library(acequia_app INTERFACE)
target_include_directories(acequia_app INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/hal/include)
# The layers, bottom up (docs/ARCHITECTURE.md): nothing includes or links anything above it.
add_subdirectory(control)   # the runtime law's maths; control/offline: designer, identifier, QP
add_subdirectory(hal)       # the HAL interface and the field backends (Modbus, CAN)
add_subdirectory(sim_hal)   # the same interface over simulated canals
add_subdirectory(formats)   # the files: site, gains, device profiles, design settings, scenarios, hydraulics
add_subdirectory(firmware)  # the box: loop, supervision, runtime services, acequia, acequiactl
add_subdirectory(tools)     # offline: acequia-design, acequia-identify, acequia-sim
add_subdirectory(rig)       # acequia-rig, the simulated bench

if(ACEQUIA_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(ACEQUIA_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(ACEQUIA_BUILD_FUZZERS)
  add_subdirectory(fuzz)
endif()

# ---- installation and the Debian package (CPack) ----
install(DIRECTORY deploy/sites/ DESTINATION ${CMAKE_INSTALL_DATADIR}/acequia/sites PATTERN "*.draft" EXCLUDE)
install(DIRECTORY deploy/devices/ DESTINATION ${CMAKE_INSTALL_DATADIR}/acequia/devices)
install(FILES deploy/config/acequia.toml DESTINATION /etc/acequia)
install(FILES deploy/sites/pac-upc/gains.toml DESTINATION /etc/acequia)
install(FILES systemd/80-acequia-can.network DESTINATION /lib/systemd/network)
install(FILES systemd/acequia.service DESTINATION /lib/systemd/system)
install(FILES README.md docs/ARCHITECTURE.md docs/SAFETY.md docs/RESULTS.md docs/BENCHMARKS.md docs/OPERATIONS.md docs/RIG.md docs/SCADA.md docs/CONFIG.md
              deploy/config/acequia-sim.toml
        DESTINATION ${CMAKE_INSTALL_DOCDIR})
install(FILES deploy/debian/copyright DESTINATION ${CMAKE_INSTALL_DOCDIR})
# Debian wants a compressed changelog in the doc folder, reproducibly (gzip -n).
add_custom_command(OUTPUT ${CMAKE_BINARY_DIR}/changelog.gz
  COMMAND gzip -9n -c ${CMAKE_SOURCE_DIR}/deploy/debian/changelog > ${CMAKE_BINARY_DIR}/changelog.gz
  DEPENDS ${CMAKE_SOURCE_DIR}/deploy/debian/changelog)
add_custom_target(acequia_changelog ALL DEPENDS ${CMAKE_BINARY_DIR}/changelog.gz)
install(FILES ${CMAKE_BINARY_DIR}/changelog.gz DESTINATION ${CMAKE_INSTALL_DOCDIR})

set(CPACK_GENERATOR "DEB")
set(CPACK_PACKAGE_NAME "acequia")
set(CPACK_PACKAGE_VERSION "${PROJECT_VERSION}")
set(CPACK_PACKAGE_CONTACT "acequia developers <acequia@example.org>")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "real-time controller for irrigation-canal gates (GPC + GPI)")
set(CPACK_PACKAGE_DESCRIPTION "Reads the water levels of an irrigation canal and drives its gates\n with generalized predictive control and GPI disturbance observers\n designed offline into static gains, with supervision and fail-safe\n gate behaviour. Includes the offline designer and the simulator.")
set(CPACK_DEBIAN_PACKAGE_SECTION "misc")
set(CPACK_DEBIAN_PACKAGE_PRIORITY "optional")
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
set(CPACK_DEBIAN_PACKAGE_DEPENDS "adduser")
set(CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA "${CMAKE_SOURCE_DIR}/deploy/debian/conffiles;${CMAKE_SOURCE_DIR}/deploy/debian/postinst;${CMAKE_SOURCE_DIR}/deploy/debian/postrm")
set(CPACK_DEBIAN_PACKAGE_CONTROL_STRICT_PERMISSION ON)
set(CPACK_STRIP_FILES ON)
set(CPACK_PACKAGING_INSTALL_PREFIX "/usr")
include(CPack)

# ---- man pages, generated from each program's own --help and --version (help2man) ----
find_program(HELP2MAN help2man)
if(HELP2MAN)
  set(ACEQUIA_MAN_DIR ${CMAKE_BINARY_DIR}/man)
  set(ACEQUIA_MAN_PAGES)
  foreach(pair
      "acequia|the gate-controller firmware: check, run, safe-stop, install-gains"
      "acequia-sitl|the gate-controller firmware on the simulated canal, software in the loop"
      "acequiactl|talk to a running acequia over its operator socket"
      "acequia-design|design GPC, GPI observer and PI gains offline from a site and controller settings"
      "acequia-sim|run a scenario against the simulated canal in virtual time"
      "acequia-identify|identify a site model from a step-test trace"
      "acequia-rig|the simulated bench: the canal behind Modbus TCP/RTU and CAN devices")
    string(REPLACE "|" ";" parts "${pair}")
    list(GET parts 0 prog)
    list(GET parts 1 what)
    add_custom_command(OUTPUT ${ACEQUIA_MAN_DIR}/${prog}.1.gz
      COMMAND ${CMAKE_COMMAND} -E make_directory ${ACEQUIA_MAN_DIR}
      COMMAND ${HELP2MAN} --no-info --no-discard-stderr --section=1 "--name=${what}"
              --output=${ACEQUIA_MAN_DIR}/${prog}.1 $<TARGET_FILE:${prog}>
      COMMAND gzip -9nf ${ACEQUIA_MAN_DIR}/${prog}.1
      DEPENDS ${prog}
      COMMENT "man page ${prog}.1 (help2man)")
    list(APPEND ACEQUIA_MAN_PAGES ${ACEQUIA_MAN_DIR}/${prog}.1.gz)
  endforeach()
  add_custom_target(acequia_man ALL DEPENDS ${ACEQUIA_MAN_PAGES})
  install(FILES ${ACEQUIA_MAN_PAGES} DESTINATION ${CMAKE_INSTALL_MANDIR}/man1)
else()
  message(WARNING "help2man not found: no man pages (scripts/setup.sh installs it)")
endif()
