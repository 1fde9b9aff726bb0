# Test, bench and fuzz programs stay in their own build folder (build/tests/); the product's programs are in build/bin/.
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
find_package(GTest REQUIRED)
include(GoogleTest)

# Independent reference data, kept in the repository (tests/data/README.md says where it came from).
set(ACEQUIA_REFERENCE_DIR "${CMAKE_SOURCE_DIR}/tests/data")
set(ACEQUIA_SITE_DIR "${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc")

# Test tiers (ctest labels; scripts/test.sh runs them in this order, --quick only the first two):
#   unit     pure functions and single parts     sim   closed loop in virtual time
#   process  the programs as processes           vm    SocketCAN inside the qemu VM
# (sanitizer and fuzz are the tiers of the sanitizer builds: scripts/sanitize.sh.) Every test has
# exactly one; scripts/test.sh fails on a test without one.
function(acequia_test name tier)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE acequia_simrun acequia_design_files GTest::gtest GTest::gtest_main fmt::fmt)
  target_compile_definitions(${name} PRIVATE ACEQUIA_REFERENCE_DIR="${ACEQUIA_REFERENCE_DIR}"
                                             ACEQUIA_SITE_DIR="${ACEQUIA_SITE_DIR}")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS ${tier})
endfunction()

acequia_test(test_reference unit test_reference.cpp)
acequia_test(test_design unit test_design.cpp)
acequia_test(test_files unit test_files.cpp)
acequia_test(test_closed_loop sim test_closed_loop.cpp)
# Saturated and unavailable gates, noise and quantisation, late steps (issue 10), virtual time.
acequia_test(test_real_conditions sim test_real_conditions.cpp)
acequia_test(test_sim_hal sim test_sim_hal.cpp)
acequia_test(test_chain sim test_chain.cpp)
acequia_test(test_supervision unit test_supervision.cpp)
acequia_test(test_codec unit test_codec.cpp)
acequia_test(test_lifecycle unit test_lifecycle.cpp)
acequia_test(test_runtime unit test_runtime.cpp)
acequia_test(test_profiles unit test_profiles.cpp)
target_link_libraries(test_profiles PRIVATE acequia_device_profiles)
target_compile_definitions(test_profiles PRIVATE ACEQUIA_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
target_link_libraries(test_runtime PRIVATE acequia_runtime acequia_app)
acequia_test(test_identify sim test_identify.cpp)
# 30 simulated days of random operation and faults in virtual time (ACEQUIA_SOAK_DAYS for more).
add_executable(test_soak test_soak.cpp)
target_link_libraries(test_soak PRIVATE acequia_simrun acequia_runtime GTest::gtest GTest::gtest_main fmt::fmt)
target_compile_definitions(test_soak PRIVATE ACEQUIA_REFERENCE_DIR="${ACEQUIA_REFERENCE_DIR}"
                                             ACEQUIA_SITE_DIR="${ACEQUIA_SITE_DIR}")
gtest_discover_tests(test_soak DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900 LABELS sim)
# The plants behind the simulated HAL (linear bit for bit, Saint-Venant), on either plant closed loop.
acequia_test(test_plant sim test_plant.cpp)
target_link_libraries(test_identify PRIVATE acequia_identify)

# The Saint-Venant plant: solver verification and the PAC-UPC calibration (own operator new to
# count allocations in step(); only the plant's libraries, not the loop).
add_executable(test_saint_venant test_saint_venant.cpp)
target_link_libraries(test_saint_venant PRIVATE acequia_sim_files GTest::gtest GTest::gtest_main fmt::fmt
  acequia_warnings)
target_compile_definitions(test_saint_venant PRIVATE ACEQUIA_SITE_DIR="${ACEQUIA_SITE_DIR}")
gtest_discover_tests(test_saint_venant DISCOVERY_TIMEOUT 60 PROPERTIES LABELS sim)

# The allocation counter replaces operator new/malloc for its whole binary: its own executable.
add_executable(test_no_alloc test_no_alloc.cpp)
target_link_libraries(test_no_alloc PRIVATE acequia_simrun acequia_runtime GTest::gtest fmt::fmt)
target_compile_definitions(test_no_alloc PRIVATE ACEQUIA_SITE_DIR="${ACEQUIA_SITE_DIR}")
add_test(NAME no_alloc_after_init COMMAND test_no_alloc)
set_tests_properties(no_alloc_after_init PROPERTIES LABELS sim)

# The command-line tools: exit codes and messages on good and bad input.
set(S ${ACEQUIA_SITE_DIR})
add_test(NAME cli_design_help COMMAND acequia-design --help)
set_tests_properties(cli_design_help PROPERTIES PASS_REGULAR_EXPRESSION "gains file")
add_test(NAME cli_sim_help COMMAND acequia-sim --help)
set_tests_properties(cli_sim_help PROPERTIES PASS_REGULAR_EXPRESSION "virtual time")
add_test(NAME cli_design_writes COMMAND acequia-design --site ${S}/site.toml --controller ${S}/controller-paper.toml
         --out ${CMAKE_CURRENT_BINARY_DIR}/gains-paper-regen.toml)
set_tests_properties(cli_design_writes PROPERTIES PASS_REGULAR_EXPRESSION "spectral radius[^\n]*0\\.9")
add_test(NAME cli_sim_runs COMMAND acequia-sim --scenario ${S}/scenarios/s1_pool1_step.toml --controller all
         --out ${CMAKE_CURRENT_BINARY_DIR}/cli_s1)
set_tests_properties(cli_sim_runs PROPERTIES PASS_REGULAR_EXPRESSION "wrote .*metrics.csv")
add_test(NAME cli_sim_bad_controller COMMAND acequia-sim --scenario ${S}/scenarios/s1_pool1_step.toml
         --controller lqr --out ${CMAKE_CURRENT_BINARY_DIR}/cli_bad)
set_tests_properties(cli_sim_bad_controller PROPERTIES PASS_REGULAR_EXPRESSION "--controller: 'lqr' is not one of")
add_test(NAME cli_sim_bad_controller_exit COMMAND acequia-sim --scenario ${S}/scenarios/s1_pool1_step.toml
         --controller lqr --out ${CMAKE_CURRENT_BINARY_DIR}/cli_bad)
set_tests_properties(cli_sim_bad_controller_exit PROPERTIES WILL_FAIL TRUE)
add_test(NAME cli_sim_missing_scenario COMMAND acequia-sim --scenario /nonexistent.toml --out ${CMAKE_CURRENT_BINARY_DIR}/x)
set_tests_properties(cli_sim_missing_scenario PROPERTIES PASS_REGULAR_EXPRESSION "/nonexistent.toml: cannot open file")
add_test(NAME cli_design_bad_site COMMAND acequia-design --site ${S}/controller.toml --controller ${S}/controller.toml
         --out ${CMAKE_CURRENT_BINARY_DIR}/x.toml)
set_tests_properties(cli_design_bad_site PROPERTIES PASS_REGULAR_EXPRESSION "controller.toml: design is not a known key")
add_test(NAME cli_design_bad_site_exit COMMAND acequia-design --site ${S}/controller.toml --controller ${S}/controller.toml
         --out ${CMAKE_CURRENT_BINARY_DIR}/x.toml)
set_tests_properties(cli_design_bad_site_exit PROPERTIES WILL_FAIL TRUE)
# acequia-sim on the Saint-Venant plant: a pool run dry stops the run naming pool, node and time
# (exit 3); a bad --plant is refused (exit 2); the step test on the hydraulic plant writes the trace with
# the historical PAC-UPC header (h{p}_m levels, u{g}_pos_m openings).
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/sv_dry.toml "[scenario]\nname = \"dry\"\nduration_s = 300\n\
site = \"${S}/site.toml\"\n[plant]\nkind = \"saint-venant\"\n[[events]]\nt_s = 60.0\nkind = \"offtake\"\n\
pool = 2\nvalue = 40.0\n")
add_test(NAME cli_sim_plant_refusal COMMAND sh -c "$<TARGET_FILE:acequia-sim> --scenario ${CMAKE_CURRENT_BINARY_DIR}/sv_dry.toml \
  --controller gpc-gpi --no-plot --out ${CMAKE_CURRENT_BINARY_DIR}/cli_dry; echo exit=$?")
set_tests_properties(cli_sim_plant_refusal PROPERTIES
  PASS_REGULAR_EXPRESSION "the saint-venant plant stopped the run \\(dry, gpc-gpi\\): t=61.000 s: pool 2 node [0-9]+[^\n]*runs dry.*exit=3")
add_test(NAME cli_sim_bad_plant COMMAND sh -c "$<TARGET_FILE:acequia-sim> --scenario ${S}/scenarios/s1_pool1_step.toml \
  --plant hydraulic --out ${CMAKE_CURRENT_BINARY_DIR}/cli_bad; echo exit=$?")
set_tests_properties(cli_sim_bad_plant PROPERTIES
  PASS_REGULAR_EXPRESSION "--plant: 'hydraulic' is not one of linear, saint-venant.*exit=2")
add_test(NAME cli_sim_id_steps_sv COMMAND sh -c "$<TARGET_FILE:acequia-sim> --scenario ${S}/scenarios/id_steps.toml \
  --plant saint-venant --controller gpc-gpi --no-plot --out ${CMAKE_CURRENT_BINARY_DIR}/cli_id_sv > /dev/null && \
  head -1 ${CMAKE_CURRENT_BINARY_DIR}/cli_id_sv/trace.csv")
set_tests_properties(cli_sim_id_steps_sv PROPERTIES PASS_REGULAR_EXPRESSION
  "^controller,t_s,h1_m,w1_m,u1_cmd_m,u1_pos_m,d1_est_m_s,mode1,h2_m,w2_m,u2_cmd_m,u2_pos_m,d2_est_m_s,mode2,h3_m,w3_m,u3_cmd_m,u3_pos_m,d3_est_m_s,mode3\n$")
# acequia-identify end to end: a step-test trace of the linear plant (two controllers in it), the model
# identified from it, and the designer taking that model as it is; help, version, refusals and their exit
# codes (1 refused, 2 bad input).
add_executable(identify_trace_gen identify_trace_gen.cpp)
target_link_libraries(identify_trace_gen PRIVATE acequia_identify acequia_formats fmt::fmt)
set(ID_DIR ${CMAKE_CURRENT_BINARY_DIR})
add_test(NAME cli_identify_trace COMMAND identify_trace_gen ${S}/site.toml ${ID_DIR}/id_trace.csv)
set_tests_properties(cli_identify_trace PROPERTIES FIXTURES_SETUP id_trace)
add_test(NAME cli_identify_writes COMMAND acequia-identify --site ${S}/site.toml --trace ${ID_DIR}/id_trace.csv
         --controller open-loop --out ${ID_DIR}/id_model.toml --report ${ID_DIR}/id_report.txt)
set_tests_properties(cli_identify_writes PROPERTIES FIXTURES_REQUIRED id_trace FIXTURES_SETUP id_model
  PASS_REGULAR_EXPRESSION "G33 = 0\\.4[0-9]*/\\(3[0-9][0-9][.0-9]* s \\+ 1\\).*wrote [^\n]*id_model.toml")
add_test(NAME cli_identify_design COMMAND acequia-design --site ${ID_DIR}/id_model.toml
         --controller ${S}/controller.toml --out ${ID_DIR}/id_gains.toml)
set_tests_properties(cli_identify_design PROPERTIES FIXTURES_REQUIRED id_model
  PASS_REGULAR_EXPRESSION "spectral radius[^\n]*0\\.9.*wrote")
add_test(NAME cli_identify_help COMMAND acequia-identify --help)
set_tests_properties(cli_identify_help PROPERTIES PASS_REGULAR_EXPRESSION "h\\{p\\}_m.*Exit status: 0 model written")
add_test(NAME cli_identify_version COMMAND acequia-identify --version)
set_tests_properties(cli_identify_version PROPERTIES PASS_REGULAR_EXPRESSION "^acequia-identify ${PROJECT_VERSION}")
add_test(NAME cli_identify_short COMMAND sh -c "$<TARGET_FILE:acequia-identify> --site ${S}/site.toml --trace \
  ${ID_DIR}/id_trace.csv --controller open-loop --window 0:300 --out ${ID_DIR}/id_short.toml; echo exit=$?")
set_tests_properties(cli_identify_short PROPERTIES FIXTURES_REQUIRED id_trace
  PASS_REGULAR_EXPRESSION "the record is too short: the window 0 .. 300 s.*exit=1")
# --gates is parsed strictly: "2x" was read as 2 by atoi.
add_test(NAME cli_identify_bad_gates COMMAND sh -c "$<TARGET_FILE:acequia-identify> --site ${S}/site.toml \
  --trace ${ID_DIR}/id_trace.csv --controller open-loop --gates 1:1,2x --out ${ID_DIR}/id_bad.toml; echo exit=$?")
set_tests_properties(cli_identify_bad_gates PROPERTIES FIXTURES_REQUIRED id_trace
  PASS_REGULAR_EXPRESSION "--gates: '1:1,2x' is not POOL:GATE.*exit=2")
add_test(NAME cli_identify_bad_controller COMMAND sh -c "$<TARGET_FILE:acequia-identify> --site ${S}/site.toml \
  --trace ${ID_DIR}/id_trace.csv --controller pi --out ${ID_DIR}/id_bad.toml; echo exit=$?")
set_tests_properties(cli_identify_bad_controller PROPERTIES FIXTURES_REQUIRED id_trace
  PASS_REGULAR_EXPRESSION "no rows for controller 'pi' \\(the trace has: gpc\\+gpi, open-loop\\).*exit=2")

# The shipped gains files are what the shipped settings produce today (designer deterministic).
add_test(NAME shipped_gains_up_to_date COMMAND ${CMAKE_COMMAND} -E compare_files
         ${CMAKE_CURRENT_BINARY_DIR}/gains-paper-regen.toml ${S}/gains-paper.toml)
set_tests_properties(shipped_gains_up_to_date PROPERTIES DEPENDS cli_design_writes)

# The firmware executable end to end (real time at a time scale): bad configs, SIGTERM mid-move,
# restart with torn/stale/mismatched/valid state, sd_notify READY/WATCHDOG (and WATCHDOG stopping
# when the loop stalls), wall-clock jump under libfaketime.
find_package(Python3 REQUIRED COMPONENTS Interpreter)
add_test(NAME firmware_e2e COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/firmware_test.py)
set_tests_properties(firmware_e2e PROPERTIES
  ENVIRONMENT "ACEQUIA_BIN=${CMAKE_BINARY_DIR}/bin;ACEQUIA_SRC=${CMAKE_SOURCE_DIR}"
  RUN_SERIAL TRUE TIMEOUT 300 LABELS process)

# The Debian package: contents, lintian, systemd-analyze verify/security, install into a throw-away
# root, the installed binary's check mode and the installed unit's command line under NOTIFY_SOCKET.
add_test(NAME package COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/package_test.py)
set_tests_properties(package PROPERTIES ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR}" RUN_SERIAL TRUE TIMEOUT 900
  LABELS process)

# The Modbus backend against sensors emulated by python3-pymodbus (Debian's /usr/bin/python3).
add_executable(test_modbus_peer test_modbus_peer.cpp)
target_link_libraries(test_modbus_peer PRIVATE acequia_hal GTest::gtest GTest::gtest_main)
target_compile_definitions(test_modbus_peer PRIVATE ACEQUIA_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
add_test(NAME modbus_pymodbus_peer COMMAND test_modbus_peer)
set_tests_properties(modbus_pymodbus_peer PROPERTIES TIMEOUT 120 LABELS process)

# Modbus replies are checked before a value is used: LibmodbusIo against an in-process hostile Modbus
# TCP peer on loopback (wrong unit id, MBAP lengths, protocol id, function, byte count, transaction
# id, truncated replies, FC 16 echoes), and the pure validator (hal/modbus_reply.hpp).
add_executable(test_modbus_reply test_modbus_reply.cpp)
target_link_libraries(test_modbus_reply PRIVATE acequia_hal acequia_warnings GTest::gtest GTest::gtest_main)
gtest_discover_tests(test_modbus_reply DISCOVERY_TIMEOUT 60 PROPERTIES LABELS unit)

# SocketCAN on a real vcan interface, inside the qemu VM of tests/vm/vcan-vm (this kernel has no
# AF_CAN), and a frame check against can-utils' candump in that VM. One VM at a time.
add_executable(test_can_vcan test_can_vcan.cpp)
target_link_libraries(test_can_vcan PRIVATE acequia_hal GTest::gtest GTest::gtest_main)
set(VCAN_VM "${CMAKE_SOURCE_DIR}/tests/vm/vcan-vm")
# The harness itself: exit status, stdout/stderr, a CAN_RAW round trip, --share, --add, timeout.
add_test(NAME vm_selftest COMMAND bash ${CMAKE_SOURCE_DIR}/tests/vm/selftest.sh)
set_tests_properties(vm_selftest PROPERTIES RUN_SERIAL TRUE TIMEOUT 300 LABELS vm
                     PASS_REGULAR_EXPRESSION " passed, 0 failed")
add_test(NAME can_vcan COMMAND ${VCAN_VM} --share ${CMAKE_BINARY_DIR} --timeout 240 --
         $<TARGET_FILE:test_can_vcan> --gtest_filter=-Can.SendOneCommandForCandump)
set_tests_properties(can_vcan PROPERTIES RUN_SERIAL TRUE TIMEOUT 300 LABELS vm PASS_REGULAR_EXPRESSION "PASSED  \\] 2 tests")
add_test(NAME can_candump COMMAND ${VCAN_VM} --share ${CMAKE_BINARY_DIR} --timeout 240 -- sh -c
         "candump -n1 -L vcan0 > ${CMAKE_BINARY_DIR}/candump.out & $<TARGET_FILE:test_can_vcan> --gtest_filter=Can.SendOneCommandForCandump > /dev/null; wait; cat ${CMAKE_BINARY_DIR}/candump.out")
set_tests_properties(can_candump PROPERTIES RUN_SERIAL TRUE TIMEOUT 300 LABELS vm
                     PASS_REGULAR_EXPRESSION "vcan0 202#CCA7040001000700")

# The field HAL's backends with fake buses (Modbus exception/timeout/link handling, CAN heartbeat,
# echo and bus-off): byte level, no bus needed.
acequia_test(test_field_hal unit test_field_hal.cpp)
pkg_check_modules(MODBUS_T REQUIRED IMPORTED_TARGET libmodbus)
target_link_libraries(test_field_hal PRIVATE PkgConfig::MODBUS_T)

# The SCADA Modbus TCP server of the firmware against mbpoll and python3-pymodbus (Debian's
# /usr/bin/python3 has pymodbus), on the simulated canal; ports 15020-15029.
add_test(NAME scada COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/scada_test.py)
set_tests_properties(scada PROPERTIES
  ENVIRONMENT "ACEQUIA_BIN=${CMAKE_BINARY_DIR}/bin;ACEQUIA_SRC=${CMAKE_SOURCE_DIR}"
  LABELS process TIMEOUT 180)

# acequia-rig (the simulated bench) against mbpoll, python3-pymodbus (Debian's /usr/bin/python3) and a
# socat pty pair for RTU; its CAN gates on vcan inside the VM, checked with cansend/candump. Ports
# 15110-15119.
add_test(NAME rig_modbus COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/rig_test.py)
set_tests_properties(rig_modbus PROPERTIES LABELS process TIMEOUT 180
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")
if(NOT DEFINED VCAN_VM)
  set(VCAN_VM "${CMAKE_SOURCE_DIR}/tests/vm/vcan-vm")
endif()
add_test(NAME rig_can_vm COMMAND ${VCAN_VM} --share ${CMAKE_BINARY_DIR} --share ${CMAKE_SOURCE_DIR}
         --add /usr/bin/socat --add $<TARGET_FILE:acequia-rig> --timeout 150 --
         bash ${CMAKE_SOURCE_DIR}/tests/rig_can_vm.sh $<TARGET_FILE:acequia-rig>
         ${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc/site.toml)
# The VM stands for the rig's own machine: qemu at SCHED_FIFO 10 where permitted (tests/vm/vcan-vm).
set_tests_properties(rig_can_vm PROPERTIES RUN_SERIAL TRUE TIMEOUT 180 LABELS vm
  PASS_REGULAR_EXPRESSION "rig_can_vm: all checks passed" ENVIRONMENT "ACEQUIA_VM_RT=10")

# The hardware-in-the-loop bench: the firmware on its field HAL and acequia-rig as two processes.
# S1 over Modbus TCP, and with the sensors on Modbus RTU over a socat pty pair, each compared
# with the virtual-time run (settling within 10 %, levels within 5 mm); faults over the bench
# (a silent sensor, a stalled gate, the rig killed and restarted). Ports 15130-15139. Serial:
# they run at 20x real time and should not share the two cores with other tests.
foreach(variant tcp rtu faults profiles)
  add_test(NAME bench_${variant} COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/bench_test.py ${variant})
  set_tests_properties(bench_${variant} PROPERTIES LABELS process TIMEOUT 240 RUN_SERIAL TRUE
    ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")
endforeach()
# The same bench with the gates on CAN (the real SocketCAN backend on vcan0), inside the VM: S1
# against the virtual-time run, then a gate's heartbeat lost and a bus-off with recovery.
add_test(NAME bench_can COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/bench_test.py can)
set_tests_properties(bench_can PROPERTIES LABELS vm TIMEOUT 420 RUN_SERIAL TRUE
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")
# The shipped bench configuration (field HAL against acequia-rig) is valid.
add_test(NAME cli_check_bench_config COMMAND acequia check --config ${CMAKE_SOURCE_DIR}/deploy/config/acequia-bench.toml)
set_tests_properties(cli_check_bench_config PROPERTIES PASS_REGULAR_EXPRESSION "field: sensors Modbus tcp:127.0.0.1:1502")
# `acequia check` names the GPC reference trajectory the installed gains carry (the identified design's).
add_test(NAME cli_check_reference_trajectory COMMAND sh -c
  "sed -e 's|\\.\\./sites/pac-upc/site.toml|${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc/identified/site.toml|' -e 's|\\.\\./sites/pac-upc/gains.toml|${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc/identified/gains.toml|' ${CMAKE_SOURCE_DIR}/deploy/config/acequia-sim.toml > ${CMAKE_CURRENT_BINARY_DIR}/check-identified.toml && $<TARGET_FILE:acequia-sitl> check --config ${CMAKE_CURRENT_BINARY_DIR}/check-identified.toml")
set_tests_properties(cli_check_reference_trajectory PROPERTIES
  PASS_REGULAR_EXPRESSION "design 'identified'.*GPC reference trajectory[^\n]*pool 1 60 s, pool 2 120 s, pool 3 90 s\n  plain GPC disturbance model[^\n]*pool 1 180 s \\(T filter 20 s\\), pool 2 180 s \\(T filter 20 s\\), pool 3 180 s \\(T filter 20 s\\)")
# The field HAL's configuration: bad [hal.sensors]/[hal.gates] refused naming the key; devices not
# answering at start-up refuse the start (exit 3, nothing commanded). Port 15190.
add_test(NAME field_config COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/field_config_test.py)
set_tests_properties(field_config PROPERTIES LABELS process TIMEOUT 120
  ENVIRONMENT "ACEQUIA_BIN=${CMAKE_BINARY_DIR}/bin;ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")

# The field-bus benchmark script itself (docs/BENCHMARKS.md) runs end to end: both parts complete
# with no bus errors (its figures are printed, never asserted). Found broken once (a shell variable
# of the VM's command expanded on the host).
if(ACEQUIA_BUILD_BENCH)
  add_test(NAME bench_hal_cycle_runs COMMAND bash ${CMAKE_SOURCE_DIR}/bench/hal_cycle.sh ${CMAKE_BINARY_DIR} 50)
  set_tests_properties(bench_hal_cycle_runs PROPERTIES LABELS vm TIMEOUT 300 RUN_SERIAL TRUE
                       PASS_REGULAR_EXPRESSION "50 cycles, 0 errors.*500 round trips, 0 without echo")
endif()

# The deployed firmware links only what it runs (no designer, NLopt, identifier, scenario runner or
# libcrypto); package_test.py runs the same check on the installed, stripped binary.
add_test(NAME link_boundary COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/link_boundary.py
         $<TARGET_FILE:acequia>)
set_tests_properties(link_boundary PROPERTIES PASS_REGULAR_EXPRESSION "libraries, symbols, strings clean")
# The check can fail: acequia-sitl carries the simulator, and the same check refuses it.
add_test(NAME link_boundary_catches_the_simulator COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/link_boundary.py
         $<TARGET_FILE:acequia-sitl>)
set_tests_properties(link_boundary_catches_the_simulator PROPERTIES LABELS process
  PASS_REGULAR_EXPRESSION "contains 'acequia::sim_hal::SimCanal'.*contains the offline tools' text 'the pool runs dry'")

# The include graph is the layer diagram of docs/ARCHITECTURE.md (no arrow up, no cycle); the
# checker's self-test shows it finds both.
add_test(NAME include_layers COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/include_layers.py ${CMAKE_SOURCE_DIR})
set_tests_properties(include_layers PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "none up, no cycle")
add_test(NAME include_layers_self_test COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/include_layers.py --self-test)
set_tests_properties(include_layers_self_test PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "self-test passed")
# No product source file over 800 lines (functions over 120 are clang-tidy's readability-function-size);
# the same check with a limit every large file exceeds must fail, so it can.
add_test(NAME file_sizes COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/file_sizes.py ${CMAKE_SOURCE_DIR})
set_tests_properties(file_sizes PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "none over 800 lines")
add_test(NAME file_sizes_can_fail COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/file_sizes.py ${CMAKE_SOURCE_DIR} --limit 300)
set_tests_properties(file_sizes_can_fail PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "files over 300 lines")

# docs/CONFIG.md is generated from the parsers' own descriptor tables, each program documenting the
# files it reads (the field binary carries no designer or simulator strings): the box, site, gains
# and device profiles from `acequia config-reference`, the controller design file from
# `acequia-design --config-reference`, scenarios and hydraulics from `acequia-sim --config-reference`
# (scripts/config_reference.sh writes the page). It must not go stale.
add_test(NAME config_reference_generate COMMAND ${CMAKE_COMMAND} -E env sh -c
         "{ $<TARGET_FILE:acequia> config-reference && $<TARGET_FILE:acequia-design> --config-reference && $<TARGET_FILE:acequia-sim> --config-reference; } > ${CMAKE_CURRENT_BINARY_DIR}/CONFIG.md")
add_test(NAME config_reference_up_to_date COMMAND ${CMAKE_COMMAND} -E compare_files
         ${CMAKE_CURRENT_BINARY_DIR}/CONFIG.md ${CMAKE_SOURCE_DIR}/docs/CONFIG.md)
set_tests_properties(config_reference_up_to_date PROPERTIES DEPENDS config_reference_generate)

# docs/RESULTS.md's hand-written prose (docs/results/prose/) quotes only numbers the generated tables
# beside it hold, or declares them (tests/results_prose.py); the check must fail on a changed figure.
add_test(NAME results_prose COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/results_prose.py ${CMAKE_SOURCE_DIR})
set_tests_properties(results_prose PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "prose files quote")
add_test(NAME results_prose_can_fail COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/results_prose.py ${CMAKE_SOURCE_DIR} --can-fail)
set_tests_properties(results_prose_can_fail PROPERTIES LABELS unit PASS_REGULAR_EXPRESSION "fails with one result changed")

# Bad input never crashes or hangs the tools: FIFOs, /dev/zero and directories as paths, tiny steps.
add_test(NAME input_hardening COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/input_hardening_test.py)
set_tests_properties(input_hardening PROPERTIES TIMEOUT 300 LABELS process
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}"
  PASS_REGULAR_EXPRESSION "all cases refused cleanly")

# The operator socket survives its clients: early close on every command, strict numbers, silent
# and trickling clients, too many clients, a second controller on the same state directory, and
# acequiactl against controllers that do not answer properly.
add_test(NAME operator_socket COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/operator_socket_test.py)
set_tests_properties(operator_socket PROPERTIES TIMEOUT 180 LABELS process
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")

# The process soak: 6 simulated hours at 1000x with operator commands and small rotation limits
# (files bounded, RSS and descriptors flat, clean stop). ACEQUIA_SOAK_HOURS=720 for the month.
add_test(NAME soak_firmware COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/soak_firmware.py)
set_tests_properties(soak_firmware PROPERTIES TIMEOUT 300 LABELS process
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")

# Commissioning on the Saint-Venant plant (issue 9; scripts/commission.py, docs/OPERATIONS.md): the step
# test on the hydraulic plant, the model identified from it, and the small-signal test on a +-1 cm record
# the fit did not see (every pool R^2 >= 0.99, else acequia-identify exits 1).
add_test(NAME identify_sv_step_test COMMAND sh -c "$<TARGET_FILE:acequia-sim> --scenario ${S}/scenarios/id_steps_hydraulic.toml \
  --controller gpc --no-plot --out ${ID_DIR}/id_sv > /dev/null && $<TARGET_FILE:acequia-sim> --scenario \
  ${S}/scenarios/id_check_hydraulic.toml --controller gpc --no-plot --out ${ID_DIR}/id_sv_check > /dev/null && echo simulated")
set_tests_properties(identify_sv_step_test PROPERTIES FIXTURES_SETUP id_sv PASS_REGULAR_EXPRESSION "simulated")
add_test(NAME identify_sv_small_signal COMMAND acequia-identify --site ${S}/site.toml --trace ${ID_DIR}/id_sv/trace.csv
         --gates 1:1,2,2,3 --gates 2:1,2,3 --gates 3:1,2,3 --min-snr 3 --out ${ID_DIR}/id_sv_model.toml
         --check ${ID_DIR}/id_sv_check/trace.csv --min-r2 0.99)
set_tests_properties(identify_sv_small_signal PROPERTIES FIXTURES_REQUIRED id_sv TIMEOUT 120
  PASS_REGULAR_EXPRESSION "pool 1 'pool-1': R\\^2 = 0\\.99[^\n]*\n[^\n]*pool 2 'pool-2': R\\^2 = 0\\.99[^\n]*\n[^\n]*pool 3 'pool-3': R\\^2 = 0\\.99"
  FAIL_REGULAR_EXPRESSION "FAILED")
# The shipped identified model passes the same small-signal test as it is.
add_test(NAME identified_model_small_signal COMMAND acequia-identify --site ${S}/identified/site.toml --check-only
         --check ${ID_DIR}/id_sv_check/trace.csv --min-r2 0.99)
set_tests_properties(identified_model_small_signal PROPERTIES FIXTURES_REQUIRED id_sv
  PASS_REGULAR_EXPRESSION "pool 3 'pool-3': R\\^2 = 0\\.99" FAIL_REGULAR_EXPRESSION "FAILED")
# The shipped identified gains are what the shipped identified settings produce.
add_test(NAME identified_gains_design COMMAND acequia-design --site ${S}/identified/site.toml
         --controller ${S}/identified/controller.toml --out ${CMAKE_CURRENT_BINARY_DIR}/gains-identified-regen.toml)
set_tests_properties(identified_gains_design PROPERTIES TIMEOUT 600 PASS_REGULAR_EXPRESSION "spectral radius[^\n]*0\\.9.*wrote")
add_test(NAME identified_gains_up_to_date COMMAND ${CMAKE_COMMAND} -E compare_files
         ${CMAKE_CURRENT_BINARY_DIR}/gains-identified-regen.toml ${S}/identified/gains.toml)
set_tests_properties(identified_gains_up_to_date PROPERTIES DEPENDS identified_gains_design)
# S1-S4 x flow 0.7/1.0/1.3 x GPC+GPI, GPC, PI with the identified gains on the Saint-Venant plant (one
# hour each, virtual time, ~20 s): no sustained oscillation (GPC+GPI, GPC), gate limits, no S4 offset.
add_test(NAME commission_targets COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/scripts/commission.py check)
set_tests_properties(commission_targets PROPERTIES TIMEOUT 300 PASS_REGULAR_EXPRESSION " 0 failed"
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_COMMISSION_OUT=${CMAKE_CURRENT_BINARY_DIR}/commission")
# The bench on the commissioned canal: S1 with the firmware (field HAL, Modbus TCP) against
# acequia-rig --plant saint-venant with the identified gains, compared with the virtual-time run on the
# same plant (settling within 10 %, levels within 5 mm). Port 15133.
add_test(NAME bench_sv COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/bench_test.py sv)
set_tests_properties(bench_sv PROPERTIES LABELS process TIMEOUT 240 RUN_SERIAL TRUE
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}")

# Nothing acknowledged is lost (issue 20): the firmware killed (SIGKILL) at 500 random moments around
# commands, fault latches and saves, and restarted each time; every acknowledged item found, never a
# torn state file (tests/crash_test.py). About 2 min.
add_test(NAME crash_durability COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tests/crash_test.py)
set_tests_properties(crash_durability PROPERTIES TIMEOUT 900 LABELS process
  ENVIRONMENT "ACEQUIA_BUILD=${CMAKE_BINARY_DIR};ACEQUIA_SRC=${CMAKE_SOURCE_DIR}"
  PASS_REGULAR_EXPRESSION "crash_test: passed")

# The tiers of the tests above that set no properties of their own: the command-line tools run as
# processes; the commissioning check runs acequia-sim in virtual time.
set_tests_properties(cli_design_help cli_sim_help cli_design_writes cli_sim_runs cli_sim_bad_controller
  cli_sim_bad_controller_exit cli_sim_missing_scenario cli_design_bad_site cli_design_bad_site_exit
  cli_sim_plant_refusal cli_sim_bad_plant cli_sim_id_steps_sv cli_identify_trace cli_identify_writes
  cli_identify_design cli_identify_help cli_identify_version cli_identify_short cli_identify_bad_gates
  cli_identify_bad_controller shipped_gains_up_to_date cli_check_bench_config cli_check_reference_trajectory
  link_boundary config_reference_generate config_reference_up_to_date identify_sv_step_test
  identify_sv_small_signal identified_model_small_signal identified_gains_design identified_gains_up_to_date
  PROPERTIES LABELS process)
set_tests_properties(commission_targets PROPERTIES LABELS sim)

# The sanitizer and fuzz tiers (labels "sanitizer", "fuzz"): scripts/sanitize.sh builds its own trees
# (build-fuzz: clang ASan+UBSan with libFuzzer coverage; build-tsan: ThreadSanitizer) and runs there.
# Registered here, in the default build only, so scripts/test.sh runs them as tiers with their
# durations in build/test-results/ like every other test. ACEQUIA_FUZZ_SECONDS sets each harness's time.
if(NOT ACEQUIA_SANITIZE)
  add_test(NAME sanitizer_asan_ubsan COMMAND bash ${CMAKE_SOURCE_DIR}/scripts/sanitize.sh asan)
  add_test(NAME fuzz_harnesses COMMAND bash ${CMAKE_SOURCE_DIR}/scripts/sanitize.sh fuzz)
  add_test(NAME sanitizer_tsan COMMAND bash ${CMAKE_SOURCE_DIR}/scripts/sanitize.sh tsan)
  set_tests_properties(sanitizer_asan_ubsan PROPERTIES LABELS sanitizer RUN_SERIAL TRUE TIMEOUT 2400
    PASS_REGULAR_EXPRESSION "sanitize: ASan\\+UBSan tests took" FAIL_REGULAR_EXPRESSION "FAILED")
  set_tests_properties(fuzz_harnesses PROPERTIES LABELS fuzz RUN_SERIAL TRUE TIMEOUT 2400
    DEPENDS sanitizer_asan_ubsan PASS_REGULAR_EXPRESSION "sanitize: fuzzing .* took" FAIL_REGULAR_EXPRESSION "FAILED")
  set_tests_properties(sanitizer_tsan PROPERTIES LABELS sanitizer RUN_SERIAL TRUE TIMEOUT 2400
    PASS_REGULAR_EXPRESSION "sanitize: TSan tests took" FAIL_REGULAR_EXPRESSION "FAILED")
endif()
