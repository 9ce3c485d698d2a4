# The C examples of tca, built as a user builds them against the installed C API:
#
#   python -m tca.tools.capi                       # builds and installs; prints the prefix
#   cmake -S modules/capi/examples/c -B build -DCMAKE_PREFIX_PATH="$(python -m tca.tools.capi)"
#   cmake --build build
#
# battery        a module: queries with struct replies, an inform, a broadcast, a goal and a
#                command, blackboard writes; clean close on SIGTERM/SIGINT or stdin EOF
# bench_handler  the C twin of tools/bench_handler.py (tca bench route --handler c)
# capi_check     the C program tests/test_capi.py drives (vectors, bad arguments, a client)
# battery_static battery.c linked with the static library (tca::tca_static)
cmake_minimum_required(VERSION 3.16)
project(tca_c_examples C)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)

find_package(tca CONFIG REQUIRED)
find_package(Threads REQUIRED)

add_compile_options(-Wall -Wextra -Wpedantic -Werror=implicit-function-declaration)

add_executable(battery battery.c)
target_link_libraries(battery PRIVATE tca::tca Threads::Threads)

add_executable(bench_handler bench_handler.c)
target_link_libraries(bench_handler PRIVATE tca::tca)

add_executable(capi_check capi_check.c)
target_link_libraries(capi_check PRIVATE tca::tca)

add_executable(battery_static battery.c)
target_link_libraries(battery_static PRIVATE tca::tca_static Threads::Threads)
