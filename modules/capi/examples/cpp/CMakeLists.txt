# The C++ example modules, built as a user builds them: against the installed tca
# library and headers (include/tca.h, the C API, and include/tca.hpp, the C++17 wrapper):
#
#   python -m tca.tools.capi                       # builds and installs; prints the prefix
#   cmake -S modules/capi/examples/cpp -B build -DCMAKE_PREFIX_PATH="$(python -m tca.tools.capi)"
#   cmake --build build
#
# range_sensor  a module: queries (struct and <double:n> replies, a throwing handler, an
#               inline one, one that queries in turn), an inform, a broadcast, a goal
#               expanding into commands, a command failing on purpose; SIGTERM/SIGINT stop it
# asker         a client of Python, Rust and C++ handlers and of the blackboard, one JSON
#               line per check (tests/test_cpp.py); `asker --values` checks the value API alone
#
# Without CMake:  c++ -std=c++17 range_sensor.cpp $(pkg-config --cflags --libs tca) -o range_sensor
# (with PKG_CONFIG_PATH=<prefix>/lib/pkgconfig; tca.pc sets the rpath).
#
# -DTCA_SANITIZE=ON builds with AddressSanitizer and UndefinedBehaviorSanitizer (what
# tests/test_cpp.py runs, with lsan.supp).
cmake_minimum_required(VERSION 3.16)
project(tca_cpp_examples LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

find_package(tca CONFIG REQUIRED)   # the imported target tca::tca: libtca_c, tca.h and tca.hpp

option(TCA_SANITIZE "build with -fsanitize=address,undefined" OFF)

foreach(prog range_sensor asker)
  add_executable(${prog} ${prog}.cpp)
  target_link_libraries(${prog} PRIVATE tca::tca)
  target_compile_options(${prog} PRIVATE -Wall -Wextra -Wpedantic -Werror)
  if(TCA_SANITIZE)
    target_compile_options(${prog} PRIVATE -fsanitize=address,undefined -fno-sanitize-recover=all
                                           -fno-omit-frame-pointer -g)
    target_link_options(${prog} PRIVATE -fsanitize=address,undefined)
  endif()
endforeach()
